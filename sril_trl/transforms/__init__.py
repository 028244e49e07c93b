"""TorchRL transforms of SRIL: SPAM downsampling (data) and cognitive offloading (env)."""
from sril_trl.transforms.spam import SPAMDownsample  # noqa: F401

__all__ = ["SPAMDownsample", "SRILOffload"]


def __getattr__(name):
    if name == "SRILOffload":
        from sril_trl.transforms.offload import SRILOffload

        return SRILOffload
    raise AttributeError(name)
