"""Inference latency inside the control loop: delayed chunks, executed synchronously or asynchronously.

On a real robot the world keeps moving while the policy computes. As in Real-Time Chunking (Black et al.,
NeurIPS 2025), an inference started on the observation of control step ``T`` delivers its chunk ``d``
control steps later, and the steps in between run on what the robot already has.
:class:`~sril_trl.transforms.offload.SRILOffload` takes ``delay=d`` (an int >= 0, or ``"measured"``:
``d = ceil(compute / DT) - 1`` from the timed policy call, so a call that fits in one control period has
``d = 0``) and ``execution="sync" | "async"``. This module is its timeline (:func:`plan_delayed_step`),
the same for the three modes.

Two clocks: the world's (control steps, robot time) and the plan's (the step of the demonstration-time
plan that the ensemble's buffer index 0 stands for). Without a delay they move together.

The timeline of one outer step (one policy call on the observation of world step ``T``; its chunk ``c_T``
predicts ``K`` consecutive plan steps from the one the robot is at):

* ``sync`` (the standard blocking loop: pi0's synchronous execution, LeRobot's default evaluation): steps
  ``T .. T+d-1`` hold the last command while the policy computes. The robot stands still, and so does
  the plan's clock: the world (a conveyor, a falling object) moves on. The chunk then joins the ensemble
  whole, at the plan step where the call was made, and step ``T+d`` executes its first prediction
  (ensembled with the older chunks' predictions for that plan step, which waited as well). The mode's
  extra steps follow in the same outer step, exactly as without a delay: act_te has none, act_chunk runs
  the rest of the chunk (``K-1`` steps), sril runs ``min(mcod, K-1)`` offloaded steps when ``COR`` of the
  next plan step passes ``cot`` and ``mced`` predictions cover it. The outer step is ``d + 1 + E`` steps
  and returns the observation after its last step. So a delay only costs waiting: the executed commands
  are the undelayed loop's (on the observations the world presents), with ``d`` held steps before each
  call's first one.
* ``async`` (inference runs beside execution; Real-Time Chunking's setting), ``d >= 1``: the chunk joins
  the ensemble at world step ``T+d``, and its predictions for ``T .. T+d-1`` are dropped, because they are
  already in the past when it arrives (a call that ends during control period ``T+d`` drives step
  ``T+d``, the undelayed loop's convention too). Steps ``T .. T+d-1`` run from the ensemble of the chunks
  already in the buffer, holding the last command where none covers a step. The outer step returns the
  observation of ``T+d``, on which the next call starts at once. In steady state the robot never waits.
  Extra steps can run before that next call: act_te has none. sril offloads ``min(mcod, K-2d)`` steps when
  ``COR_{T+d} > cot`` and ``mced`` predictions cover ``T+d``. act_chunk runs the chunk open loop for
  ``K-2d`` steps and leaves its last ``d`` for the next call's flight, so that a call with the same delay
  delivers as the chunk runs out (LeRobot's async inference with the ideal queue threshold). The outer step
  is ``d + E`` steps, and the ``d`` in-flight steps of the next call stay inside the newest chunk:
  ``d + E + d <= K``. A chunk that arrives ``d >= K`` steps late is dropped whole, and the robot holds.
* ``d = 0``: both modes are the undelayed loop. The chunk joins at ``T``, step ``T`` runs from it, then
  the mode's extra steps run (``E <= K-1``). A fixed ``delay=0`` takes the transform's undelayed code path.
* The first call of an episode has an empty buffer: both modes hold the start command for its ``d`` steps
  (the robot is switched on and waits for its first chunk).
* A held step repeats the last position command (``("observation", "last_action")`` at the call, or the
  last step executed before it in the same outer step), with zero velocity feed-forward in the dims past
  that command's width.
* Offloaded steps call nothing, so they add no delay. Only the last step of an outer step is rendered.
  ``("sril", "steps")`` counts every executed step, held ones included. ``("sril", "offloaded")`` counts
  the extra steps ``E``. ``("sril", "delay")`` and ``("sril", "held")`` hold ``d`` and the held steps.

Worked example: act_te, K = 4, d = 2. ``cT[i]`` is the prediction of the call on the observation of world
step ``T`` for its ``i``-th plan step, ``{..}`` an ensemble, ``h`` the start command and ``h'`` the
command of the step before the call.

====  ==================  =====================================  ===============================
call  observation of      sync: step (command)                   async: step (command)
====  ==================  =====================================  ===============================
1     0                   0 h, 1 h, 2 c0[0]                      0 h, 1 h; c0 joins at 2
2     sync 3, async 2     3 h', 4 h', 5 {c0[1], c3[0]}           2 c0[2], 3 c0[3]; c2 joins at 4
3     sync 6, async 4     6 h', 7 h', 8 {c0[2], c3[1], c6[0]}    4 c2[2], 5 c2[3]; c4 joins at 6
====  ==================  =====================================  ===============================

Sync waits 2 of every 3 steps and executes the undelayed loop's plan (every prediction at the plan step it
was made for). Async keeps moving (2 steps per call, and nothing is held after the first call), but every
step it executes was predicted from an observation ``d`` to ``2d-1`` steps old.

Loop time (:func:`sril_trl.evaluation.metrics.loop_time`): with a delay, the waiting is already inside the
robot's steps (the held steps of sync; in async the robot does not wait), so the compute is not added a
second time. An outer step lasts ``steps x DT``, plus ``compute - (d+1) DT`` when the call took longer
than the ``d+1`` periods its delay allows (a fixed ``d`` below the real compute). With
``delay="measured"`` that never happens, and loop time equals robot time.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.envs import TransformedEnv
    >>> from sril_trl.envs import make_env
    >>> from sril_trl.transforms import SRILOffload
    >>> hold = TensorDictModule(  # a "policy" that predicts holding the current command
    ...     lambda q: q.unsqueeze(-2).expand(*q.shape[:-1], 4, 14).clone(),
    ...     in_keys=[("observation", "last_action")], out_keys=[("vla_action", "chunk")])
    >>> for execution in ("sync", "async"):
    ...     env = TransformedEnv(make_env("transfer_cube", obs="state", seed=0, max_steps=9),
    ...                          SRILOffload(4, mode="act_te", delay=2, execution=execution))
    ...     r = env.rollout(100, hold)
    ...     print(execution, r["next", "sril", "steps"].flatten().tolist(), r["next", "sril", "held"].flatten().tolist())
    sync [3, 3, 3] [2, 2, 2]
    async [2, 2, 2, 2, 1] [2, 0, 0, 0, 0]
    >>> measured_delay(torch.tensor([0.005, 0.02, 0.021, 0.243]), dt=0.02).tolist()
    [0, 0, 1, 12]
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from sril_trl.transforms.ensemble import ChunkEnsemble

__all__ = ["EXECUTIONS", "MEASURED", "SYNC_TIMELINE", "check_delay", "check_execution", "measured_delay", "max_covering",
           "DelayedStep", "plan_delayed_step", "hold_uncovered"]

EXECUTIONS = ("sync", "async")
#: ``delay="measured"``: each call's delay comes from its measured compute time
MEASURED = "measured"
#: the sync timeline, as cached results name it: the plan waits with the robot (the results of the earlier
#: sync, which skipped the waited predictions, lack it and are refused)
SYNC_TIMELINE = "plan waits"


def check_delay(delay) -> int | str:
    """``delay`` if it is an int >= 0 or ``"measured"`` (else ``ValueError``)."""
    if delay == MEASURED and isinstance(delay, str):
        return delay
    if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
        raise ValueError(f"SRILOffload: delay must be an int >= 0 or {MEASURED!r}, got {delay!r}")
    return delay


def check_execution(execution) -> str:
    if execution not in EXECUTIONS:
        raise ValueError(f"SRILOffload: execution must be one of {list(EXECUTIONS)}, got {execution!r}")
    return execution


def measured_delay(compute_s: torch.Tensor, dt: float) -> torch.Tensor:
    """``d = ceil(compute / dt) - 1`` (>= 0, int64): the control steps a call of ``compute_s`` seconds
    spans beyond its own period. A relative 1e-9 absorbs float noise (a call of exactly ``k dt`` has
    ``d = k - 1``)."""
    compute = torch.as_tensor(compute_s, dtype=torch.float64)
    if not bool(torch.isfinite(compute).all()) or bool((compute < 0).any()):
        raise ValueError(f"SRILOffload: measured compute times must be finite and >= 0 s, got {compute.tolist()}")
    periods = torch.ceil(compute / dt * (1 - 1e-9))
    return (periods.long() - 1).clamp_min_(0)


def max_covering(chunk_size: int, delay: int, execution: str) -> int:
    """The most predictions that can cover the step an offloading decision looks at, for a fixed ``delay``.

    ``sync``: the plan's clock stops while the robot waits, so on the plan's clock the calls are at least one
    step apart, as without a delay: ``K-1`` (the delay costs waiting, not ensembling). ``async``: a chunk of
    the call on the observation of ``s`` covers ``s+d .. s+K-1`` (it arrives at ``s+d``), the calls are at
    least ``d`` steps apart (``d >= 1``) and the decision looks at ``T+d``, so at most ``(K-1-d) // d + 1``
    predictions cover it; ``K-1`` at ``d = 0``. An ``mced`` above this never offloads.

    Examples:
        >>> max_covering(50, 0, "sync"), max_covering(50, 12, "sync")
        (49, 49)
        >>> max_covering(50, 8, "async"), max_covering(50, 12, "async"), max_covering(10, 10, "async")
        (6, 4, 0)
    """
    K, d = chunk_size, delay
    if d == 0 or execution == "sync":
        return K - 1
    return max((K - 1 - d) // d + 1, 0)


class DelayedStep(NamedTuple):
    """The plan of one delayed outer step, per env (``N`` envs, ``n_max`` planned steps at most)."""

    buffer: torch.Tensor  # the ensemble after the join; index 0 = step T+d
    actions: torch.Tensor  # [N, n_max, A] commands of steps T .. T+n_max-1 (float64)
    n_plan: torch.Tensor  # [N] steps to execute (0 for envs the caller does not step)
    n_max: int
    cor: torch.Tensor  # [N] COR of the step the offloading decision looked at
    delay: torch.Tensor  # [N] d
    mandatory: torch.Tensor  # [N] steps the call costs (sync d+1; async max(d, 1)): offloaded = steps - this
    held: torch.Tensor  # [N, n_max] bool: the step holds the last command (no prediction covers it)


def plan_delayed_step(
    ensemble: ChunkEnsemble,
    buf: torch.Tensor,
    x: torch.Tensor,
    delay: torch.Tensor,
    last_command: torch.Tensor,
    *,
    mode: str,
    execution: str,
    cot: float,
    mced: int,
    mcod: int,
    outer: torch.Tensor | None = None,
) -> DelayedStep:
    """Plan the outer step of a call whose chunk ``x`` [N, K, A] arrives ``delay`` [N] steps late.

    ``buf`` is the ensemble at the call (index 0 = step ``T``), ``last_command`` [N, w] the command
    executed before ``T`` (``w <= A``; dims past ``w`` are held at 0), ``outer`` the caller's ``"_step"``
    mask (envs outside it keep their buffer and execute nothing). See the module docstring for the rules.
    """
    n, K, A = x.shape
    device = x.device
    is_async = execution == "async"
    if is_async:  # the plan moved on during the flight: the buffer advances, the chunk's past is dropped
        uniform = bool((delay == delay[0]).all())
        advance = int(delay[0]) if uniform else delay
        joined = ensemble.add(ensemble.shift(buf, advance), x, drop=advance)
    else:  # sync: the plan's clock stopped with the robot; the whole chunk joins where the call was made
        joined = ensemble.add(buf, x)
    if outer is not None:
        joined = torch.where(outer.view(n, 1, 1), joined, buf)
    if is_async:
        mandatory = delay.clamp_min(1)
        decide = (delay == 0).long()  # joined index of the first step after the mandatory ones
        # extra steps the newest chunk still covers, leaving the next call's d in-flight steps in it
        cap = (K - mandatory - delay).clamp_min(0)
    else:
        mandatory = delay + 1
        decide = torch.ones_like(delay)
        cap = torch.full_like(delay, K - 1)
    cor, count = ensemble.cor_at(joined, decide)
    if mode == "act_te":
        extra = torch.zeros_like(delay)
    elif mode == "act_chunk":
        extra = cap
    else:
        extra = ((cor > cot) & (count >= mced)).long() * cap.clamp_max(mcod)
    n_plan = mandatory + extra
    if outer is not None:
        n_plan = n_plan * outer
    n_max = max(1, int(n_plan.max()))

    steps = torch.arange(n_max, device=device).expand(n, n_max)
    # the joined buffer's index of step T+i: async, its plan step T+i; sync, the held steps i < d are
    # outside the plan and step T+i runs plan step T+i-d
    index = steps - delay.unsqueeze(-1)
    actions, covered = _pick(*ensemble.covered_mean(joined), index)
    in_flight = index < 0
    if is_async and bool(in_flight.any()):  # before the join: the chunks already in the buffer
        old_actions, old_covered = _pick(*ensemble.covered_mean(buf), steps)
        actions = torch.where(in_flight.unsqueeze(-1), old_actions, actions)
        covered = torch.where(in_flight, old_covered, covered)
    actions = hold_uncovered(actions, covered, last_command.to(actions.dtype))
    return DelayedStep(joined, actions, n_plan, n_max, cor, delay, mandatory, ~covered)


def _pick(mean: torch.Tensor, covered: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``mean`` [N, K, A] and ``covered`` [N, K] at buffer steps ``index`` [N, n] (outside 0..K-1: uncovered)."""
    n, K, A = mean.shape
    inside = (index >= 0) & (index < K)
    safe = index.clamp(0, K - 1)
    return mean.gather(1, safe.unsqueeze(-1).expand(*safe.shape, A)), covered.gather(1, safe) & inside


def hold_uncovered(actions: torch.Tensor, covered: torch.Tensor, last_command: torch.Tensor) -> torch.Tensor:
    """``actions`` [N, n, A] with each uncovered step replaced by the command before it: the last covered
    step's, or ``last_command`` [N, w] before the first; dims ``w..A-1`` of a held step are 0 (no velocity
    feed-forward while holding).

    Examples:
        >>> a = torch.tensor([[[1.0, 5.0], [0.0, 0.0], [2.0, 6.0], [0.0, 0.0]]])
        >>> covered = torch.tensor([[False, False, True, False]])
        >>> hold_uncovered(a, covered, torch.tensor([[9.0]]))[0].tolist()
        [[9.0, 0.0], [9.0, 0.0], [2.0, 6.0], [2.0, 0.0]]
    """
    n, steps, A = actions.shape
    w = min(last_command.shape[-1], A)
    start = actions.new_zeros(n, 1, A)
    start[:, 0, :w] = last_command[:, :w]
    source = torch.where(covered, torch.arange(steps, device=actions.device), -1).cummax(1).values + 1
    filled = torch.cat([start, actions], 1).gather(1, source.unsqueeze(-1).expand(n, steps, A))
    if w < A:
        filled[..., w:] = filled[..., w:] * covered.unsqueeze(-1)
    return filled
