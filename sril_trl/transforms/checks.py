"""Input checks of :class:`~sril_trl.transforms.offload.SRILOffload`: its settings and the policy's chunks.

Examples:
    >>> check_int("mcod", 0, low=1)
    Traceback (most recent call last):
    ...
    ValueError: SRILOffload: mcod must be >= 1, got 0
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["check_chunk", "check_float", "check_int"]


def check_chunk(tensordict: TensorDictBase, key: NestedKey, batch, K: int, C: int) -> torch.Tensor:
    """The chunk ``tensordict[key]``, checked: present, shape ``[*batch, K, C]``, floating point, finite
    (an error names the env rows at fault)."""
    n = max(1, batch.numel())
    chunk = tensordict.get(key, None)
    if chunk is None:
        raise KeyError(
            f"SRILOffload: the policy must write {key!r} of shape [*batch, K, C] = "
            f"{[*batch, K, C]} before env.step; keys found: {list(tensordict.keys(True, True))}"
        )
    if chunk.shape != (*batch, K, C):
        raise ValueError(
            f"SRILOffload: {key!r} must have shape [*batch, K, C] = {[*batch, K, C]}, "
            f"got {list(chunk.shape)}"
        )
    if not chunk.is_floating_point():
        raise TypeError(f"SRILOffload: {key!r} must be floating point, got {chunk.dtype}")
    if not math.isfinite(chunk.sum().item()):  # one reduction; NaN/inf anywhere makes the sum non-finite
        bad = (~torch.isfinite(chunk.reshape(n, -1))).any(-1).nonzero().flatten().tolist()
        if bad:
            raise ValueError(f"SRILOffload: {key!r} contains NaN/inf in env rows {bad}")
        # every value is finite but the sum overflows: values near the dtype's limit, far from any action
        flat = chunk.reshape(n, -1).double().abs()
        row_sums = flat.sum(-1)
        rows = (row_sums > torch.finfo(chunk.dtype).max).nonzero().flatten().tolist()
        rows = rows or [int(row_sums.argmax())]
        raise ValueError(
            f"SRILOffload: {key!r} overflows {chunk.dtype} (finite values up to "
            f"{float(flat.max()):.3g}) in env rows {rows}; actions must be in physical units"
        )
    return chunk


def check_float(name: str, value) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"SRILOffload: {name} must be a float, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"SRILOffload: {name} must be finite, got {value!r}")
    return out


def check_int(name: str, value, *, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"SRILOffload: {name} must be an int, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"SRILOffload: {name} must be {bound}, got {value}")
    return value

