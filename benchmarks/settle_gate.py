"""Does waiting for the arm close the recorded-data gap on the stock servos? (issue 27, item 4)

Policies trained on stride-N demos recorded on the stock servos, rolled out 3x faster on the same servos,
see joint states that trail their commands 1.4-2x further than in training (``benchmarks/observation_lag.py``).
A command lead (``benchmarks/command_lead.py``) made that worse. :class:`~sril_trl.transforms.settle.SettleGate`
does the opposite: it re-sends a command for up to ``max_hold`` steps until the arm joints are within a
tolerance of it (mean over the 12 arm joints), so the arm arrives before the policy plans the next step,
at the cost of the held steps' robot time. This script evaluates checkpoints under each (tolerance, hold)
point, on validation seeds only (200000..), with the ``sril`` execution and each checkpoint's calibrated
COT/MCOD for those servos. Steps and robot time count the held steps.

Usage::

    .venv/bin/python benchmarks/settle_gate.py --task bimanual_insertion \\
        --run runs/bench/recorded/runs/bimanual_insertion/act_stride3_stock_s0,... \\
        --gains stock --points inf:0,0.6:1,0.6:3,0.4:3 --episodes 20 [--json out.json]

A point is ``TOLERANCE_DEG:MAX_HOLD``; ``inf:0`` is the ungated baseline, measured in the same run.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling script, when loaded by path (tests)
from command_lead import evaluate_with, pooled  # noqa: E402

from sril_trl.keys import DT  # noqa: E402
from sril_trl.transforms.settle import SettleGate  # noqa: E402


def parse_points(text: str) -> list[tuple[float, int]]:
    """``"inf:0,0.6:2"`` -> ``[(inf, 0), (0.6, 2)]`` (tolerance in degrees, max hold in steps)."""
    points = []
    for item in text.split(","):
        tol, sep, hold = item.partition(":")
        if not sep:
            raise SystemExit(f"settle_gate: a point is TOLERANCE_DEG:MAX_HOLD, got {item!r}")
        points.append((float(tol), int(hold)))
    return points


def table(rows: list[dict]) -> str:
    lines = ["| tolerance (deg) | max hold | success | 95% CI | per checkpoint | steps | held steps | robot time |",
             "|---:|---:|---:|---:|---|---:|---:|---:|"]
    for point in dict.fromkeys((r["tolerance_deg"], r["max_hold"]) for r in rows):
        group = [r for r in rows if (r["tolerance_deg"], r["max_hold"]) == point]
        wins, n, lo, hi, steps, held = pooled(group, "steps_mean", "held_mean")
        fmt = (lambda v, f: "-" if v is None else format(v, f))
        lines.append(f"| {point[0]:g} | {point[1]} | {wins / n:.0%} | {lo:.0%}-{hi:.0%} | "
                     f"{'/'.join(str(r['successes']) for r in group)} | {fmt(steps, '.0f')} | {fmt(held, '.0f')} | "
                     f"{'-' if steps is None else f'{steps * DT:.2f} s'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--run", required=True, help="comma-separated checkpoint folders")
    parser.add_argument("--gains", default="stock")
    parser.add_argument("--points", default="inf:0,0.6:1,0.6:3,0.4:3", help="TOLERANCE_DEG:MAX_HOLD,...")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=200_000, help="validation seeds by default")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for tol_deg, hold in parse_points(args.points):
        for run in args.run.split(","):
            gate = SettleGate(math.radians(tol_deg) if math.isfinite(tol_deg) else math.inf, max_hold=hold)
            row = evaluate_with(run, args.task, args.gains, gate, args.episodes, args.seed)
            rows.append({**row, "tolerance_deg": tol_deg, "max_hold": hold})
    print(f"{platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}; {args.task} on {args.gains} "
          f"servos, seeds {args.seed}.. ({args.episodes} per checkpoint), sril execution, calibrated COT\n")
    print(table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": platform.platform(), "task": args.task, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
