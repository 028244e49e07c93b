"""TorchRL transforms of SRIL: SPAM downsampling (data) and cognitive offloading (env)."""
from sril_trl.transforms.offload import DIAG_KEY, SRILOffload, episode_totals  # noqa: F401
from sril_trl.transforms.spam import SPAMDownsample  # noqa: F401

__all__ = ["SPAMDownsample", "SRILOffload", "episode_totals", "DIAG_KEY"]
