"""The public :func:`evaluate` (``sril_trl.evaluation.evaluate``) and :func:`sweep_cot`.

The top layer of the evaluation: :func:`evaluate` runs the episodes in this process
(:func:`sril_trl.evaluation.rollout.evaluate`, the serial rollout) or, with ``workers=N``, on N local
processes (:func:`sril_trl.evaluation.sharded.evaluate_on_workers`, which runs the serial rollout on each).
Neither of the two imports this module.

Examples:
    >>> from sril_trl.evaluation import evaluate
    >>> from sril_trl.modules import make_policy
    >>> policy = make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1).eval()
    >>> report = evaluate(policy, "transfer_cube", "act_te", episodes=2, max_steps=6, progress=False)
    >>> report["seeds"], [e["control_steps"] for e in report["episodes"]]
    ([100000, 100001], [6, 6])
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from sril_trl.evaluation import rollout, sharded

__all__ = ["evaluate", "sweep_cot"]


def evaluate(
    policy,
    task: str,
    variant: str,
    *,
    episodes: int = 50,
    seed: int = 100_000,
    max_steps: int | None = None,
    video: str | Path | None = None,
    progress: bool = True,
    gains=None,
    feedforward: bool = False,
    workers: int = 1,
    **offload_kwargs,
) -> dict | None:
    """Evaluate ``policy`` on ``episodes`` seeded episodes (seeds ``seed .. seed + episodes - 1``).

    The arguments and the report are those of the serial :func:`sril_trl.evaluation.rollout.evaluate`
    (``gains``, ``feedforward``, ``video``, ``offload_kwargs`` such as ``delay=4, execution="async"``).

    Sharded: ``workers=N`` runs the episodes on N local processes
    (:func:`~sril_trl.evaluation.sharded.evaluate_on_workers`); inside a ``torch.distributed`` job (``torchrun``)
    every rank calls this, runs every world-size-th seed and rank 0 returns the report of all of them (the
    others None). Each episode keeps its seed, so the episodes are those of a serial run.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
    kwargs = dict(episodes=episodes, seed=seed, max_steps=max_steps, video=video, progress=progress, gains=gains,
                  feedforward=feedforward, **offload_kwargs)
    if workers != 1:
        return sharded.evaluate_on_workers(workers, policy, task, variant, **kwargs)
    return rollout.evaluate(policy, task, variant, **kwargs)


def sweep_cot(policy, task: str, cots: Sequence[float], **kwargs) -> list[dict]:
    """``evaluate(..., variant="sril", cot=c)`` for each COT (paper Fig. 5)."""
    return [dict(cot=c, **evaluate(policy, task, "sril", cot=c, **kwargs)["summary"]) for c in cots]
