"""Where bimanual stack fails: policy rollouts classified by the final placement (issue 29).

In ``bimanual_stack`` the right arm puts the red cube on the table centre (stage 3 once it rests there,
released, with the blue cube held off the table by the left arm), then the left arm sets the blue cube on it
and lets go (stage 4, success). This script rolls a checkpoint out with every step a policy call and the temporal
ensemble (``act_te``, what ``sril_act_no_sil`` runs; SRIL's offloading executor is not probed, as its rollouts hold
one entry per policy call, not per control step), records every control step's
stage, left gripper command and both cubes' poses, and classifies each episode by its furthest stage and, for
those that reach stage 3 but not 4, by what happens when the left gripper command first opens after stage 3:

* ``never released``: the left command stays below half open (and the blue cube is not stacked: a policy
  may stack it opening its gripper less than half, and then the release is the first step of stage 4);
* ``released off the red cube``: at that step the blue cube's centre is more than a half edge (2 cm) from the
  red one's, horizontally;
* ``released over it, fell``: within a half edge, but the blue cube does not come to rest on the red one.

For every released episode (stacked or not) it records the blue cube's horizontal offset from the red one and
its height over it (the expert lets go 4 mm above resting) at the release, and both cubes' distances from the
table centre then (the red one is placed within ``centre_tol`` = 5 cm of it) and their signed horizontal
positions from it (x points from the left arm's side to the right arm's). The table gives the mean signed
offset of every release: a bias, unlike a spread, is one the policy makes the same way every time.
Each cube's offset in its gripper is recorded too, at its release (the red one at the first step of stage 3,
the blue one at the release above): the cube's centre minus the midpoint of the gripper's two finger links,
from the joint positions by forward kinematics. A cube placed off target with its hand also off target is
the arm's error; with the hand on target, the grasp's.

``--data DIR`` classifies a dataset's episodes (the demos a checkpoint was trained on) the same way, as the
reference a policy's geometry is read against.

    python benchmarks/stack_probe.py --run runs/bench/budget10k/runs/bimanual_stack/act_s0 --episodes 20 \\
        --json /tmp/stack_act.json
    python benchmarks/stack_probe.py --data runs/bench/budget30k/data/bimanual_stack_stride3_firm_sim \
        --json /tmp/stack_demos.json
    python benchmarks/stack_probe.py --table /tmp/stack_*.json
"""
from __future__ import annotations

import argparse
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
TABLE_CENTRE = np.array([0.0, 0.5])  # where the red cube goes (sril_trl.envs.tasks.stack)
CLASSES = ("stacked", "released over it, fell", "released off the red cube", "never released",
           "both lifted, red not placed", "grasp fails")


def classify(stage: np.ndarray, action: np.ndarray, env_state: np.ndarray, fingers: np.ndarray | None = None) -> dict:
    """One episode's class and release geometry from its per-step ``stage`` [T], commands ``action`` [T, 14]
    and ``env_state`` [T, 14] (red cube pose, then blue); with ``fingers`` [T, 2, 3] (the left and the right
    gripper's finger midpoints, :func:`finger_midpoints`), each cube's offset in its gripper at its release."""
    furthest = int(stage.max())
    out = {"furthest_stage": furthest}
    if furthest >= 3 and fingers is not None:
        placed = int(np.argmax(stage >= 3))
        out["red_in_hand_xy_cm"] = [float(v) for v in (env_state[placed, RED][:2] - fingers[placed, 1, :2]) * 100]
        out["right_hand_xy_cm"] = [float(v) for v in (fingers[placed, 1, :2] - TABLE_CENTRE) * 100]
    if furthest < 3:
        out["class"] = "both lifted, red not placed" if furthest == 2 else "grasp fails"
        return out
    start = int(np.argmax(stage >= 3))
    opened = np.flatnonzero(action[start:, LEFT] > 0.5)
    if opened.size == 0 and furthest < 4:
        out["class"] = "never released"
        return out
    t = start + int(opened[0]) if opened.size else int(np.argmax(stage >= 4))
    offset = env_state[t, BLUE] - env_state[t, RED]
    centre = TABLE_CENTRE
    if fingers is not None:
        out["blue_in_hand_xy_cm"] = [float(v) for v in (env_state[t, BLUE][:2] - fingers[t, 0, :2]) * 100]
        out["left_hand_xy_cm"] = [float(v) for v in (fingers[t, 0, :2] - centre) * 100]
    out.update(release_step=t, release_offset_cm=float(np.linalg.norm(offset[:2]) * 100),
               release_offset_xy_cm=[float(v) for v in offset[:2] * 100],
               release_height_cm=float((offset[2] - 2 * CUBE_HALF) * 100),
               red_from_centre_cm=float(np.linalg.norm(env_state[t, RED][:2] - centre) * 100),
               blue_from_centre_cm=float(np.linalg.norm(env_state[t, BLUE][:2] - centre) * 100),
               red_xy_cm=[float(v) for v in (env_state[t, RED][:2] - centre) * 100],
               blue_xy_cm=[float(v) for v in (env_state[t, BLUE][:2] - centre) * 100])
    if furthest == 4:
        out["class"] = "stacked"
    elif out["release_offset_cm"] > CUBE_HALF * 100:
        out["class"] = "released off the red cube"
    else:
        out["class"] = "released over it, fell"
    return out


_PHYSICS = {}


def finger_midpoints(qpos: np.ndarray) -> np.ndarray:
    """The left and the right gripper's finger-link midpoints [T, 2, 3] (world frame) of the arm joint
    positions ``qpos`` [T, 14] (the observation's layout), by forward kinematics of the task's model."""
    import mujoco
    from sril_trl.envs import AlohaEnv

    if "physics" not in _PHYSICS:
        physics = AlohaEnv("bimanual_stack").physics
        fingers = [[physics.model.name2id(f"vx300s_{side}/{f}_finger_link", "body") for f in ("left", "right")]
                   for side in ("left", "right")]
        _PHYSICS.update(physics=physics, fingers=fingers)
    physics, fingers = _PHYSICS["physics"], _PHYSICS["fingers"]
    out = np.empty((len(qpos), 2, 3))
    for t, q in enumerate(qpos):
        physics.data.qpos[0:6], physics.data.qpos[8:14] = q[0:6], q[7:13]
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)
        out[t] = [physics.data.xpos[ids].mean(axis=0) for ids in fingers]
    return out


def rollout(policy, seed: int, gains, max_steps, m: float | None = None) -> dict:
    stage, action, td = handover_probe.traced_rollout(policy, "bimanual_stack", "act_te", seed, gains, max_steps,
                                                      None if m is None else {"m": m})
    return classify(stage, action, td["next", "observation", "env_state"].numpy(),
                    finger_midpoints(td["next", "observation", "qpos"].numpy()))


def dataset_episodes(path: Path) -> list[dict]:
    """Every episode of the dataset at ``path``, classified as a rollout is (its ``seed`` is its index)."""
    from sril_trl.data.demos import load_episodes, split_episodes

    out = []
    for i, ep in enumerate(split_episodes(load_episodes(path, verify=True))):
        nxt = ep["next"]
        out.append({"seed": i, **classify(nxt["stage"].reshape(-1).numpy(), nxt["observation", "last_action"].numpy(),
                                          nxt["observation", "env_state"].numpy(),
                                          finger_midpoints(nxt["observation", "qpos"].numpy()))})
    return out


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
             + " | release offset, stacked / failed (cm) | release height, stacked / failed (cm)"
             + " | mean offset x, y (cm) | red x, blue x from centre (cm) | right hand x, left hand x (cm)"
             + " | red, blue in hand x (cm) |",
             "|---|---|---:|---:|" + "---:|" * len(CLASSES) + "---:|---:|---:|---:|---:|---:|"]
    for r in reports:
        eps = [{**e, "class": "stacked"} if e.get("furthest_stage") == 4 else e for e in r["episodes"]]
        counts = Counter(e["class"] for e in eps)  # reports of before the rule above: stage 4 is stacked

        def median(key, stacked):
            values = [e[key] for e in eps if key in e and (e["class"] == "stacked") == stacked]
            return f"{np.median(values):.1f}" if values else "-"

        def mean_xy(key, dims, fmt):
            values = [e[key] for e in eps if key in e]
            return fmt.format(*np.mean(values, axis=0)[list(dims)]) if values else "-"

        def mean_x(key):
            values = [e[key][0] for e in eps if key in e]
            return f"{np.mean(values):+.1f}" if values else "-"

        m = "-" if "data" in r else f"{-0.01 if r.get('m') is None else r['m']:g}"
        name = f"demos: {Path(r['data']).name}" if "data" in r else checkpoint_label(r["run"])
        lines.append(f"| {name} | {r.get('gains') or 'its own'} | {m} | {len(eps)} | "
                     + " | ".join(str(counts.get(c, 0)) for c in CLASSES)
                     + f" | {median('release_offset_cm', True)} / {median('release_offset_cm', False)}"
                     + f" | {median('release_height_cm', True)} / {median('release_height_cm', False)}"
                     + f" | {mean_xy('release_offset_xy_cm', (0, 1), '{:+.1f}, {:+.1f}')}"
                     + f" | {mean_x('red_xy_cm')}, {mean_x('blue_xy_cm')}"
                     + f" | {mean_x('right_hand_xy_cm')}, {mean_x('left_hand_xy_cm')}"
                     + f" | {mean_x('red_in_hand_xy_cm')}, {mean_x('blue_in_hand_xy_cm')} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from sril_trl.envs.control import parse_gains
    from sril_trl.modules import load_policy

    p = handover_probe.probe_parser(__doc__.splitlines()[0], "a bimanual_stack checkpoint")
    p.add_argument("--m", type=float, default=None,
                   help="the ensemble's weight exponent (w_k = exp(-m k), k = 0 newest; default ACT's -0.01)")
    p.add_argument("--data", type=Path, default=None, help="classify this dataset's episodes instead of rollouts")
    args = p.parse_args(argv)
    code, report = handover_probe.table_or_data("stack_probe", args, table, dataset_episodes)
    if code is not None:
        return code
    if report is not None:  # a dataset's episodes
        report["classes"] = dict(Counter(e["class"] for e in report["episodes"]).most_common())
        handover_probe.save_report(report, ("data", "classes"), args.json)
        return 0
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
