"""Where bimanual stack fails: policy rollouts classified by the final placement (issue 29).

In ``bimanual_stack`` the right arm puts the red cube on the table centre (stage 3 once it rests there,
released, with the blue cube held off the table by the left arm), then the left arm sets the blue cube on it
and lets go (stage 4, success). This script rolls a checkpoint out with every step a policy call and the temporal
ensemble (``act_te``, what ``sril_act_no_sil`` runs; SRIL's offloading executor is not probed, as its rollouts hold
one entry per policy call, not per control step), records every control step's
stage, left gripper command and both cubes' poses, and classifies each episode by its furthest stage and, for
those that reach stage 3 but not 4, by what happens when the left gripper command first opens after stage 3:

* ``never released``: the left command stays below half open;
* ``released off the red cube``: at that step the blue cube's centre is more than a half edge (2 cm) from the
  red one's, horizontally;
* ``released over it, fell``: within a half edge, but the blue cube does not come to rest on the red one.

For every released episode (stacked or not) it records the blue cube's horizontal offset from the red one and
its height over it (the expert lets go 4 mm above resting) at the release, and both cubes' distances from the
table centre then (the red one is placed within ``centre_tol`` = 5 cm of it).

    python benchmarks/stack_probe.py --run runs/bench/budget10k/runs/bimanual_stack/act_s0 --episodes 20 \\
        --json /tmp/stack_act.json
    python benchmarks/stack_probe.py --table /tmp/stack_*.json
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import handover_probe  # noqa: E402

LEFT = 6  # the left gripper dim of the 14-dim command (0 closed, 1 open)
RED, BLUE = slice(0, 3), slice(7, 10)  # the cubes' positions in env_state
CUBE_HALF = 0.02
CLASSES = ("stacked", "released over it, fell", "released off the red cube", "never released",
           "both lifted, red not placed", "grasp fails")


def classify(stage: np.ndarray, action: np.ndarray, env_state: np.ndarray) -> dict:
    """One episode's class and release geometry from its per-step ``stage`` [T], commands ``action`` [T, 14]
    and ``env_state`` [T, 14] (red cube pose, then blue)."""
    furthest = int(stage.max())
    out = {"furthest_stage": furthest}
    if furthest < 3:
        out["class"] = "both lifted, red not placed" if furthest == 2 else "grasp fails"
        return out
    start = int(np.argmax(stage >= 3))
    opened = np.flatnonzero(action[start:, LEFT] > 0.5)
    if opened.size == 0:
        out["class"] = "never released"
        return out
    t = start + int(opened[0])
    offset = env_state[t, BLUE] - env_state[t, RED]
    centre = np.array([0.0, 0.5])
    out.update(release_step=t, release_offset_cm=float(np.linalg.norm(offset[:2]) * 100),
               release_offset_xy_cm=[float(v) for v in offset[:2] * 100],
               release_height_cm=float((offset[2] - 2 * CUBE_HALF) * 100),
               red_from_centre_cm=float(np.linalg.norm(env_state[t, RED][:2] - centre) * 100),
               blue_from_centre_cm=float(np.linalg.norm(env_state[t, BLUE][:2] - centre) * 100))
    if furthest == 4:
        out["class"] = "stacked"
    elif out["release_offset_cm"] > CUBE_HALF * 100:
        out["class"] = "released off the red cube"
    else:
        out["class"] = "released over it, fell"
    return out


def rollout(policy, seed: int, gains, max_steps, m: float | None = None) -> dict:
    stage, action, td = handover_probe.traced_rollout(policy, "bimanual_stack", "act_te", seed, gains, max_steps,
                                                      None if m is None else {"m": m})
    return classify(stage, action, td["next", "observation", "env_state"].numpy())


def checkpoint_label(run: str) -> str:
    """A checkpoint as the table names it: ``bench: run`` for a bench's (``.../BENCH/runs/TASK/RUN``), so two
    benches' ``act_stride3_firm_s0`` stay apart; else the folder's name."""
    parts = Path(run).parts
    if len(parts) >= 4 and parts[-3] == "runs":
        return f"{parts[-4]}: {parts[-1]}"
    return Path(run).name


def table(reports: list[dict]) -> str:
    """One row per probe report: the classes' counts and the median release geometry of the stacked and of
    the failed releases."""
    lines = ["| checkpoint | servos | ensemble m | episodes | " + " | ".join(CLASSES)
             + " | release offset, stacked / failed (cm) | release height, stacked / failed (cm) |",
             "|---|---|---:|---:|" + "---:|" * len(CLASSES) + "---:|---:|"]
    for r in reports:
        eps = r["episodes"]
        counts = Counter(e["class"] for e in eps)

        def median(key, stacked):
            values = [e[key] for e in eps if key in e and (e["class"] == "stacked") == stacked]
            return f"{np.median(values):.1f}" if values else "-"

        m = -0.01 if r.get("m") is None else r["m"]
        lines.append(f"| {checkpoint_label(r['run'])} | {r.get('gains') or 'its own'} | {m:g} | {len(eps)} | "
                     + " | ".join(str(counts.get(c, 0)) for c in CLASSES)
                     + f" | {median('release_offset_cm', True)} / {median('release_offset_cm', False)}"
                     + f" | {median('release_height_cm', True)} / {median('release_height_cm', False)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from sril_trl.envs.control import parse_gains
    from sril_trl.modules import load_policy

    p = handover_probe.probe_parser(__doc__.splitlines()[0], "a bimanual_stack checkpoint")
    p.add_argument("--m", type=float, default=None,
                   help="the ensemble's weight exponent (w_k = exp(-m k), k = 0 newest; default ACT's -0.01)")
    args = p.parse_args(argv)
    if args.table:
        sys.stdout.write(table([json.loads(path.read_text()) for path in args.table]))
        return 0
    if args.run is None:
        print("stack_probe: --run (a checkpoint) or --table (probe reports) is needed", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    policy = load_policy(args.run, task="bimanual_stack").eval()
    gains = parse_gains(args.gains) if args.gains else None
    episodes = [{"seed": args.seed + i, **rollout(policy, args.seed + i, gains, args.max_steps, args.m)}
                for i in range(args.episodes)]
    report = {"run": str(args.run), "variant": "act_te", "gains": args.gains, "m": args.m, "episodes": episodes,
              "classes": dict(Counter(e["class"] for e in episodes).most_common())}
    handover_probe.save_report(report, ("run", "variant", "gains", "m", "classes"), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
