"""Transfer and restore with demos whose hand-over grasp depth varies: does the restore stop missing the box?

``benchmarks/handover_probe.py`` finds that the held-but-not-restored episodes of transfer and restore release the
cube 3-4 cm short of the box centre along x (2 cm of play), because the left fingers hold it 2-3 cm deeper than
the scripted expert's fixed grasp, while the arm goes where the expert's would. The expert's demos all grasp at
the same depth (its cube-to-fingers offset varies by ~1 mm), so a policy never sees how the drop point moves
with the depth. This script records the demos with ``TransferRestore.grasp_depth_jitter`` set (each episode's
left fingers close up to that much deeper or shallower, and the expert's drop point moves with them), trains
ACT on them (the bench's small config and budget; seeds ``--train-seeds``), and runs
``handover_probe``'s classification on validation episodes (200000..), beside the same training on the
fixed-depth demos: restore counts, release offsets, and success.

    python benchmarks/grasp_depth.py --jitters 0,0.02 --train-seeds 0,1 --episodes 20 --json runs/grasp_depth.json

Everything is cached under ``--work`` (demos, checkpoints, probe reports), so the command can be repeated until
done. ``--smoke``: 2 demos, 2 training steps, 1 episode of 10 steps.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import handover_probe  # noqa: E402

TASK = "transfer_restore"
SMALL = dict(chunk_size=50, d_model=128, policy={"nheads": 4, "enc_layers": 2, "ff_dim": 256})
TRAIN = dict(batch_size=16, lr=3e-4, steps=3000)
logger = logging.getLogger("grasp_depth")


def record(work: Path, jitter: float, demos: int) -> Path:
    from sril_trl.data import record_demos
    from sril_trl.envs import get_task

    path = work / "data" / f"jitter{jitter:g}"
    if not (path / "meta.json").exists():
        task = get_task(TASK)
        before, task.grasp_depth_jitter = task.grasp_depth_jitter, jitter
        try:
            record_demos(TASK, demos, path, obs="state", seed=0, overwrite=True)
        finally:
            task.grasp_depth_jitter = before
    return path


def train_seed(work: Path, data: Path, jitter: float, seed: int, steps: int, small: dict) -> Path:
    from sril_trl.train import TrainConfig, train

    run = work / "runs" / f"act_jitter{jitter:g}_s{seed}"
    if not (run / "done.json").exists():
        train(TrainConfig(data=str(data), preset="act", out=str(run), seed=seed, task=TASK, progress=False,
                          resume=(run / "checkpoint.pt").exists(), **{**TRAIN, "steps": steps},
                          chunk_size=small["chunk_size"], d_model=small["d_model"], policy=dict(small["policy"])))
        (run / "done.json").write_text(json.dumps({"steps": steps}))
    return run


def probe(work: Path, run: Path, episodes: int, max_steps: int | None) -> dict:
    from sril_trl.modules import load_policy

    path = work / "probes" / f"{run.name}.json"
    if path.exists():
        return json.loads(path.read_text())
    policy = load_policy(run, task=TASK).eval()
    eps = [{"seed": 200_000 + i, **handover_probe.rollout(policy, TASK, "act_te", 200_000 + i, None, max_steps, {})}
           for i in range(episodes)]
    report = {"run": str(run), "variant": "act_te", "gains": None, "episodes": eps,
              "classes": dict(Counter(e["class"] for e in eps).most_common())}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1))
    return report


def row(jitter: float, reports: list[dict]) -> dict:
    eps = [e for r in reports for e in r["episodes"]]
    held = [e for e in eps if "restore" in e]
    restored = sum(e["max_stage"] >= 4 for e in eps)
    fails = [e for e in held if e["restore"] != "restored" and "release_xy_cm" in e]
    depth = [e["release_xy_cm"][0] - e["fingers_xy_cm"][0] for e in held if "fingers_xy_cm" in e]
    return {"jitter": jitter, "episodes": len(eps), "held": len(held), "restored": restored,
            "per_seed": [sum(e["max_stage"] >= 4 for e in r["episodes"]) for r in reports],
            "restore": dict(Counter(e["restore"] for e in held)),
            "fail_offset_x_cm": float(np.median([e["release_xy_cm"][0] - e["box_xy_cm"][0] for e in fails]))
            if fails else None,
            "cube_to_fingers_x_cm_sd": float(np.std(depth)) if depth else None}


def table(rows: list[dict]) -> str:
    lines = ["| demos' grasp depth | episodes | held by the left | restored (success) | per seed | "
             "released outside / on the rim | failed releases' x offset from the box (median, cm) |",
             "|---|---:|---:|---:|---|---:|---:|"]
    for r in rows:
        label = "fixed (the expert's)" if not r["jitter"] else f"+-{100 * r['jitter']:g} cm"
        off = "-" if r["fail_offset_x_cm"] is None else f"{r['fail_offset_x_cm']:.1f}"
        lines.append(f"| {label} | {r['episodes']} | {r['held']} | {r['restored']} ({r['restored'] / r['episodes']:.0%}) "
                     f"| {'/'.join(map(str, r['per_seed']))} | {r['restore'].get('released outside the box', 0)} / "
                     f"{r['restore'].get('released on the rim', 0)} | {off} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jitters", default="0,0.02", help="comma-separated grasp depth half ranges (m)")
    p.add_argument("--train-seeds", default="0,1")
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--episodes", type=int, default=20, help="validation episodes per checkpoint")
    p.add_argument("--work", type=Path, default=Path("runs/grasp_depth"))
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--smoke", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    jitters = [float(v) for v in args.jitters.split(",") if v]
    seeds = [int(v) for v in args.train_seeds.split(",") if v]
    steps, small, max_steps = TRAIN["steps"], SMALL, None
    if args.smoke:
        args.demos, args.episodes, steps, max_steps = 2, 1, 2, 10
        small = dict(chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1, "dec_layers": 1, "ff_dim": 32})
    rows = []
    for jitter in jitters:
        data = record(args.work, jitter, args.demos)
        reports = [probe(args.work, train_seed(args.work, data, jitter, s, steps, small), args.episodes, max_steps)
                   for s in seeds]
        rows.append(row(jitter, reports))
        logger.info("jitter %g: %d/%d restored", jitter, rows[-1]["restored"], rows[-1]["episodes"])
    sys.stdout.write(table(rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"command": "python benchmarks/grasp_depth.py " + " ".join(
            argv if argv is not None else sys.argv[1:]), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
