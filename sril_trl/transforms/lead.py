"""A command lead for servos that trail a fast command stream: ``a_t + gain * (a_t - a_{t-1})``.

A position servo (PD) following a ramp trails it by a near-constant time; a policy trained on recordings
in which the arm trailed its commands less (a slower demonstration, or stiffer servos) then sees joint
states it never saw in training. :class:`CommandLead` sends each executed position command ahead along
its own last step, by ``gain`` steps of the command stream: the classic velocity feed-forward, with the
velocity taken from the commands themselves, so it needs no velocity output from the policy (ACT's 14-dim
chunks). ``gain = 0`` is the identity; the first command after a reset is sent as it is.

Placed under :class:`~sril_trl.transforms.offload.SRILOffload` (nearer the base env), it sees every executed
command, the offloaded ones included::

    env = TransformedEnv(base, Compose(CommandLead(0.5), SRILOffload(...)))

The previous command travels in the tensordict (``("lead", "previous")``, NaN after a reset), the way
:class:`~torchrl.envs.transforms.StepCounter` carries its count, and not in the transform: a transform's
parent env (through which ``SRILOffload`` runs its sub-steps) holds *clones* of the transforms before it,
so state kept on the instance would be split between the original (an outer step's first command) and
the clone (the sub-steps).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> lead = CommandLead(gain=0.5, width=2)
    >>> td = lead._reset(None, TensorDict({}, []))  # an episode starts: no previous command
    >>> def command(a):
    ...     global td
    ...     sent = lead.inv(td.set("action", torch.tensor(a)))
    ...     td = lead._step(sent, TensorDict({}, []))  # what the next step reads
    ...     return sent["action"].tolist()
    >>> command([0.0, 1.0]), command([1.0, 1.0]), command([3.0, 1.0])
    ([0.0, 1.0], [1.5, 1.0], [4.0, 1.0])
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from sril_trl.keys import ACTION_DIM, ACTION_KEY

__all__ = ["CommandLead", "PREVIOUS_KEY"]

#: the previous step's planned command (before the lead), NaN after a reset
PREVIOUS_KEY = ("lead", "previous")
#: the planned command of this step, set by the inverse pass for ``_step`` to carry forward
_PLANNED_KEY = ("lead", "planned")


class CommandLead(Transform):
    """Executes ``a_t + gain * (a_t - a_{t-1})`` on the ``dims`` of the action (all by default).

    Args:
        gain: command steps of lead (>= 0; 0 is the identity).
        dims: the action dims that get the lead (e.g. the arm joints only); default all.
        action_key: the action entry.
        width: the action width (default: the 14 position dims).

    The lead uses the plan's previous command (not the sent one), per env; a reset env forgets it
    (``"_reset"`` masks honoured), so its first command is sent as it is.
    """

    def __init__(self, gain: float, dims: Sequence[int] | None = None, action_key: NestedKey = ACTION_KEY,
                 width: int = ACTION_DIM):
        if not gain >= 0:
            raise ValueError(f"CommandLead: gain must be >= 0, got {gain!r}")
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.gain = float(gain)
        self.dims = None if dims is None else list(dims)
        self.action_key, self.width = action_key, width

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        if self.gain == 0.0:
            return tensordict
        previous = tensordict.get(PREVIOUS_KEY, None)
        step = torch.zeros_like(action) if previous is None else torch.nan_to_num(action - previous, nan=0.0)
        if self.dims is not None:
            mask = torch.zeros(action.shape[-1], dtype=torch.bool, device=action.device)
            mask[self.dims] = True
            step = step * mask
        tensordict.set(_PLANNED_KEY, action.detach().clone())
        return tensordict.set(self.action_key, action + self.gain * step)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        planned = tensordict.get(_PLANNED_KEY, None)
        if planned is None:  # gain 0: nothing to carry, but keep the spec's entry
            planned = torch.full((*next_tensordict.batch_size, self.width), float("nan"))
        return next_tensordict.set(PREVIOUS_KEY, planned)

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        unknown = torch.full((*tensordict_reset.batch_size, self.width), float("nan"))
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        previous = tensordict.get(PREVIOUS_KEY, None) if tensordict is not None else None
        if reset is not None and previous is not None:
            unknown = torch.where(reset.reshape(*previous.shape[:-1], 1), unknown, previous)
        return tensordict_reset.set(PREVIOUS_KEY, unknown)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[PREVIOUS_KEY] = Unbounded(shape=(*observation_spec.shape, self.width),
                                                   device=observation_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gain={self.gain}, dims={self.dims})"
