"""SRIL's offloading knobs chosen for the blocking loop, on validation seeds, then one reported row (issue 24).

Under ``execution="sync"`` with delay d every policy call holds the robot d control steps while the world
moves on; an offloaded step does not call and does not wait. The COT / MCOD that ``sril calibrate`` picks
with d = 0 are the wrong ones there: on the conveyor the belt moves d steps during each hold, so
consecutive chunks disagree, COR stays under a high COT and every step becomes a call. This script runs the
SRIL executor (``sril_act``: ACT's network, SRIL's ensemble and offloading) over a grid of COT x MCOD at
the deployed delay on *validation* seeds (200000..), picks the most successful point (ties: fewer steps),
and evaluates only that one on the reported seeds (100000..), beside the default knobs.

Each point is one :func:`~sril_trl.evaluation.latency.run_latency_sweep` (cached per point under
``--root``/``val_cot<C>_mcod<M>`` and ``report_*``), so the command can be repeated until done. Writes
``--root``/``summary.json`` (grid, choice, reported rows) and ``table.md``.

    python benchmarks/blocking_offload.py --task conveyor_handover \\
        --act-run runs/bench/conveyor/runs/conveyor_handover/act_s0,runs/bench/conveyor/runs/conveyor_handover/act_s1 \\
        --delay 12 --cots 0.9,0.7,0.5 --mcods 10,20,30 --max-steps 1500
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

VALIDATION_SEED = 200_000
REPORT_SEED = 100_000

logger = logging.getLogger("blocking_offload")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="conveyor_handover")
    p.add_argument("--act-run", required=True, help="ACT-network checkpoints, comma-separated (one per seed)")
    p.add_argument("--delay", type=int, default=12)
    p.add_argument("--cots", default="0.9,0.7,0.5")
    p.add_argument("--mcods", default="10,20,30")
    p.add_argument("--episodes", type=int, default=20, help="validation episodes per point and seed")
    p.add_argument("--report-episodes", type=int, default=50)
    p.add_argument("--max-steps", type=int, default=1500)
    p.add_argument("--root", default="benchmarks/results/conveyor_blocking_offload")
    args = p.parse_args(argv)
    try:
        args.cots = [float(c) for c in args.cots.split(",") if c]
        args.mcods = [int(m) for m in args.mcods.split(",") if m]
    except ValueError as err:
        p.error(f"--cots / --mcods: {err}")
    if args.delay < 1 or not args.cots or not args.mcods:
        p.error("--delay must be >= 1 and --cots / --mcods non-empty")
    args.act_run = [r for r in args.act_run.split(",") if r]
    return args


def point_name(prefix: str, cot: float, mcod: int) -> str:
    return f"{prefix}_cot{cot:g}_mcod{mcod}"


def sweep(args, name: str, seed: int, episodes: int, offload: dict) -> dict:
    """One sync point (the pooled row over the seeds' checkpoints)."""
    from sril_trl.evaluation.latency import LatencySweepConfig, run_latency_sweep

    cfg = LatencySweepConfig(task=args.task, runs={"act": args.act_run}, name=name, variants=["sril_act"],
                             executions=["sync"], delays=[args.delay], episodes=episodes, eval_seed=seed,
                             max_steps=args.max_steps, offload=offload, root=args.root)
    summary = run_latency_sweep(cfg, command=f"python benchmarks/blocking_offload.py ({name})")
    return pooled(summary["rows"], args.delay)


def pooled(rows: list[dict], delay: int) -> dict:
    """The seeds' rows of the delayed sync point pooled: successes / episodes and its Wilson interval, and the
    success-weighted means of steps and calls."""
    from sril_trl.evaluation.metrics import wilson_interval

    rows = [r for r in rows if r["delay"] == delay and r["execution"] == "sync"]
    n, k = sum(r["episodes"] for r in rows), sum(r["successes"] for r in rows)

    def mean(key):
        wins = [(r["successes"], r[key]) for r in rows if r["successes"] and r.get(key) is not None]
        return sum(w * v for w, v in wins) / sum(w for w, _ in wins) if wins else None

    return {"episodes": n, "successes": k, "success_rate": k / n if n else 0.0,
            "success_ci95": list(wilson_interval(k, n)), "per_seed": [r["successes"] for r in rows],
            "steps_mean": mean("steps_mean"), "policy_calls_mean": mean("policy_calls_mean"),
            "held_steps_mean": mean("held_steps_mean")}


def choose(grid: list[dict]) -> dict:
    """The most successful point; ties go to fewer steps (faster), then fewer calls."""
    big = float("inf")
    return max(grid, key=lambda g: (g["successes"], -(g["steps_mean"] or big), -(g["policy_calls_mean"] or big)))


def _cell(r: dict) -> str:
    lo, hi = r["success_ci95"]
    steps = "-" if r["steps_mean"] is None else f"{r['steps_mean']:.0f}"
    calls = "-" if r["policy_calls_mean"] is None else f"{r['policy_calls_mean']:.0f}"
    return (f"{100 * r['success_rate']:.1f}% ({100 * lo:.0f}-{100 * hi:.0f}) | {r['successes']}/{r['episodes']} | "
            f"{steps} | {calls}")


def table(summary: dict) -> str:
    head = "| COT | MCOD | success (95% CI) | successes | steps | policy calls |\n|---:|---:|---|---:|---:|---:|"
    lines = [f"**Validation seeds {VALIDATION_SEED}..** (sync, d = {summary['delay']})", "", head]
    for g in summary["grid"]:
        lines.append(f"| {g['cot']:g} | {g['mcod']} | {_cell(g)} |")
    c = summary["choice"]
    lines += ["", f"Chosen: COT {c['cot']:g}, MCOD {c['mcod']}.", "",
              f"**Reported seeds {REPORT_SEED}..** (sync, d = {summary['delay']})", "", head]
    for r in summary["reported"]:
        lines.append(f"| {r['cot']:g} | {r['mcod']} | {_cell(r)} |")
    return "\n".join(lines) + "\n"


def validation_grid(args) -> list[dict]:
    """Every COT x MCOD point on the validation seeds."""
    return [{"cot": cot, "mcod": mcod,
             **sweep(args, point_name("val", cot, mcod), VALIDATION_SEED, args.episodes, {"cot": cot, "mcod": mcod})}
            for cot in args.cots for mcod in args.mcods]


def main(argv=None) -> int:
    import torch

    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    grid = validation_grid(args)
    choice = choose(grid)
    defaults = {"cot": 0.9, "mcod": 10}  # SRILOffload's defaults (the d = 0 knobs of these checkpoints)
    reported = []
    for knobs in ({"cot": choice["cot"], "mcod": choice["mcod"]}, defaults):
        if reported and knobs == {"cot": reported[0]["cot"], "mcod": reported[0]["mcod"]}:
            continue
        row = sweep(args, point_name("report", knobs["cot"], knobs["mcod"]), REPORT_SEED, args.report_episodes, knobs)
        reported.append({**knobs, **row})
    command = "python benchmarks/blocking_offload.py " + " ".join(sys.argv[1:] if argv is None else argv)
    summary = {"command": command, "task": args.task, "delay": args.delay, "max_steps": args.max_steps,
               "grid": grid, "choice": {"cot": choice["cot"], "mcod": choice["mcod"]}, "reported": reported}
    root = Path(args.root)
    (root / "summary.json").write_text(json.dumps(summary, indent=1))
    text = f"Command: `{command}`\n\n" + table(summary)
    (root / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
