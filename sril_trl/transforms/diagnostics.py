"""The per-outer-step diagnostics of :class:`~sril_trl.transforms.offload.SRILOffload` and their episode totals.

Written into ``"next"`` under :data:`DIAG_KEY` (declared in the observation spec), each int64/float [1]
per env: ``cor`` the COR the offloading decision looked at, ``steps`` the control steps executed,
``offloaded`` the steps executed without a policy call of their own, ``rendered`` the frames the base
env rendered; with a delay (``delay != 0``) also ``delay`` (the call's ``d``) and ``held`` (the steps
that held the last command).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded

__all__ = ["DIAG_KEY", "diagnostics_spec", "write_diagnostics", "episode_totals"]

#: root of the per-outer-step diagnostics written by SRILOffload
DIAG_KEY = "sril"
#: the diagnostics of a delayed transform, after the four of every transform
DELAY_FIELDS = ("delay", "held")


def diagnostics_spec(batch, device, delayed: bool) -> Composite:
    shape = (*batch, 1)
    fields = {"cor": Unbounded(shape=shape, dtype=torch.float32, device=device)}
    for name in ("steps", "offloaded", "rendered") + (DELAY_FIELDS if delayed else ()):
        fields[name] = Unbounded(shape=shape, dtype=torch.int64, device=device)
    return Composite(fields, shape=batch, device=device)


def write_diagnostics(td: TensorDictBase, batch, cor, steps, offloaded, rendered, delay=None, held=None) -> None:
    values = {"cor": cor, "steps": steps, "offloaded": offloaded, "rendered": rendered}
    if delay is not None:
        values.update(delay=delay, held=held)
    td.set(DIAG_KEY, TensorDict(values, batch_size=batch))


def episode_totals(rollout: TensorDictBase) -> dict[str, torch.Tensor]:
    """Per-episode totals of a rollout of an env transformed by :class:`SRILOffload`.

    Sums the ``("next", "sril", ...)`` diagnostics over the time dim (the last batch dim) up to and
    including each env's first done step (later steps belong to another episode, or repeat the last
    step of a finished env under ``rollout(break_when_all_done=True)``). Frames rendered by the reset
    are not counted.

    Returns:
        dict of int64 tensors of the rollout's leading batch shape (0-dim for a single env):
        ``control_steps``, ``policy_calls``, ``offloaded_steps``, ``rendered_frames``; with a delayed
        transform (``delay != 0``) also ``held_steps`` (steps that held the last command) and
        ``delay_steps`` (the sum of the calls' delays ``d``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> steps = torch.tensor([[1], [5], [5]])
        >>> rollout = TensorDict({"next": {
        ...     "sril": {"steps": steps, "offloaded": steps - 1, "rendered": torch.ones(3, 1).long()},
        ...     "done": torch.tensor([[False], [True], [False]])}}, [3])
        >>> {k: int(v) for k, v in episode_totals(rollout).items()}
        {'control_steps': 6, 'policy_calls': 2, 'offloaded_steps': 4, 'rendered_frames': 2}
    """
    time_dim = rollout.batch_dims - 1
    if time_dim < 0:
        raise ValueError("episode_totals: expected a rollout with a time dim (batch_dims >= 1)")
    diag = rollout.get(("next", DIAG_KEY), None)
    if diag is None:
        raise KeyError(f"episode_totals: the rollout has no ('next', {DIAG_KEY!r}) diagnostics (SRILOffload)")
    steps = diag.get("steps")
    done = rollout.get(("next", "done"), None)
    if done is None:
        valid = torch.ones_like(steps, dtype=torch.bool)
    else:
        done = done.reshape(steps.shape).long()
        valid = (done.cumsum(time_dim) - done) == 0  # no done before this step

    def total(value: torch.Tensor) -> torch.Tensor:
        return (value * valid).sum(time_dim).squeeze(-1)

    out = {
        "control_steps": total(steps),
        "policy_calls": total((steps > 0).long()),
        "offloaded_steps": total(diag.get("offloaded")),
        "rendered_frames": total(diag.get("rendered")),
    }
    for name, key in (("held_steps", "held"), ("delay_steps", "delay")):  # a delayed transform's
        value = diag.get(key, None)
        if value is not None:
            out[name] = total(value * (steps > 0))  # calls only (a masked env reports its delay too)
    return out
