"""Demo acceleration that slows down around grasps and releases: the gripper's commands label the phases.

The moments that decide a manipulation task are its contacts: a finger meeting a cube, a cube set down on
another. A kinematic intention signal (SPAM's, :class:`~sril_trl.transforms.phase.PhaseDownsample`) cannot
tell a fast approach to a contact from a transit, and labels them casual. The gripper's own commands can:
a grasp is a closing run of the gripper target, a release is an opening run after it has closed, and the
approach that aligns the hand happens in the steps just before either. :class:`GripperPhaseDownsample`
labels as *precise* every step of a grasp or a release and the ``lead`` steps before it, and keeps every
``precise_speed``-th target there and every ``casual_speed``-th elsewhere. Per episode and gripper
(:data:`~sril_trl.transforms.idle.GRIPPER_DIMS`):

1. the gripper target *moves* at step ``t`` where ``|a[t] - a[t-1]|`` exceeds ``threshold``, closing or
   opening by its sign; runs of steps moving the same way shorter than ``min_motion`` are jitter, not a grasp
   or a release;
2. a *closing* run is a grasp; an *opening* run is a release only after a grasp of the same gripper (the
   first opening of an episode, from the start pose, is neither);
3. precise: the steps of each grasp and release and the ``lead`` steps before its first step, for either
   gripper; strides and kept indices as SPAM's eq. 6 (``k_{i+1} = k_i + s[k_i]``, the last step kept).

Nothing is fitted and nothing but the commands is read, so it applies to a real-robot recording as well
(a LeRobot ALOHA set has the same 14 joint targets). What it cannot see is a contact the grippers do not
make: an insertion's peg meeting its socket, a push. By name: ``make_accelerator("gripper2-5")``;
``"gripper2-5l25"`` sets ``lead`` to 25 steps.

Examples:
    >>> import torch
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> from sril_trl.transforms.gripper_phase import GripperPhaseDownsample
    >>> data = synthetic_dataset([40])
    >>> action = torch.zeros(40, 14)
    >>> action[:5, 6] = torch.linspace(0, 1, 5)  # the left gripper opens from the start pose: not a contact
    >>> action[5:, 6] = 1.0
    >>> action[20:24, 6] = torch.linspace(0.75, 0, 4)  # it closes over steps 20-23: a grasp
    >>> action[24:, 6] = 0.0
    >>> data["action"] = action
    >>> accel = GripperPhaseDownsample(precise_speed=1, casual_speed=4, lead=6)
    >>> accel.labels(data).nonzero().flatten().tolist()  # the grasp and the 6 steps before it
    [14, 15, 16, 17, 18, 19, 20, 21, 22, 23]
    >>> accel.indices(data).tolist()
    [0, 4, 8, 12, 16, 17, 18, 19, 20, 21, 22, 23, 24, 28, 32, 36, 39]
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from sril_trl.transforms.downsample import EpisodeDownsample, _as_td, _get, kept_indices_from_stride
from sril_trl.transforms.idle import GRIPPER_DIMS

__all__ = ["GripperPhaseDownsample", "contact_runs"]


def _runs(direction: np.ndarray) -> list[tuple[int, int, int]]:
    """``(start, end, sign)`` (end exclusive) of every run of equal non-zero values of ``direction``."""
    change = np.flatnonzero(np.diff(direction)) + 1
    bounds = zip(np.concatenate([[0], change]).tolist(), np.concatenate([change, [direction.size]]).tolist())
    return [(start, end, int(direction[start])) for start, end in bounds if direction[start] != 0]


def contact_runs(gripper: np.ndarray, threshold: float = 1e-3, min_motion: int = 3) -> list[tuple[int, int, str]]:
    """The grasps and releases of one gripper's target trajectory ``[T]``: ``(start, end, "grasp" | "release")``
    for every closing run, and every opening run after a grasp (end exclusive; a motion that turns from
    closing to opening is two runs).

    Examples:
        >>> g = np.array([0, 0.5, 1, 1, 1, 0.6, 0.3, 0.0, 0, 0, 0.5, 1.0, 1])
        >>> contact_runs(g, min_motion=2)  # opening from the start pose, a grasp, a release
        [(5, 8, 'grasp'), (10, 12, 'release')]
    """
    step = np.diff(np.asarray(gripper, dtype=float))
    direction = np.concatenate([[0], np.where(np.abs(step) > threshold, np.sign(step), 0)]).astype(np.int8)
    contacts, grasped = [], False
    for start, end, sign in _runs(direction):
        if end - start < min_motion:
            continue
        if sign < 0 or grasped:
            contacts.append((start, end, "grasp" if sign < 0 else "release"))
            grasped = True
    return contacts


class GripperPhaseDownsample(EpisodeDownsample):
    """Accelerate the steps around grasps and releases ``precise_speed`` x and the others ``casual_speed`` x.

    Args:
        precise_speed, casual_speed: the strides of the two kinds of steps, integers >= 1.
        lead: the steps before a grasp or a release that are precise too (the approach that aligns the hand).
        threshold: the per-step change of a gripper target above which it moves (the targets' own units:
            normalized, 0 closed to 1 open, in this library's datasets).
        min_motion: runs of moving steps shorter than this are ignored (jitter in a recording).
        fd: control frequency (Hz).

    Keyword Args:
        episode_key, action_key, velocity_key, last_action_key: as
            :class:`~sril_trl.transforms.downsample.EpisodeDownsample`.
    """

    method = "gripper_phase"

    def __init__(
        self,
        precise_speed: int = 2,
        casual_speed: int = 5,
        *,
        lead: int = 40,
        threshold: float = 1e-3,
        min_motion: int = 3,
        fd: float = 50.0,
        **keys,
    ) -> None:
        super().__init__(fd, **keys)
        for name, value, least in (("precise_speed", precise_speed, 1), ("casual_speed", casual_speed, 1),
                                   ("lead", lead, 0), ("min_motion", min_motion, 1)):
            if isinstance(value, bool) or int(value) != value or value < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
        if not (np.isfinite(threshold) and threshold > 0):
            raise ValueError(f"threshold must be positive, got {threshold!r}")
        self.precise_speed, self.casual_speed = int(precise_speed), int(casual_speed)
        self.lead, self.threshold, self.min_motion = int(lead), float(threshold), int(min_motion)

    @property
    def name(self) -> str:
        """The name :func:`~sril_trl.data.accelerate.make_accelerator` builds it from, e.g. ``"gripper2-5"``."""
        return f"gripper{self.precise_speed}-{self.casual_speed}" + ("" if self.lead == 40 else f"l{self.lead}")

    def params(self) -> dict[str, Any]:
        return {**super().params(), "precise_speed": self.precise_speed, "casual_speed": self.casual_speed,
                "lead": self.lead, "threshold": self.threshold, "min_motion": self.min_motion}

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(precise_speed={self.precise_speed}, casual_speed={self.casual_speed}, "
                f"lead={self.lead})")

    def labels(self, episode_td: TensorDictBase) -> torch.Tensor:
        """``True`` where a step of one episode is precise (bool ``[T]``)."""
        episode_td = _as_td(episode_td)
        ep = self._single_episode(episode_td)
        return torch.as_tensor(self._labels(episode_td, ep))

    def _labels(self, data: TensorDictBase, ep) -> np.ndarray:
        action = _get(data, self.action_key, "action_key")[ep.start : ep.start + ep.length]
        action = action.detach().double().cpu().numpy()
        if action.ndim != 2 or action.shape[1] <= max(GRIPPER_DIMS):
            raise ValueError(f"GripperPhaseDownsample needs bimanual joint targets with grippers at "
                             f"{list(GRIPPER_DIMS)}, got shape {list(action.shape)}")
        precise = np.zeros(ep.length, dtype=bool)
        for dim in GRIPPER_DIMS:
            for start, end, _ in contact_runs(action[:, dim], self.threshold, self.min_motion):
                precise[max(0, start - self.lead) : end] = True
        return precise

    def kept_indices(self, data, episodes):
        return [kept_indices_from_stride(np.where(self._labels(data, ep), self.precise_speed, self.casual_speed))
                for ep in episodes]
