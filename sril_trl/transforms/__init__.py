"""TorchRL transforms of SRIL: demo acceleration (replay buffers) and cognitive offloading (env)."""
from sril_trl.transforms.downsample import EpisodeDownsample, StrideDownsample  # noqa: F401
from sril_trl.transforms.entropy import EntropyDownsample  # noqa: F401
from sril_trl.transforms.gripper_phase import GripperPhaseDownsample  # noqa: F401
from sril_trl.transforms.idle import ChainDownsample, IdleRemoval  # noqa: F401
from sril_trl.transforms.offload import DIAG_KEY, SRILOffload, episode_totals  # noqa: F401
from sril_trl.transforms.offload_config import OffloadConfig  # noqa: F401
from sril_trl.transforms.phase import PhaseDownsample  # noqa: F401
from sril_trl.transforms.spam import SPAMDownsample  # noqa: F401

__all__ = ["EpisodeDownsample", "SPAMDownsample", "StrideDownsample", "EntropyDownsample", "PhaseDownsample",
           "GripperPhaseDownsample", "IdleRemoval",
           "ChainDownsample", "SRILOffload", "OffloadConfig",
           "episode_totals", "DIAG_KEY"]
