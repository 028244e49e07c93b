"""Where the hand-over of transfer and restore fails: policy rollouts classified step by step (issue 29.3).

In ``transfer_restore`` the right arm lifts the cube (stage 1), the left fingers touch it in the air (stage 2),
the left arm holds it alone (stage 3) and drops it into the box (stage 4). The scripted expert closes the left
gripper over steps 310-330 and opens the right one over 335-350, holding both for a moment in between. This
script rolls a checkpoint out (every step a policy call and the temporal ensemble, ``act_te``: what
``sril_act_no_sil`` runs; or ``--variant sril`` with the checkpoint's calibration), records every control
step's stage, gripper commands and positions, gripper forces (``eeft``) and the cube's pose, and classifies
each episode by its furthest stage and, for those stuck at the hand-over (furthest stage 2), by what the
grippers did after the left first touched the cube:

* ``left never closes``: the left gripper command stays above half open;
* ``right never opens``: the left closes, the right command stays below half open (both hold the cube);
* ``cube dropped``: the right opens and the cube falls back to the table;
* ``left misses``: the right opens, the cube stays in the air but the left does not hold it alone.

It also times the hand-over where it happens: the steps from the left's first touch to stage 3, and from the
left command's closing to the right command's opening (the expert: ~5 steps apart at 50 Hz, i.e. ~2 at stride 3).

    python benchmarks/handover_probe.py --run runs/bench/recorded_new/runs/transfer_restore/act_stride3_stock_s0 \\
        --gains firm --episodes 20 --json /tmp/handover_s0.json
    python benchmarks/handover_probe.py --table /tmp/handover_*.json     # the reports side by side
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

LEFT, RIGHT = 6, 13  # the gripper dims of the 14-dim command and of qpos (0 closed, 1 open)
TABLE_Z = 0.05  # a cube centre below this rests on (or has fallen to) the table


def classify(stage: np.ndarray, action: np.ndarray, cube_z: np.ndarray, qpos: np.ndarray | None = None,
             eeft: np.ndarray | None = None) -> dict:
    """One episode's furthest stage, its class and hand-over timings (steps); with ``qpos`` and ``eeft``, the
    left gripper's command, opening and force at the step the right command first opens after the touch."""
    out = {"max_stage": int(stage.max()), "steps": int(len(stage))}
    touched = np.flatnonzero(stage >= 2)
    if not len(touched):
        out["class"] = "no touch" if stage.max() < 1 else "lifted, left never touches"
        return out
    t2 = int(touched[0])
    left_closed = np.flatnonzero(action[t2:, LEFT] < 0.5)
    right_open = np.flatnonzero(action[t2:, RIGHT] > 0.5)
    out["first_touch"] = t2
    if stage.max() >= 3:
        out["class"] = "restored" if stage.max() >= 4 else "held by the left, not restored"
        out["touch_to_held"] = int(np.flatnonzero(stage >= 3)[0]) - t2
    elif not len(left_closed):
        out["class"] = "left never closes"
    elif not len(right_open):
        out["class"] = "right never opens"
    else:
        after = t2 + int(right_open[0])
        out["class"] = "cube dropped" if (cube_z[after:] < TABLE_Z).any() else "left misses"
    if len(left_closed) and len(right_open):
        out["close_to_open"] = int(right_open[0]) - int(left_closed[0])
    if len(right_open) and qpos is not None and eeft is not None:
        t = t2 + int(right_open[0])
        out["left_at_right_open"] = {"command": round(float(action[t, LEFT]), 3),
                                     "opening": round(float(qpos[t, LEFT]), 3), "force": round(float(eeft[t, 0]), 3)}
    return out


def rollout(policy, task: str, variant: str, seed: int, gains, max_steps, offload: dict):
    from sril_trl import keys
    from sril_trl.evaluation.rollout import make_eval_env

    env = make_eval_env(policy, task, variant, max_steps=max_steps, gains=gains, **offload)
    env.set_seed(seed)
    with torch.no_grad():
        td = env.rollout(env.base_env.max_steps, policy=policy, break_when_any_done=True)
    env.close()
    stage = td["next", keys.STAGE].reshape(-1).numpy()
    action = td["next", keys.LAST_ACTION].reshape(len(stage), -1).numpy()  # the command executed at each step
    cube_z = td["next", "observation", "env_state"][:, 2].numpy()
    return classify(stage, action, cube_z, td["next", "observation", "qpos"].numpy(),
                    td["next", "observation", "eeft"].numpy())


def expert_episode(seed: int) -> dict:
    """The scripted expert's demo of ``seed`` (stock servos), classified the same way."""
    from sril_trl import keys
    from sril_trl.envs import run_expert

    demo, _ = run_expert("transfer_restore", seed)
    stage = demo["next", keys.STAGE].reshape(-1).numpy()
    return classify(stage, demo[keys.ACTION_KEY].numpy(), demo["next", "observation", "env_state"][:, 2].numpy(),
                    demo["next", "observation", "qpos"].numpy(), demo["next", "observation", "eeft"].numpy())


CLASSES = ("restored", "held by the left, not restored", "cube dropped", "left misses", "right never opens",
           "left never closes", "lifted, left never touches", "no touch")


def table(reports: list[dict]) -> str:
    """One row per probe report: the classes' counts and, for dropped and held cubes, the left gripper's
    median opening when the right opened."""
    head = ["checkpoint", "servos", "episodes", *CLASSES, "left opening at the right's opening: dropped / held"]
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for r in reports:
        eps = r["episodes"]

        def opening(classes):
            values = [e["left_at_right_open"]["opening"] for e in eps
                      if e["class"] in classes and "left_at_right_open" in e]
            return f"{np.median(values):.2f}" if values else "-"

        counts = [str(r["classes"].get(c, 0)) for c in CLASSES]
        held = opening(("restored", "held by the left, not restored"))
        lines.append(f"| {Path(r['run']).name if r['run'] != 'None' else 'scripted expert'} | {r['gains'] or '-'} | "
                     f"{len(eps)} | " + " | ".join(counts) + f" | {opening(('cube dropped',))} / {held} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from sril_trl.envs.control import parse_gains
    from sril_trl.evaluation.calibrate import with_calibration
    from sril_trl.modules import load_policy

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=None, help="a transfer_restore checkpoint (none: the scripted expert)")
    p.add_argument("--variant", default="act_te", choices=["act_te", "sril"])
    p.add_argument("--gains", default=None, help="servos (default: the checkpoint's)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=200_000, help="first seed (validation seeds by default)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--table", nargs="+", type=Path, default=None, metavar="JSON",
                   help="print the markdown table of these probe reports and exit")
    args = p.parse_args(argv)
    if args.table:
        sys.stdout.write(table([json.loads(path.read_text()) for path in args.table]))
        return 0
    torch.set_num_threads(1)
    task = "transfer_restore"
    if args.run is None:
        episodes = [{"seed": args.seed + i, **expert_episode(args.seed + i)} for i in range(args.episodes)]
    else:
        policy = load_policy(args.run, task=task).eval()
        gains = parse_gains(args.gains) if args.gains else None
        offload = with_calibration({}, args.run, task, gains or policy.gains) if args.variant == "sril" else {}
        episodes = [{"seed": args.seed + i, **rollout(policy, task, args.variant, args.seed + i, gains,
                                                      args.max_steps, offload)} for i in range(args.episodes)]
    counts = Counter(e["class"] for e in episodes)
    timing = {k: [e[k] for e in episodes if k in e] for k in ("touch_to_held", "close_to_open")}
    report = {"run": str(args.run), "variant": args.variant, "gains": args.gains, "episodes": episodes,
              "classes": dict(counts.most_common()),
              "timing_median": {k: float(np.median(v)) if v else None for k, v in timing.items()}}
    sys.stdout.write(json.dumps({k: report[k] for k in ("run", "variant", "gains", "classes", "timing_median")},
                                indent=1) + "\n")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
