"""Pause removal: drop the steps of a demonstration where the commanded targets stand still.

Human demonstrations pause (the operator looks, thinks, re-grips); the scripted expert never does. A pause is
a run of consecutive steps whose joint targets do not move: step ``t >= 1`` is *still* when
``max_j |a[t, j] - a[t - 1, j]|`` stays below ``threshold`` over the 12 arm joints and below
``gripper_threshold`` over the 2 grippers (so a gripper closing while the arm holds its pose is motion, not a
pause). :class:`IdleRemoval` drops every still run of at least ``min_steps`` steps but its first step (the
held pose is still commanded once more, the servos settle on it), and always keeps the episode's first and
last steps; shorter still runs stay. Nothing is re-simulated: the kept steps keep their recorded
observations, as for every :class:`~sril_trl.transforms.downsample.EpisodeDownsample`.

:class:`ChainDownsample` runs acceleration stages one after the other, each on what the previous one kept
(``make_accelerator("idle+stride3")``: pauses removed, then every third remaining step).

Examples:
    >>> import torch
    >>> from sril_trl.data.synthetic import synthetic_episode
    >>> from sril_trl.transforms import IdleRemoval, StrideDownsample
    >>> from sril_trl.transforms.idle import ChainDownsample
    >>> ep = synthetic_episode(20)
    >>> ep["action"][6:14] = ep["action"][5]  # a pause: steps 6..13 hold step 5's targets
    >>> IdleRemoval(min_steps=3).indices(ep).tolist()  # 7..13 dropped
    [0, 1, 2, 3, 4, 5, 6, 14, 15, 16, 17, 18, 19]
    >>> chain = ChainDownsample(IdleRemoval(min_steps=3), StrideDownsample(3))
    >>> chain.method, chain.indices(ep).tolist()
    ('idle+stride3', [0, 3, 6, 16, 19])
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from sril_trl import keys
from sril_trl.transforms.downsample import EpisodeDownsample, StrideDownsample, _as_td, _get

__all__ = ["IdleRemoval", "ChainDownsample", "still_steps", "GRIPPER_DIMS"]

#: the gripper entries of the 14-dim joint target (left, right)
GRIPPER_DIMS = (6, 13)


def still_steps(action: np.ndarray | torch.Tensor, threshold: float, gripper_threshold: float) -> np.ndarray:
    """Per step ``t`` of ``action`` [T, 14]: whether its targets moved less than the thresholds since ``t - 1``
    (arm joints: ``threshold`` rad, grippers: ``gripper_threshold``); step 0 is never still.

    Examples:
        >>> a = np.zeros((4, 14)); a[2, 6] = 0.5  # the left gripper moves at step 2
        >>> still_steps(a, 1e-5, 1e-5).tolist()
        [False, True, False, False]
    """
    a = torch.as_tensor(action).double().numpy() if isinstance(action, torch.Tensor) else np.asarray(action, float)
    if a.ndim != 2 or a.shape[1] != keys.ACTION_DIM:
        raise ValueError(f"expected joint targets [T, {keys.ACTION_DIM}], got shape {list(a.shape)}")
    step = np.abs(np.diff(a, axis=0))
    gripper = np.zeros(a.shape[1], dtype=bool)
    gripper[list(GRIPPER_DIMS)] = True
    still = (step[:, ~gripper].max(1) < threshold) & (step[:, gripper].max(1) < gripper_threshold)
    return np.concatenate([[False], still])


def _idle_kept(still: np.ndarray, min_steps: int) -> np.ndarray:
    """Kept indices of one episode from its :func:`still_steps` flags."""
    T = len(still)
    keep = np.ones(T, dtype=bool)
    t = 0
    while t < T:
        if not still[t]:
            t += 1
            continue
        end = t
        while end + 1 < T and still[end + 1]:
            end += 1
        if end - t + 1 >= min_steps:
            keep[t + 1:end + 1] = False  # the run's first step stays
        t = end + 1
    keep[0] = keep[T - 1] = True
    return np.flatnonzero(keep).astype(np.int64)


def _positive(name: str, value, *, integer: bool = False):
    bad = isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating))
    if not bad:
        bad = not np.isfinite(value) or (value < 1 if integer else value <= 0) or (integer and int(value) != value)
    if bad:
        raise ValueError(f"{name} must be {'an integer >= 1' if integer else 'a positive number'}, got {value!r}")
    return int(value) if integer else float(value)


class IdleRemoval(EpisodeDownsample):
    """Drop the pauses of each demonstration (see the module doc): still runs of ``min_steps`` or more steps
    keep their first step only; the first and last steps of an episode always stay.

    Args:
        threshold: the largest per-step change (rad) of an arm joint target that still counts as standing still.
        gripper_threshold: the same for the two gripper targets (normalized units; default ``threshold``).
        min_steps: the shortest still run that is a pause (shorter ones are kept whole).
        fd: the control frequency in Hz (:class:`~sril_trl.transforms.downsample.EpisodeDownsample`).

    Examples:
        >>> IdleRemoval(min_steps=0)
        Traceback (most recent call last):
        ...
        ValueError: min_steps must be an integer >= 1, got 0
    """

    method = "idle"

    def __init__(self, threshold: float = 1e-5, gripper_threshold: float | None = None, min_steps: int = 5,
                 fd: float = 50.0, **kwargs) -> None:
        super().__init__(fd, **kwargs)
        self.threshold = _positive("threshold", threshold)
        self.gripper_threshold = self.threshold if gripper_threshold is None else _positive(
            "gripper_threshold", gripper_threshold)
        self.min_steps = _positive("min_steps", min_steps, integer=True)

    def params(self) -> dict[str, Any]:
        return {**super().params(), "threshold": self.threshold, "gripper_threshold": self.gripper_threshold,
                "min_steps": self.min_steps}

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(threshold={self.threshold}, gripper_threshold={self.gripper_threshold}, "
                f"min_steps={self.min_steps}, fd={self.fd})")

    def kept_indices(self, data, episodes):
        action = _get(data, self.action_key, "action_key")
        out = []
        for ep in episodes:
            still = still_steps(action[ep.start:ep.start + ep.length], self.threshold, self.gripper_threshold)
            out.append(_idle_kept(still, self.min_steps))
        return out


class ChainDownsample(EpisodeDownsample):
    """Acceleration stages applied in turn: each stage keeps steps of what the previous ones kept (and is
    fitted on that). The kept indices are those of the original episode; ``params()`` lists every stage's.

    Examples:
        >>> ChainDownsample()
        Traceback (most recent call last):
        ...
        ValueError: ChainDownsample needs at least 2 stages, got 0
    """

    def __init__(self, *stages: EpisodeDownsample) -> None:
        if len(stages) < 2:
            raise ValueError(f"ChainDownsample needs at least 2 stages, got {len(stages)}")
        bad = [type(s).__name__ for s in stages if not isinstance(s, EpisodeDownsample)]
        if bad:
            raise ValueError(f"ChainDownsample stages must be EpisodeDownsample transforms, got {bad}")
        fds = {s.fd for s in stages}
        if len(fds) != 1:
            raise ValueError(f"ChainDownsample stages must share one control frequency fd, got {sorted(fds)}")
        first = stages[0]
        super().__init__(first.fd, episode_key=first.episode_key, action_key=first.action_key,
                         velocity_key=first.velocity_key, last_action_key=first.last_action_key)
        self.stages = tuple(stages)

    @property
    def method(self) -> str:  # e.g. "idle+stride3"
        return "+".join(_stage_name(s) for s in self.stages)

    def params(self) -> dict[str, Any]:
        return {"method": self.method, "fd": self.fd, "stages": [s.params() for s in self.stages]}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(map(repr, self.stages))})"

    def fit(self, data: TensorDictBase) -> ChainDownsample:
        data = _as_td(data)
        for stage in self.stages[:-1]:
            stage.fit(data)
            data = stage.downsample(data)
        self.stages[-1].fit(data)
        return self

    def kept_indices(self, data, episodes):
        if not episodes:
            return []
        parts = [data[ep.start:ep.start + ep.length] for ep in episodes]
        if parts[0].get(self.episode_key, None) is None:  # one bare episode (indices())
            parts = [p.clone(False).set(self.episode_key, torch.full((p.shape[0],), i)) for i, p in enumerate(parts)]
        current = torch.cat(parts, 0)
        kept = [np.arange(ep.length) for ep in episodes]
        for stage in self.stages:
            stage_eps = stage._split(current)
            local = stage.kept_indices(current, stage_eps)
            kept = [k[np.asarray(idx)] for k, idx in zip(kept, local)]
            if stage is not self.stages[-1]:
                current = stage.downsample(current)
        return kept


def _stage_name(stage: EpisodeDownsample) -> str:
    if isinstance(stage, StrideDownsample):
        return f"stride{stage.stride}"
    return getattr(stage, "name", stage.method)
