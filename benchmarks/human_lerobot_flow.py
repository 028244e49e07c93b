"""The human-style LeRobot flow (issue 27.5): slow, pausing demos from a LeRobot folder, accelerated without a simulator.

What a LeRobot user has: demonstrations recorded by a person (slower than a script, with pauses and
hesitations), as a LeRobotDataset with cameras and no object state. The stages, each cached under
``--work`` (a finished stage is skipped, so an interrupted run resumes; the recording and the trainings resume
from their partial files):

1. record ``--demos`` human-style pixel demos (:func:`sril_trl.data.human_style.record_human_style_demos`:
   the scripted expert slowed ``--slowdown`` x, 1-3 pauses, smooth hesitations; ``top`` camera);
2. export them as a plain LeRobotDataset v3.0 (``sril export-lerobot --plain``'s
   :func:`~sril_trl.data.lerobot.export_lerobot`, ``extras=False``) without the object state;
3. import that folder back (``sril import-lerobot``'s :func:`~sril_trl.data.lerobot.import_lerobot`): the data
   a LeRobot user would have (qvel derived, object state zero-filled);
4. accelerate it with each of ``--methods`` (default: the recorded-data recipe for the ``--gains`` servos,
   :func:`recorded_recipe`: ``idle+stride3`` on stiff servos, pauses removed, then every third remaining step;
   ``idle+stride2`` on the stock servos, where stride 3 loses 16-29 points of success on transfer cube and
   insertion and stride 2 keeps ACT's; :func:`~sril_trl.data.accelerate.downsample_dataset`, no re-simulation);
5. train ACT (preset ``act``, pixels, the bench's small pixel config) on the imported raw demos and the same
   network on each accelerated set (one seed);
6. evaluate ACT (TE) on the raw checkpoint and SRIL's executor (``sril``, COT calibrated on validation seeds
   200000..) on each accelerated one, on unseen seeds 100000.., every row on the ``--gains`` servos and with
   the same step limit (default 1.25x the longest human demo, so that ACT at the human's pace can finish);
7. print and write ``table.md`` and ``summary.json`` to ``--out``: success, 95% interval, steps, robot time,
   policy calls, the robot time over ACT-on-raw's and over the human demonstrator's (steps to success in
   the demos). Target: success >= ACT-on-raw's - 5 points at <= 0.35x its robot time, and <= 1/3 of the
   demonstrator's time.

Usage (the full run; ``--smoke``: 2 demos, a tiny model, 2 training steps, 1 episode, 48x64 images)::

    MUJOCO_GL=egl .venv/bin/python benchmarks/human_lerobot_flow.py --work runs/human_flow \
        --out benchmarks/results/human_lerobot_flow [--demos 50 --episodes 50 --steps 3000 --methods idle+stride3]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sril_trl import keys
from sril_trl.envs.control import parse_gains

#: the bench's small pixel config (docs/results_pixels.md)
PIXEL_CONFIG = dict(steps=3000, batch_size=16, lr=3e-4, chunk_size=50, d_model=128,
                    policy={"nheads": 4, "enc_layers": 2, "ff_dim": 256})
SMOKE = dict(demos=2, episodes=1, steps=2, batch_size=2, chunk_size=10, d_model=16, image_size=(48, 64),
             policy={"nheads": 2, "enc_layers": 1, "dec_layers": 1, "ff_dim": 32}, calibrate_episodes=1,
             cots=(1.0, 0.9), max_steps=20, workers=1, train_jobs=1)


def recorded_recipe(gains: str) -> str:
    """The acceleration of recorded demos for a policy run on the servos ``gains`` (measured in docs/results_fast.md,
    "Recorded demonstrations"): every 2nd target on the stock servos, every 3rd on stiffer ones; pauses first.

    Examples:
        >>> recorded_recipe("stock"), recorded_recipe("high"), recorded_recipe("arm=2,gripper=1")
        ('idle+stride2', 'idle+stride3', 'idle+stride3')
    """
    return "idle+stride2" if parse_gains(gains).is_stock else "idle+stride3"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="transfer_cube")
    p.add_argument("--work", type=Path, default=Path("runs/human_flow"), help="cache of every stage")
    p.add_argument("--out", type=Path, default=None, help="results folder (default: WORK/results)")
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--demo-seed", type=int, default=0)
    p.add_argument("--slowdown", type=float, default=1.5)
    p.add_argument("--record-gains", default="stock", help="servos the human-style demos are recorded on")
    p.add_argument("--gains", default="high", help="servos every row is evaluated on")
    p.add_argument("--methods", default=None,
                   help="comma-separated accelerations (make_accelerator; default: the recorded-data recipe for --gains)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--calibrate-episodes", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default 1.25x the longest demo)")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--steps", type=int, default=PIXEL_CONFIG["steps"])
    p.add_argument("--image-size", default="120x160")
    p.add_argument("--workers", type=int, default=2, help="local processes per evaluation")
    p.add_argument("--train-jobs", type=int, default=2, help="checkpoints trained side by side")
    p.add_argument("--smoke", action="store_true", help="a minutes-long check of every stage")
    args = p.parse_args(argv)
    cfg = dict(PIXEL_CONFIG, demos=args.demos, episodes=args.episodes, steps=args.steps,
               image_size=tuple(int(v) for v in args.image_size.split("x")), calibrate_episodes=args.calibrate_episodes,
               cots=(1.0, 0.95, 0.9, 0.8, 0.7, 0.6, 0.5), max_steps=args.max_steps, workers=args.workers,
               train_jobs=args.train_jobs)
    if args.smoke:
        cfg.update(SMOKE)
    args.cfg = cfg
    args.methods = [m for m in (args.methods or recorded_recipe(args.gains)).split(",") if m]
    args.out = args.out or args.work / "results"
    return args


def stage_data(args) -> dict:
    """Stages 1-4: the recorded, exported, imported and accelerated datasets (paths), skipping finished ones."""
    from sril_trl.data import load_episodes, load_meta
    from sril_trl.data.accelerate import downsample_dataset, make_accelerator
    from sril_trl.data.human_style import record_human_style_demos
    from sril_trl.data.lerobot import export_lerobot, import_lerobot

    cfg, work = args.cfg, args.work
    paths = {"human": work / "human", "lerobot": work / "lerobot", "raw": work / "imported"}
    for method in args.methods:
        make_accelerator(method)  # a typo fails before the recording
    if not (paths["human"] / "meta.json").exists():
        record_human_style_demos(args.task, cfg["demos"], paths["human"], slowdown=args.slowdown, seed=args.demo_seed,
                                 obs="pixels", image_size=cfg["image_size"], gains=args.record_gains)
    if not (paths["lerobot"] / "meta" / "info.json").exists():
        data = load_episodes(paths["human"])
        plain = data.exclude(keys.ENV_STATE, ("next", *keys.ENV_STATE))  # a LeRobot user has no object state
        export_lerobot(plain, paths["lerobot"], task=args.task, extras=False)
    if not (paths["raw"] / "meta.json").exists():
        import_lerobot(paths["lerobot"], paths["raw"], task=args.task)
    assert not load_episodes(paths["raw"]).get(keys.ENV_STATE).any(), "the imported demos must have no object state"
    for method in args.methods:
        out = work / f"data_{_tag(method)}"
        if not (out / "meta.json").exists():
            downsample_dataset(paths["raw"], out, make_accelerator(method))
        paths[method] = out
    paths["human_meta"] = load_meta(paths["human"])
    return paths


def _tag(method: str) -> str:
    return method.replace("+", "-")


def demonstrator_steps(human: Path) -> list[int]:
    """Steps to success (first stage 4) of each recorded human-style demo."""
    from sril_trl.data import load_episodes
    from sril_trl.data.demos import split_episodes

    out = []
    for ep in split_episodes(load_episodes(human)):
        hit = (ep["next", "stage"].reshape(-1) >= 4).nonzero()
        out.append(int(hit[0]) + 1 if len(hit) else ep.shape[0])
    return out


def bench_config(args):
    from sril_trl.evaluation.bench import BenchConfig

    cfg = args.cfg
    return BenchConfig(name=args.work.name, cache=str(args.work.parent), obs="pixels", cameras=("top",),
                       image_size=cfg["image_size"], steps=cfg["steps"], batch_size=cfg["batch_size"], lr=cfg["lr"],
                       chunk_size=cfg["chunk_size"], d_model=cfg["d_model"], policy=dict(cfg["policy"]))


def stage_train(args, paths: dict) -> dict:
    """Stage 5: ACT on the raw demos and on each accelerated set; {"raw" | method: run folder}."""
    from sril_trl.evaluation.bench_checkpoints import CheckpointJob, train_checkpoints

    jobs = {"raw": CheckpointJob(args.task, "act", args.seed, paths["raw"])}
    jobs.update({m: CheckpointJob(args.task, "act", args.seed, paths[m], _tag(m)) for m in args.methods})
    runs = train_checkpoints(bench_config(args), list(jobs.values()), args.cfg["train_jobs"])
    return dict(zip(jobs, runs))


def evaluate_row(args, run: Path, variant: str, max_steps: int, gains) -> dict:
    """Stage 6 for one checkpoint (cached in ``--out/evals``): the evaluation report."""
    from sril_trl.evaluation import store
    from sril_trl.evaluation.api import evaluate
    from sril_trl.evaluation.calibrate import calibrate, load_calibration, with_calibration
    from sril_trl.distributed import fingerprint
    from sril_trl.modules import load_policy

    cfg = args.cfg
    result = args.out / "evals" / f"{variant}_{run.name}.json"
    settings = store.eval_settings(run, task=args.task, episodes=cfg["episodes"], eval_seed=100_000,
                                   max_steps=max_steps, gains=gains, mode=variant, offload={},
                                   calibration=variant == "sril")
    policy = load_policy(run, task=args.task)
    cached = store.cached_report(result, settings, stale="evaluate", weights=fingerprint(policy))
    if cached is not None:
        return cached
    offload = {}
    if variant == "sril":
        if load_calibration(run, args.task, gains) is None:
            calibrate(policy, args.task, run=run, cots=cfg["cots"], episodes=cfg["calibrate_episodes"], gains=gains,
                      workers=cfg["workers"])
        offload = with_calibration({}, run, args.task, gains)
    report = evaluate(policy, args.task, variant, episodes=cfg["episodes"], seed=100_000, gains=gains,
                      max_steps=max_steps, workers=cfg["workers"], **offload)
    report["checkpoint"], report["offload"] = str(run), offload
    store.save_report(result, report, settings)
    return report


def _row(name: str, summary: dict, ref: dict | None, human_s: float, offload: dict | None = None) -> dict:
    robot = summary.get("robot_time_s")
    ref_time = ref and ref.get("robot_time_s")
    return {"row": name, "success_rate": summary["success_rate"], "success_ci95": summary.get("success_ci95"),
            "steps_mean": summary.get("steps_mean"), "robot_time_s": robot,
            "policy_calls_mean": summary.get("policy_calls_mean"), "offload": offload or {},
            "vs_act_raw": robot / ref_time if robot and ref_time else None,
            "vs_human": robot / human_s if robot else None}


def _fmt(value, spec: str) -> str:
    return "-" if value is None else spec.format(value)


def markdown(rows: list[dict]) -> str:
    lines = ["| Policy | success | 95% CI | steps | robot time | policy calls | vs ACT-on-raw (robot time) "
             "| vs human demonstrator |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        ci = r["success_ci95"]
        lines.append(f"| {r['row']} | {100 * r['success_rate']:.1f}% | "
                     f"{f'{100 * ci[0]:.0f}-{100 * ci[1]:.0f}%' if ci else '-'} | {_fmt(r['steps_mean'], '{:.0f}')} | "
                     f"{_fmt(r['robot_time_s'], '{:.2f}s')} | {_fmt(r['policy_calls_mean'], '{:.0f}')} | "
                     f"{_fmt(r['vs_act_raw'], '{:.2f}x')} | {_fmt(r['vs_human'], '{:.2f}x')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    start = time.time()
    from sril_trl.evaluation import store

    gains = parse_gains(args.gains)
    with store.results_lock(args.out, args.work):
        paths = stage_data(args)
        runs = stage_train(args, paths)
        lengths = paths["human_meta"]["episode_lengths"]
        max_steps = args.cfg["max_steps"] or math.ceil(1.25 * max(lengths))
        demo_steps = demonstrator_steps(paths["human"])
        human_s = float(np.mean(demo_steps)) * keys.DT
        act = evaluate_row(args, runs["raw"], "act_te", max_steps, gains)
        rows = [{"row": "human demonstrator (recorded demos)", "success_rate": 1.0, "success_ci95": None,
                 "steps_mean": float(np.mean(demo_steps)), "robot_time_s": human_s, "policy_calls_mean": None,
                 "vs_act_raw": None, "vs_human": 1.0},
                _row(f"ACT (TE) on the raw human-style demos [{gains.name}]", act["summary"], act["summary"], human_s)]
        for method in args.methods:
            report = evaluate_row(args, runs[method], "sril", max_steps, gains)
            rows.append(_row(f"SRIL (ACT net) [{method}, {gains.name}]", report["summary"], act["summary"], human_s,
                             report.get("offload")))
    table = markdown(rows)
    header = (f"{args.task}: {args.cfg['demos']} human-style pixel demos (slowdown {args.slowdown}, mean "
              f"{np.mean(lengths) * keys.DT:.1f} s, {human_s:.1f} s to success), via a plain LeRobot folder; "
              f"{args.cfg['episodes']} episodes per row (seeds 100000..), step limit {max_steps}, "
              f"{time.time() - start:.0f} s wall")
    print(header + "\n\n" + table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(f"Command: `{' '.join(sys.argv)}`\n\n{header}\n\n{table}\n")
    summary = {"command": " ".join(sys.argv), "config": {**{k: v for k, v in vars(args).items() if k != "cfg"},
                                                         **args.cfg}, "human_style": paths["human_meta"]["human_style"],
               "demonstrator_steps": demo_steps, "max_steps": max_steps, "rows": rows}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
