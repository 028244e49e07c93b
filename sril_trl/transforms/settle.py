"""A settle gate for servos that trail a fast command stream: hold a command until the arm has reached it.

A compressed demonstration (every 3rd target) asks the arm for three demo steps of motion per control
step. Stiff servos follow; the stock servos trail, and a policy trained on their slow-speed recordings
then sees joint states it never saw (``benchmarks/observation_lag.py``). :class:`SettleGate` is the
blocking "move, then wait until in position" of an industrial controller: after each executed command it
re-sends the same command for up to ``max_hold`` more control steps, until the gated joints are within
``tolerance`` radians of it on average (the mean |command - position| over the arm joints, the lag that
``benchmarks/observation_lag.py`` measures; a position servo keeps a small steady-state error under
gravity, ~0.5 deg on the stock servos' worst joint, so a tolerance near zero holds every command). The world keeps running during the hold, and so does robot time; the plan
above it does not move (the transform sits under :class:`~sril_trl.transforms.offload.SRILOffload`, which
sees one step). Where the arm keeps up (slow phases, stiff servos) it never holds.

Placed nearer the base env than ``SRILOffload``, it gates every executed command, the offloaded ones
included::

    env = TransformedEnv(base, Compose(SettleGate(0.01, max_hold=2), SRILOffload(...)))

``("settle", "held")`` counts the held steps of the episode so far (the base env's step count includes
them). The count travels in the tensordict, as :class:`~torchrl.envs.transforms.StepCounter`'s does (the
parent env through which ``SRILOffload`` runs its sub-steps holds a clone of this transform); ``tolerance = inf`` or ``max_hold = 0`` is the identity.

Examples:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from sril_trl.envs import make_env
    >>> env = TransformedEnv(make_env("transfer_cube", obs="state", seed=0, max_steps=50),
    ...                      SettleGate(tolerance=0.005, max_hold=3))
    >>> td = env.reset()
    >>> target = td["observation", "qpos"].clone()
    >>> target[0] += 0.2  # a 0.2 rad step of the right arm's waist
    >>> out = env.step(td.set("action", target))
    >>> int(out["next", "settle", "held"]), env.base_env._step_count  # held 3 more steps: 4 in all
    (3, 4)
    >>> out = env.step(out["next"].set("action", target))  # reached the target: no hold
    >>> int(out["next", "settle", "held"]), env.base_env._step_count
    (3, 5)
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from sril_trl.keys import ACTION_DIM, ACTION_KEY, QPOS

__all__ = ["SettleGate", "ARM_DIMS", "HELD_KEY"]

#: the arm joints of the 14 position dims (6 per arm; dims 6 and 13 are the grippers)
ARM_DIMS = (*range(6), *range(7, 13))
#: held steps of the episode so far
HELD_KEY = ("settle", "held")


class SettleGate(Transform):
    """Re-sends each position command until the gated joints are within ``tolerance`` (rad, mean) of it.

    Args:
        tolerance: the mean joint error (rad, over ``dims``) at which the arm counts as arrived (> 0;
            ``inf``: never hold).
        max_hold: the most extra control steps one command may be held (>= 0).
        dims: the position dims that are checked (default: the arm joints, :data:`ARM_DIMS`).
        action_key: the action entry (positions first).
        qpos_key: the joint positions observed after each step.

    Works on unbatched envs (the evaluation loop's); a batched env raises, since its envs would hold for
    different numbers of steps.
    """

    def __init__(self, tolerance: float, max_hold: int, dims: Sequence[int] = ARM_DIMS,
                 action_key: NestedKey = ACTION_KEY, qpos_key: NestedKey = QPOS):
        if not tolerance > 0:
            raise ValueError(f"SettleGate: tolerance must be > 0 rad, got {tolerance!r}")
        if isinstance(max_hold, bool) or not isinstance(max_hold, int) or max_hold < 0:
            raise ValueError(f"SettleGate: max_hold must be an int >= 0, got {max_hold!r}")
        super().__init__(in_keys=[qpos_key], out_keys=[HELD_KEY])
        self.tolerance, self.max_hold = float(tolerance), max_hold
        self.dims = list(dims)
        self.action_key, self.qpos_key = action_key, qpos_key

    def _error(self, action: torch.Tensor, qpos: torch.Tensor) -> float:
        dims = self.dims
        return float((qpos[..., dims] - action[..., :ACTION_DIM][..., dims]).abs().mean())

    def _done(self, td: TensorDictBase) -> bool:
        return any(bool(td.get(key).any()) for key in self.parent.done_keys if key in td.keys(True))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise RuntimeError(f"SettleGate works on unbatched envs; got batch size {tuple(tensordict.batch_size)}")
        held = int(tensordict.get(HELD_KEY, torch.zeros(1, dtype=torch.int64)).reshape(-1)[0])
        if self.max_hold and not math.isinf(self.tolerance):
            action = tensordict.get(self.action_key)
            parent = self.parent
            reward_key = parent.reward_key
            reward = next_tensordict.get(reward_key)
            for _ in range(self.max_hold):
                if self._done(next_tensordict) or self._error(action, next_tensordict.get(self.qpos_key)) <= self.tolerance:
                    break
                next_tensordict = parent._step(tensordict)
                reward = reward + next_tensordict.get(reward_key)
                held += 1
            next_tensordict.set(reward_key, reward)
        return next_tensordict.set(HELD_KEY, torch.tensor([held]))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(HELD_KEY, torch.zeros((*tensordict_reset.batch_size, 1), dtype=torch.int64))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[HELD_KEY] = Unbounded(shape=(*observation_spec.shape, 1), dtype=torch.int64,
                                               device=observation_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(tolerance={self.tolerance}, max_hold={self.max_hold})"
