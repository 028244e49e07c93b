"""Success rate of the scripted experts' joint-space replays, per task, over seeded episodes.

Each episode is one :func:`sril_trl.envs.run_expert` call (end-effector rollout, then its joint
replay, which is what ``sril record`` keeps); seeds are ``--seed``, ``--seed + 1``, ... Prints a
Markdown table: success rate with a 95% Wilson interval, the two Table I column rates (from the
replay's max stage), the mean control step of first success over successful episodes, and the
failed seeds.

    python benchmarks/expert_success.py --tasks bimanual_stack transfer_restore --episodes 50
    python benchmarks/expert_success.py --tasks all --episodes 20 --json results.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sril_trl.envs import TASKS, run_expert  # noqa: E402
from sril_trl.envs.tasks.base import MAX_STAGE  # noqa: E402


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def evaluate(task: str, episodes: int, seed: int, progress: bool = True) -> dict:
    """Run ``episodes`` expert episodes of ``task``; success, max stages and first-success steps."""
    max_stages, first_success, failed = [], [], []
    start = time.perf_counter()
    for s in tqdm(range(seed, seed + episodes), desc=task, disable=not progress, leave=False):
        episode, success = run_expert(task, s)
        stage = episode["next", "stage"][:, 0].numpy()
        max_stages.append(int(stage.max()))
        if success:
            first_success.append(int(np.argmax(stage >= MAX_STAGE)) + 1)  # control steps taken
        else:
            failed.append(s)
    n_ok = episodes - len(failed)
    low, high = wilson_interval(n_ok, episodes)
    return {
        "task": task,
        "episodes": episodes,
        "success_rate": n_ok / episodes,
        "ci95": [low, high],
        "columns": TASKS[task].column_rates(max_stages),
        "mean_first_success_step": float(np.mean(first_success)) if first_success else float("nan"),
        "max_steps": TASKS[task].max_steps,
        "failed_seeds": failed,
        "seconds_per_episode": (time.perf_counter() - start) / episodes,
    }


def markdown(results: list[dict]) -> str:
    lines = [
        "| task | episodes | success | 95% CI | columns | first success step (mean) | max_steps "
        "| failed seeds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        cols = ", ".join(f"{k} {v:.0%}" for k, v in r["columns"].items())
        lines.append(
            f"| {r['task']} | {r['episodes']} | {r['success_rate']:.0%} | "
            f"{r['ci95'][0]:.0%}-{r['ci95'][1]:.0%} | {cols} | {r['mean_first_success_step']:.0f} | "
            f"{r['max_steps']} | {r['failed_seeds'] or '-'} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["all"], help=f"task ids or 'all' ({sorted(TASKS)})")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--json", help="also write the results to this JSON file")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    tasks = sorted(TASKS) if args.tasks == ["all"] else args.tasks
    for task in tasks:
        if task not in TASKS:
            parser.error(f"unknown task {task!r}; known tasks: {sorted(TASKS)}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    results = [evaluate(t, args.episodes, args.seed, progress=not args.no_progress) for t in tasks]
    print(markdown(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
