"""Chunk policies (``sril``, ``act`` and ``diffusion`` presets), their backbone, stats and losses.

Examples:
    >>> from sril_trl.modules import make_policy
    >>> policy = make_policy("act", chunk_size=4, d_model=16, nheads=2, enc_layers=1)
    >>> policy.in_keys, policy.out_keys, policy.chunk_dim
    ([('observation', 'qpos'), ('observation', 'env_state')], [('vla_action', 'chunk')], 14)
"""
from sril_trl.modules.backbone import FrozenBatchNorm2d, ResNetBackbone, sine_position_embedding_2d
from sril_trl.modules.checkpoint import (
    CHECKPOINT_NAME,
    load_checkpoint,
    load_policy,
    policy_checkpoint,
    save_checkpoint,
)
from sril_trl.modules.config import (
    POLICY_CONFIGS,
    ACTConfig,
    DiffusionConfig,
    PolicyConfig,
    SRILConfig,
    policy_config,
    register_policy_config,
)
from sril_trl.modules.diffusion import DiffusionPolicy, MaskedDiffusionLoss, NoiseScheduler
from sril_trl.modules.loss import TOTAL_LOSS_KEYS, MaskedACTLoss, make_loss, total_loss
from sril_trl.modules.normalization import STD_FLOOR, compute_stats, identity_stats
from sril_trl.modules.policy import (
    OBS_MODES,
    PAPER_CONFIG,
    PRESETS,
    ChunkPolicy,
    ChunkTransformer,
    make_policy,
)

__all__ = [
    "PolicyConfig",
    "SRILConfig",
    "ACTConfig",
    "DiffusionConfig",
    "POLICY_CONFIGS",
    "policy_config",
    "register_policy_config",
    "ChunkPolicy",
    "ChunkTransformer",
    "FrozenBatchNorm2d",
    "ResNetBackbone",
    "MaskedACTLoss",
    "DiffusionPolicy",
    "MaskedDiffusionLoss",
    "NoiseScheduler",
    "TOTAL_LOSS_KEYS",
    "make_policy",
    "load_policy",
    "make_loss",
    "total_loss",
    "compute_stats",
    "identity_stats",
    "policy_checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "sine_position_embedding_2d",
    "PAPER_CONFIG",
    "PRESETS",
    "OBS_MODES",
    "STD_FLOOR",
    "CHECKPOINT_NAME",
]
