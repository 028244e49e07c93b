"""Episode metrics and their aggregation (docs/design.md, "Evaluation metrics").

Loop time models a real robot whose 50 Hz control loop waits for inference: each control step lasts
``max(DT, compute spent in it)``, where the compute of a step is the policy call made in it (and the
transform's own work); offloaded steps call nothing and last ``DT``. Simulator physics and rendering
are not counted: on a robot they are the world and the camera.

With an inference delay (``SRILOffload(delay=d)``, :mod:`sril_trl.transforms.latency`) the simulation
already runs the world on during the call: a sync call holds the last command for ``d`` control steps,
an async call executes ``d`` buffered steps, and those steps are in ``steps``. The compute is then not
added a second time: a call may take ``d + 1`` control periods (its chunk drives step ``T+d``), and only
the compute beyond that stalls the loop. An outer step lasts ``max(DT, compute - d DT) + (steps - 1) DT``,
so loop time equals robot time when ``d`` covers the compute (always with ``delay="measured"``) and
exceeds it when a fixed ``d`` is shorter than the real call. ``d = 0`` is the formula above.

Examples:
    >>> from sril_trl.evaluation.metrics import loop_time, wilson_interval
    >>> loop_time([0.05, 0.01], [1, 3], dt=0.02)  # a 50 ms call, then a 10 ms call + 2 offloaded steps
    0.11
    >>> loop_time([0.05, 0.07], [3, 2], dt=0.02, delays=[2, 1])  # d=2 allows 60 ms; d=1 allows 40: +30 ms
    0.13
    >>> [round(x, 3) for x in wilson_interval(45, 50)]
    [0.786, 0.957]
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from sril_trl.keys import DT

__all__ = ["EpisodeResult", "loop_time", "wilson_interval", "aggregate"]


def loop_time(compute_s: Sequence[float], steps: Sequence[int], dt: float = DT,
              delays: Sequence[int] | None = None) -> float:
    """Robot time of an episode whose outer step ``i`` spent ``compute_s[i]`` and ran ``steps[i]`` steps
    (``delays[i]``: its call's delay ``d``, whose waiting is inside ``steps[i]``; see the module docstring)."""
    compute = np.asarray(compute_s, dtype=float)
    steps = np.asarray(steps, dtype=float)
    if compute.shape != steps.shape:
        raise ValueError(f"compute_s and steps must have the same length, got {compute.shape} and {steps.shape}")
    if (steps < 1).any():
        raise ValueError("every outer step executes at least one control step")
    if delays is not None:
        delays = np.asarray(delays, dtype=float)
        if delays.shape != steps.shape:
            raise ValueError(f"delays and steps must have the same length, got {delays.shape} and {steps.shape}")
        compute = compute - delays * dt
    return round(float(np.sum(np.maximum(dt, compute) + (steps - 1) * dt)), 12)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z = 1.96)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class EpisodeResult:
    """What one evaluated episode did."""

    seed: int
    success: bool
    max_stage: int
    control_steps: int
    policy_calls: int
    offloaded_steps: int
    rendered_frames: int
    wall_s: float
    loop_time_s: float
    fault: bool = False
    error: str | None = None
    cor_mean: float = float("nan")
    extra: dict = field(default_factory=dict)

    @property
    def robot_time_s(self) -> float:
        return self.control_steps * DT

    def to_dict(self) -> dict:
        d = asdict(self)
        d["robot_time_s"] = self.robot_time_s
        return d


def _mean(values) -> float | None:
    """Mean of the defined values; None (JSON null) when there are none (e.g. no success)."""
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(values)) if values else None


def aggregate(results: Sequence[EpisodeResult], columns: Sequence[tuple[str, int]]) -> dict:
    """Stage-column rates and success (with a 95% interval) over all episodes; costs over successes.

    Costs are None when no episode succeeded.
    """
    n = len(results)
    wins = [r for r in results if r.success]
    stages = np.array([r.max_stage for r in results])
    lo, hi = wilson_interval(len(wins), n)
    return {
        "episodes": n,
        "successes": len(wins),
        "success_rate": len(wins) / n if n else None,
        "success_ci95": [lo, hi] if n else None,
        "stage_rates": {name: float(np.mean(stages >= low)) if n else None for name, low in columns},
        "steps_mean": _mean([r.control_steps for r in wins]),
        "robot_time_s": _mean([r.robot_time_s for r in wins]),
        "loop_time_s": _mean([r.loop_time_s for r in wins]),
        "wall_s": _mean([r.wall_s for r in wins]),
        "policy_calls_mean": _mean([r.policy_calls for r in wins]),
        "offloaded_steps_mean": _mean([r.offloaded_steps for r in wins]),
        "rendered_frames_mean": _mean([r.rendered_frames for r in wins]),
        "faults": sum(r.fault for r in results),
        "errors": sum(r.error is not None for r in results),
        **_latency_summary(results, wins),
    }


def _latency_summary(results: Sequence[EpisodeResult], wins: Sequence[EpisodeResult]) -> dict:
    """A delayed evaluation's mean delay per call (all episodes) and held steps (successes); {} otherwise."""
    timed = [r for r in results if "delay_steps" in r.extra]
    if not timed:
        return {}
    calls = sum(r.policy_calls for r in timed)
    return {
        "delay_mean": sum(r.extra["delay_steps"] for r in timed) / calls if calls else None,
        "held_steps_mean": _mean([r.extra["held_steps"] for r in wins if "held_steps" in r.extra]),
    }
