"""Scaling on torch.distributed, side by side in one run: sharded evaluation and data-parallel training.

1. Evaluation: the same checkpoint, variant and seeds evaluated serially and on ``--workers`` processes
   (``evaluate(..., workers=N)``, what ``sril eval --workers N`` runs; the launch is in the timing). Reports both
   wall times, their ratio, and whether every episode is identical (all fields but the timings).
2. Training: ``sril train`` on one process and ``sril train --nproc N`` (DDP) with the same per-process batch,
   as subprocesses, one after the other. Training samples/s is the median of ``log.json``'s windows (all ranks'
   samples; the first window, warm-up, is left out); the ratio is N-process / 1-process.
3. Optionally (``--success-episodes E``): both trained checkpoints evaluated on the same E seeds (act_te), with
   Wilson 95% intervals: is the DDP policy's success within the noise of the single-process one?

Writes ``results.json`` and ``results.md`` into ``--out``. Measure with the cores free: every part times wall
clock. The lead's full-size command (ACT transfer cube K=50 d_model 128; ~15 min on 2 cores)::

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/distributed_scaling.py \\
        --run runs/bench/fast/runs/transfer_cube/act_s0 --episodes 20 --workers 2 \\
        --data runs/bench/fast/data/transfer_cube --steps 3000 --nproc 2 --success-episodes 20

A tiny check of the script: ``--episodes 2 --steps 20 --success-episodes 2``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import sril_trl
from sril_trl.evaluation import evaluate
from sril_trl.modules import load_policy

TIMINGS = ("wall_s", "loop_time_s")
#: the "small ACT" of the fast bench (README): K=50, d_model 128, 4 heads, 2 encoder layers, ff 256
SMALL_ACT = ["--preset", "act", "--lr", "3e-4", "--chunk-size", "50", "--d-model", "128", "--nheads", "4",
             "--enc-layers", "2", "--ff-dim", "256"]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", help="checkpoint (run dir) for the evaluation part")
    p.add_argument("--variant", default="act_te", choices=("act_chunk", "act_te", "sril"))
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes (part 1)")
    p.add_argument("--eval-seed", type=int, default=100_000)
    p.add_argument("--workers", type=int, default=2, help="processes of the sharded evaluation")
    p.add_argument("--data", help="dataset directory for the training part")
    p.add_argument("--steps", type=int, default=300, help="training steps of each run (part 2)")
    p.add_argument("--batch-size", type=int, default=16, help="per-process batch")
    p.add_argument("--nproc", type=int, default=2, help="processes of the data-parallel run")
    p.add_argument("--train-args", default="", help="more `sril train` flags for both runs (default: none)")
    p.add_argument("--success-episodes", type=int, default=0,
                   help="evaluate both trained policies on this many episodes (part 3; 0: skip)")
    p.add_argument("--ceiling", action="store_true",
                   help="also run --nproc independent single-process trainings at once: the hardware's ceiling")
    p.add_argument("--work", help="folder for the two training runs (must not exist; default: a new temp dir)")
    p.add_argument("--out", default="benchmarks/results/distributed")
    return p.parse_args(argv)


def without_timings(report: dict) -> list[dict]:
    return [{k: v for k, v in e.items() if k not in TIMINGS} for e in report["episodes"]]


def eval_part(args) -> dict:
    policy = load_policy(args.run)
    task = policy.task
    kwargs = dict(episodes=args.episodes, seed=args.eval_seed, progress=False)
    start = time.perf_counter()
    serial = evaluate(policy, task, args.variant, **kwargs)
    serial_s = time.perf_counter() - start
    start = time.perf_counter()
    sharded = evaluate(policy, task, args.variant, workers=args.workers, **kwargs)
    sharded_s = time.perf_counter() - start
    a, b = without_timings(serial), without_timings(sharded)
    return {
        "checkpoint": str(args.run), "task": task, "variant": args.variant, "episodes": args.episodes,
        "seeds": [args.eval_seed, args.eval_seed + args.episodes - 1], "workers": args.workers,
        "serial_wall_s": serial_s, "sharded_wall_s": sharded_s, "ratio": sharded_s / serial_s,
        "identical_episodes": a == b, "differing_seeds": [x["seed"] for x, y in zip(a, b) if x != y],
        "success_rate": serial["summary"]["success_rate"],
    }


def sril_command(*argv: str) -> list[str]:
    return [sys.executable, "-m", "sril_trl", "--threads", "1", *argv]


def _train_command(args, out: Path, nproc: int) -> tuple[list[str], dict]:
    cmd = sril_command("train", "--data", str(args.data), *SMALL_ACT, "--steps", str(args.steps), "--batch-size",
                       str(args.batch_size), "--out", str(out), "--no-progress", *shlex.split(args.train_args))
    if nproc > 1:
        cmd += ["--nproc", str(nproc)]
    root = str(Path(sril_trl.__file__).resolve().parents[1])  # the sril_trl this script imports
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(
        [root, *filter(None, [os.environ.get("PYTHONPATH")])])}
    return cmd, env


def _samples_per_s(out: Path) -> tuple[float, int]:
    """Median training samples/s of a run's log.json windows (the first, warm-up, left out), and the windows."""
    windows = [e["samples_per_s"] for e in json.loads((out / "log.json").read_text())["train"]]
    return statistics.median(windows[1:] or windows), len(windows)


def train_run(args, out: Path, nproc: int) -> dict:
    cmd, env = _train_command(args, out, nproc)
    print("$", shlex.join(cmd), flush=True)
    start = time.perf_counter()
    subprocess.run(cmd, check=True, env=env)
    wall = time.perf_counter() - start
    rate, windows = _samples_per_s(out)
    return {"nproc": nproc, "command": shlex.join(cmd), "wall_s": wall, "samples_per_s": rate,
            "windows": windows, "run": str(out)}


def independent_runs(args, work: Path, n: int) -> dict:
    """``n`` single-process trainings at once, not communicating: their summed samples/s is the most any
    ``n``-process data parallelism can reach on this machine (the cores' shared caches, memory bandwidth
    and clocks, without DDP's gradient exchange)."""
    procs = []
    for i in range(n):
        cmd, env = _train_command(args, work / f"independent_{i}", 1)
        print("$", shlex.join(cmd), "&", flush=True)
        procs.append(subprocess.Popen(cmd, env=env))
    if any(p.wait() != 0 for p in procs):
        raise SystemExit("an independent training run failed")
    rates = [_samples_per_s(work / f"independent_{i}")[0] for i in range(n)]
    return {"processes": n, "samples_per_s_each": rates, "samples_per_s": sum(rates)}


def success(run: str, task: str, args) -> dict:
    report = evaluate(load_policy(run, task=task), task, "act_te", episodes=args.success_episodes,
                      seed=args.eval_seed, workers=args.workers, progress=False)
    s = report["summary"]
    return {"run": run, "successes": s["successes"], "episodes": s["episodes"], "success_rate": s["success_rate"],
            "ci95": s["success_ci95"]}


def train_part(args) -> dict:
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="distributed_scaling_"))
    if args.work:
        if work.exists():
            raise SystemExit(f"--work {work} exists: give a new folder")
        work.mkdir(parents=True)
    one = train_run(args, work / "train_1proc", 1)
    many = train_run(args, work / f"train_{args.nproc}proc", args.nproc)
    result = {"data": str(args.data), "steps": args.steps, "batch_size_per_process": args.batch_size,
              "runs": [one, many], "ratio": many["samples_per_s"] / one["samples_per_s"]}
    if args.ceiling:
        ceiling = independent_runs(args, work, args.nproc)
        result["independent"] = {**ceiling, "ratio": ceiling["samples_per_s"] / one["samples_per_s"]}
    if args.success_episodes > 0:
        task = load_policy(one["run"]).task
        a, b = success(one["run"], task, args), success(many["run"], task, args)
        overlap = a["ci95"][0] <= b["ci95"][1] and b["ci95"][0] <= a["ci95"][1]
        result["success"] = {"one_process": a, f"{args.nproc}_processes": b, "intervals_overlap": overlap,
                             "seeds": [args.eval_seed, args.eval_seed + args.success_episodes - 1]}
    return result


def markdown(results: dict) -> str:
    lines = [f"Command: `{results['command']}`", "", f"Machine: {results['machine']}", ""]
    ev = results.get("eval")
    if ev:
        lines += [
            f"### Sharded evaluation: {ev['task']} / {ev['variant']}, {ev['episodes']} episodes, {ev['checkpoint']}",
            "", "| processes | wall s | vs serial |", "|---:|---:|---:|",
            f"| 1 | {ev['serial_wall_s']:.2f} | 1.00x |",
            f"| {ev['workers']} | {ev['sharded_wall_s']:.2f} | {ev['ratio']:.2f}x |", "",
            f"Every episode identical to the serial run (all fields but the timings): "
            f"**{'yes' if ev['identical_episodes'] else 'NO: seeds ' + str(ev['differing_seeds'])}**; "
            f"success {100 * ev['success_rate']:.0f}%. Target: <= 0.60x.", ""]
    tr = results.get("train")
    if tr:
        one, many = tr["runs"]
        lines += [
            f"### Data-parallel training: small ACT, {tr['steps']} steps, batch {tr['batch_size_per_process']} per "
            f"process, {tr['data']}", "",
            "| processes | effective batch | training samples/s (median window) | wall s (whole run) | vs 1 process |",
            "|---:|---:|---:|---:|---:|"]
        for r in (one, many):
            lines.append(f"| {r['nproc']} | {r['nproc'] * tr['batch_size_per_process']} | {r['samples_per_s']:.1f} | "
                         f"{r['wall_s']:.1f} | {r['samples_per_s'] / one['samples_per_s']:.2f}x |")
        if "independent" in tr:
            ind = tr["independent"]
            lines.append(f"| {ind['processes']} independent runs at once (no DDP: the machine's ceiling) | "
                         f"{tr['batch_size_per_process']} each | {ind['samples_per_s']:.1f} "
                         f"({' + '.join(f'{r:.1f}' for r in ind['samples_per_s_each'])}) | - | {ind['ratio']:.2f}x |")
        lines += ["", "Target: >= 1.60x.", ""]
        if "success" in tr:
            s = tr["success"]
            lines += ["| trained on | success (act_te) | Wilson 95% |", "|---|---:|---:|"]
            for name, r in s.items():
                if isinstance(r, dict):
                    lines.append(f"| {name.replace('_', ' ')} | {r['successes']}/{r['episodes']} | "
                                 f"{100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f}% |")
            lines += ["", f"Seeds {s['seeds'][0]}..{s['seeds'][1]}; the intervals "
                          f"{'overlap' if s['intervals_overlap'] else 'do NOT overlap'}.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    if not args.run and not args.data:
        raise SystemExit("give --run (evaluation part) and/or --data (training part)")
    results = {"command": shlex.join([Path(sys.argv[0]).as_posix(), *(sys.argv[1:] if argv is None else argv)]),
               "machine": f"{platform.machine()} {platform.system()}, {len(os.sched_getaffinity(0))} usable cores, "
                          f"torch {torch.__version__}",
               "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    if args.run:
        results["eval"] = eval_part(args)
        print(json.dumps(results["eval"], indent=1), flush=True)
    if args.data:
        results["train"] = train_part(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "results.md").write_text(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
