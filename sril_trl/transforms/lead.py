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

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> lead = CommandLead(gain=0.5)
    >>> def command(a):
    ...     return lead.inv(TensorDict({"action": torch.tensor(a)}, []))["action"].tolist()
    >>> command([0.0, 1.0]), command([1.0, 1.0]), command([3.0, 1.0])
    ([0.0, 1.0], [1.5, 1.0], [4.0, 1.0])
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from sril_trl.keys import ACTION_KEY

__all__ = ["CommandLead"]


class CommandLead(Transform):
    """Executes ``a_t + gain * (a_t - a_{t-1})`` on the ``dims`` of the action (all by default).

    Args:
        gain: command steps of lead (>= 0; 0 is the identity).
        dims: the action dims that get the lead (e.g. the arm joints only); default all.
        action_key: the action entry.

    The previous command is kept per env and forgotten at its reset (``"_reset"`` masks honoured).
    """

    def __init__(self, gain: float, dims: Sequence[int] | None = None, action_key: NestedKey = ACTION_KEY):
        if not gain >= 0:
            raise ValueError(f"CommandLead: gain must be >= 0, got {gain!r}")
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.gain = float(gain)
        self.dims = None if dims is None else list(dims)
        self.action_key = action_key
        self._prev: torch.Tensor | None = None
        self._known: torch.Tensor | None = None

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        if self.gain == 0.0:
            return tensordict
        if self._prev is None or self._prev.shape != action.shape:
            self._prev = action.detach().clone()
            self._known = torch.zeros(action.shape[:-1], dtype=torch.bool, device=action.device)
        step = action - self._prev
        step = torch.where(self._known.unsqueeze(-1), step, torch.zeros_like(step))
        if self.dims is not None:
            mask = torch.zeros(action.shape[-1], dtype=torch.bool, device=action.device)
            mask[self.dims] = True
            step = step * mask
        self._prev = action.detach().clone()
        self._known = torch.ones_like(self._known)
        return tensordict.set(self.action_key, action + self.gain * step)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None or self._known is None:
            self._prev = self._known = None
        else:
            self._known = self._known & ~reset.reshape(self._known.shape)
        return tensordict_reset

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gain={self.gain}, dims={self.dims})"
