"""Normalization statistics (mean/std per dim) of actions and state observations.

``compute_stats(data)`` reads a flat TED tensordict (one row per recorded step) and returns a
TensorDict ``{<data key>: {"mean": [d], "std": [d]}}`` for ``action``, ``action_qvel`` and every
float state observation present (``qpos``, ``qvel``, ``eeft``, ``env_state``, ``last_action``).
``std`` is the population std clamped to ``std_floor`` (default 1e-2, as ACT clips it): a dimension
that never moves in the demos (a quaternion, a gripper kept open) is then scaled by 1/floor instead
of dividing by zero. Only the root (time t) entries are read, never ``next``.

Examples:
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> stats = compute_stats(synthetic_dataset([10, 12]))
    >>> stats["action", "mean"].shape, round(stats["observation", "env_state", "std"].min().item(), 6)
    (torch.Size([14]), 0.01)
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from sril_trl import keys

__all__ = ["compute_stats", "identity_stats", "STATE_KEYS", "TARGET_KEYS", "STD_FLOOR"]

#: the float state observations a policy may read
STATE_KEYS = (keys.QPOS, keys.QVEL, keys.EEFT, keys.ENV_STATE, keys.LAST_ACTION)
#: the per-step action targets
TARGET_KEYS = (keys.ACTION_KEY, keys.ACTION_QVEL)
STD_FLOOR = 1e-2


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def compute_stats(
    data: TensorDictBase,
    keys_: Sequence[NestedKey] | None = None,
    *,
    std_floor: float = STD_FLOOR,
) -> TensorDict:
    """Mean and (floored, population) std per dim of each key over the steps of ``data``.

    Args:
        data: flat tensordict, batch ``[N]`` (N steps), e.g. a recorded demo dataset.
        keys_: which entries; default: those of ``TARGET_KEYS + STATE_KEYS`` present in ``data``.
        std_floor: lower bound of the returned std.
    """
    if data.batch_dims != 1:
        raise ValueError(f"compute_stats expects flat steps (batch_dims 1), got batch_size {tuple(data.batch_size)}")
    if keys_ is None:
        keys_ = [k for k in (*TARGET_KEYS, *STATE_KEYS) if data.get(k, None) is not None]
    out = TensorDict()
    for key in keys_:
        value = data.get(key, None)
        if value is None:
            raise KeyError(f"compute_stats: key {key!r} not in the data")
        value = torch.as_tensor(value).float().reshape(value.shape[0], -1)
        out.set((*_as_tuple(key), "mean"), value.mean(0))
        out.set((*_as_tuple(key), "std"), value.std(0, correction=0).clamp_min(std_floor))
    return out


def identity_stats(dims: dict) -> TensorDict:
    """Stats with mean 0 and std 1 (no normalization) for ``{key: dim}``.

    Examples:
        >>> identity_stats({"action": 3})["action", "std"]
        tensor([1., 1., 1.])
    """
    out = TensorDict()
    for key, dim in dims.items():
        out.set((*_as_tuple(key), "mean"), torch.zeros(dim))
        out.set((*_as_tuple(key), "std"), torch.ones(dim))
    return out
