"""Sharded evaluation: the episodes of one :func:`~sril_trl.evaluation.evaluate` call on several local processes.

The middle layer: each rank runs the serial :func:`sril_trl.evaluation.rollout.evaluate` on its share of the
seeds; :mod:`~sril_trl.evaluation.api` (the public ``evaluate``) calls :func:`evaluate_on_workers` above it.

``evaluate(..., workers=N)`` (``sril eval --workers N``, ``sril bench --workers N``) calls
:func:`evaluate_on_workers`: N ranks started by torch's elastic agent (what ``torchrun --standalone`` runs),
each running every N-th seed; rank 0 gathers the per-episode results and builds the one report. Each episode
keeps its seed, so the episodes are those of the serial run; only the timings differ. On several machines,
``torchrun ... -m sril_trl eval`` shards the same way over the whole job.

The ranks of an evaluation that renders nothing (state observations, no video) are forked from this process
(they start in milliseconds, with the policy already in memory); one that renders is spawned (an EGL
context does not survive a fork), which re-imports the libraries first (seconds).

A worker that dies without an error (``kill -9``, the OOM killer) is one :class:`~sril_trl.errors.DistributedError`
naming it, its seeds and how it ended (``worker 1 of 2 (25 episodes, seeds 100001, 100003, ..., 100049) was
killed by SIGKILL; ...``); an error a worker raises is re-raised as it was.

Examples:
    >>> from sril_trl.evaluation import evaluate
    >>> from sril_trl.modules import make_policy
    >>> policy = make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1).eval()
    >>> serial = evaluate(policy, "transfer_cube", "act_te", episodes=3, max_steps=8, progress=False)
    >>> sharded = evaluate(policy, "transfer_cube", "act_te", episodes=3, max_steps=8, progress=False, workers=2)
    >>> drop = ("wall_s", "loop_time_s")  # timings
    >>> [{k: v for k, v in e.items() if k not in drop} for e in sharded["episodes"]] == [
    ...     {k: v for k, v in e.items() if k not in drop} for e in serial["episodes"]]
    True
"""
from __future__ import annotations

import logging

from sril_trl import distributed, launcher
from sril_trl.evaluation import rollout

__all__ = ["evaluate_on_workers", "start_method_for", "worker_seeds"]

logger = logging.getLogger(__name__)


def start_method_for(policy, video=None) -> str:
    """``"fork"`` when the evaluation renders nothing (a state policy without video), else ``"spawn"``."""
    return "fork" if policy.config.get("obs") == "state" and not video else "spawn"


def worker_seeds(seed: int, episodes: int, worker: int, workers: int) -> list[int]:
    """The seeds worker ``worker`` of ``workers`` runs (the episodes are dealt out round-robin).

    Examples:
        >>> worker_seeds(100_000, 5, 1, 2)
        [100001, 100003]
    """
    return [seed + i for i in distributed.shard(range(episodes), rank=worker, world=workers)]


def _seeds_text(seeds: list[int]) -> str:
    """``"25 episodes, seeds 100001, 100003, ..., 100049"`` (every seed when there are few)."""
    if not seeds:
        return "no episodes"
    if len(seeds) == 1:
        return f"1 episode, seed {seeds[0]}"
    shown = ", ".join(map(str, seeds)) if len(seeds) <= 4 else f"{seeds[0]}, {seeds[1]}, ..., {seeds[-1]}"
    return f"{len(seeds)} episodes, seeds {shown}"


def _evaluate_rank(policy, task: str, variant: str, kwargs: dict):
    """One rank's share: the serial evaluation (inside the launched job it runs every world-size-th seed)."""
    return rollout.evaluate(policy, task, variant, **kwargs)


def evaluate_on_workers(workers: int, policy, task: str, variant: str, **kwargs) -> dict:
    """:func:`~sril_trl.evaluation.evaluate` ``(policy, task, variant, **kwargs)`` on ``workers`` local
    processes (one torch thread each); returns the report of all the episodes.

    Refused inside a ``torch.distributed`` job (the evaluation shards over its ranks already) and beyond the
    machine's cores (:func:`~sril_trl.launcher.check_local_processes`).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if workers == 1:
        return _evaluate_rank(policy, task, variant, kwargs)
    if distributed.is_initialized() or distributed.env_world_size() > 1:
        raise distributed.DistributedError(
            f"workers={workers} inside a torch.distributed job: the evaluation already shards over its "
            f"{max(distributed.world_size(), distributed.env_world_size())} ranks; leave workers at 1")
    launcher.check_local_processes(workers, "cpu", "workers")
    method = start_method_for(policy, kwargs.get("video"))
    logger.debug("evaluating %s/%s on %d %sed workers", task, variant, workers, method)
    try:
        return launcher.launch(_evaluate_rank, policy, task, variant, kwargs, nproc=workers, start_method=method)
    except launcher.RankDiedError as err:
        seeds = worker_seeds(kwargs.get("seed", 100_000), kwargs.get("episodes", 50), err.rank, workers)
        others = "the other worker was" if workers == 2 else "the other workers were"
        raise distributed.DistributedError(
            f"worker {err.rank} of {workers} ({_seeds_text(seeds)}) {err.how}; {others} stopped and no report was "
            "written") from None
