"""Where the hand-over of transfer and restore fails: policy rollouts classified step by step (issue 29.3).

In ``transfer_restore`` the right arm lifts the cube (stage 1), the left fingers touch it in the air (stage 2),
the left arm holds it alone (stage 3) and drops it into the box (stage 4). The scripted expert closes the left
gripper over steps 310-330 and opens the right one over 335-350, holding both for a moment in between. This
script rolls a checkpoint out (every step a policy call and the temporal ensemble, ``act_te``: what
``sril_act_no_sil`` runs; SRIL's offloading executor is not probed, as its rollouts hold one entry per policy
call, not per control step), records every control
step's stage, gripper commands and positions, gripper forces (``eeft``) and the cube's pose, and classifies
each episode by its furthest stage and, for those stuck at the hand-over (furthest stage 2), by what the
grippers did after the left first touched the cube:

* ``left never closes``: the left gripper command stays above half open;
* ``right never opens``: the left closes, the right command stays below half open (both hold the cube);
* ``cube dropped``: the right opens and the cube falls back to the table;
* ``left misses``: the right opens, the cube stays in the air but the left does not hold it alone.

Episodes the left arm holds but does not restore (furthest stage 3) are classified by the restore phase
(``restore`` in the report): ``never released`` (the left command never opens after the cube is held),
``released outside the box`` (the cube ends on the table), ``released on the rim`` (it ends above the table but
not inside), ``released inside, not restored`` (inside but touched or tilted). For every held episode it also
records the cube's horizontal offset from the box centre and its height over the wall tops when the left command
first opens (the box's free interior leaves 2 cm of play on each side of the cube; the walls' tops are 2.7 cm
over the box's origin, the floor's centre), and the left fingers' and the cube's positions then and when the left
first holds the cube alone (the fingers by forward kinematics of the left arm's joints).

It also times the hand-over where it happens: the steps from the left's first touch to stage 3, and from the
left command's closing to the right command's opening (the expert: ~5 steps apart at 50 Hz, i.e. ~2 at stride 3).

    python benchmarks/handover_probe.py --run runs/bench/recorded_new/runs/transfer_restore/act_stride3_stock_s0 \\
        --gains firm --episodes 20 --json /tmp/handover_s0.json
    python benchmarks/handover_probe.py --table /tmp/handover_*.json     # the reports side by side
    python benchmarks/handover_probe.py --table /tmp/handover_*.json --restore --plot /tmp/release.png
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
CUBE, BOX, BOX_QUAT = slice(0, 3), slice(7, 10), slice(10, 14)  # the cube's and the box's poses in env_state


def _rotation(quat: np.ndarray) -> np.ndarray:
    import mujoco

    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def left_fingers_xy(qpos: np.ndarray) -> np.ndarray:
    """[T, 2]: the horizontal position of the left fingers' link frame at each step's joint positions
    (forward kinematics of the left arm's six joints; the fingers' opening does not move that frame)."""
    import mujoco

    from sril_trl.envs import AlohaEnv

    env = AlohaEnv("transfer_restore")
    model, data = env.physics.model.ptr, env.physics.data.ptr
    fingers = [model.body(f"vx300s_left/{side}_finger_link").id for side in ("left", "right")]
    out = np.empty((len(qpos), 2))
    for t, q in enumerate(qpos):
        data.qpos[0:6] = q[0:6]
        mujoco.mj_kinematics(model, data)
        out[t] = data.xpos[fingers, :2].mean(0)
    env.close()
    return out


def classify_restore(stage: np.ndarray, action: np.ndarray, env_state: np.ndarray,
                     fingers_xy: np.ndarray | None = None) -> dict:
    """The restore phase of an episode the left arm held the cube in (stage 3): how the cube was released
    (``restore``) and, at the left command's first opening after the hold, the cube's horizontal offset from the
    box centre (``release_offset_cm``) and its height over the box's wall tops (``release_height_cm``)."""
    from sril_trl.envs.tasks.restore import BOX as BOX_SHAPE

    held = int(np.flatnonzero(stage >= 3)[0])
    opened = np.flatnonzero(action[held:, LEFT] > 0.5)
    out: dict = {}
    if fingers_xy is not None:  # where the grasp was made: the fingers and the cube when the left first holds it
        out["held_fingers_xy_cm"] = [round(100 * float(v), 2) for v in fingers_xy[held]]
        out["held_cube_xy_cm"] = [round(100 * float(v), 2) for v in env_state[held, CUBE][:2]]
    if len(opened):
        t = held + int(opened[0])
        cube, box = env_state[t, CUBE], env_state[t, BOX]
        out["release_offset_cm"] = round(100 * float(np.linalg.norm(cube[:2] - box[:2])), 2)
        out["release_height_cm"] = round(100 * float(cube[2] - box[2] - BOX_SHAPE.wall_top), 2)
        out["release_xy_cm"] = [round(100 * float(v), 2) for v in cube[:2]]
        out["box_xy_cm"] = [round(100 * float(v), 2) for v in box[:2]]
        if fingers_xy is not None:  # where the arm put the fingers, against where the cube is in them
            out["fingers_xy_cm"] = [round(100 * float(v), 2) for v in fingers_xy[t]]
    if stage.max() >= 4:
        out["restore"] = "restored"
        return out
    cube, box = env_state[-1, CUBE], env_state[-1, BOX]
    inside = BOX_SHAPE.contains(box, _rotation(env_state[-1, BOX_QUAT]), cube)
    if not len(opened):
        out["restore"] = "never released"
    elif cube[2] < TABLE_Z and not inside:
        out["restore"] = "released outside the box"
    elif not inside:
        out["restore"] = "released on the rim"
    else:
        out["restore"] = "released inside, not restored"
    return out


def classify(stage: np.ndarray, action: np.ndarray, cube_z: np.ndarray, qpos: np.ndarray | None = None,
             eeft: np.ndarray | None = None, env_state: np.ndarray | None = None) -> dict:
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
        if env_state is not None:
            out.update(classify_restore(stage, action, env_state, None if qpos is None else left_fingers_xy(qpos)))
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


def traced_rollout(policy, task: str, variant: str, seed: int, gains, max_steps, offload: dict | None = None):
    """One seeded episode of ``policy``: (stage [T], executed command [T, 14], the rollout tensordict)."""
    from sril_trl import keys
    from sril_trl.evaluation.rollout import make_eval_env

    env = make_eval_env(policy, task, variant, max_steps=max_steps, gains=gains, **(offload or {}))
    env.set_seed(seed)
    with torch.no_grad():
        td = env.rollout(env.base_env.max_steps, policy=policy, break_when_any_done=True)
    env.close()
    stage = td["next", keys.STAGE].reshape(-1).numpy()
    action = td["next", keys.LAST_ACTION].reshape(len(stage), -1).numpy()  # the command executed at each step
    return stage, action, td


def rollout(policy, task: str, variant: str, seed: int, gains, max_steps, offload: dict | None = None):
    stage, action, td = traced_rollout(policy, task, variant, seed, gains, max_steps, offload)
    env_state = td["next", "observation", "env_state"].numpy()
    return classify(stage, action, env_state[:, 2], td["next", "observation", "qpos"].numpy(),
                    td["next", "observation", "eeft"].numpy(), env_state)


def expert_episode(seed: int) -> dict:
    """The scripted expert's demo of ``seed`` (stock servos), classified the same way."""
    from sril_trl import keys
    from sril_trl.envs import run_expert

    demo, _ = run_expert("transfer_restore", seed)
    stage = demo["next", keys.STAGE].reshape(-1).numpy()
    env_state = demo["next", "observation", "env_state"].numpy()
    return classify(stage, demo[keys.ACTION_KEY].numpy(), env_state[:, 2], demo["next", "observation", "qpos"].numpy(),
                    demo["next", "observation", "eeft"].numpy(), env_state)


def checkpoint_name(run: str) -> str:
    """A report's checkpoint as a table names it: the run folder, ``RUN @STEP`` for a learning-curve point."""
    if run == "None":
        return "scripted expert"
    path = Path(run)
    return f"{path.parent.parent.name} @{path.name}" if path.parent.name == "steps" else path.name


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
        lines.append(f"| {checkpoint_name(r['run'])} | {r['gains'] or '-'} | "
                     f"{len(eps)} | " + " | ".join(counts) + f" | {opening(('cube dropped',))} / {held} |")
    return "\n".join(lines) + "\n"


RESTORE_CLASSES = ("restored", "never released", "released outside the box", "released on the rim",
                   "released inside, not restored")


def restore_table(reports: list[dict]) -> str:
    """One row per probe report, over the episodes the left arm held the cube in: the restore classes' counts and
    medians (restored / not restored) of the release offset from the box centre, the height over its walls, how
    far ahead of the left fingers' frame the cube is held (the grasp depth) and the cube's x at the hold."""
    head = ["checkpoint", "servos", "held by the left", *RESTORE_CLASSES,
            "offset at release, cm: restored / not", "height over the walls, cm: restored / not",
            "cube ahead of the fingers in x, cm: restored / not", "cube's x at the hold, cm: restored / not"]
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for r in reports:
        eps = [e for e in r["episodes"] if "restore" in e]
        counts = Counter(e["restore"] for e in eps)

        def value(e, key):
            if key == "ahead_cm":  # how far ahead of the left fingers' frame the cube is held: the grasp depth
                return e["release_xy_cm"][0] - e["fingers_xy_cm"][0] if "fingers_xy_cm" in e else None
            if key == "held_x_cm":  # where the right arm had brought the cube when the left took it
                return e["held_cube_xy_cm"][0] if "held_cube_xy_cm" in e else None
            return e.get(key)

        def median(key, restored):
            values = [value(e, key) for e in eps if (e["restore"] == "restored") == restored]
            values = [v for v in values if v is not None]
            return f"{np.median(values):.1f}" if values else "-"

        lines.append(f"| {checkpoint_name(r['run'])} | {r['gains'] or '-'} | "
                     f"{len(eps)} | " + " | ".join(str(counts.get(c, 0)) for c in RESTORE_CLASSES) +
                     f" | {median('release_offset_cm', True)} / {median('release_offset_cm', False)} | "
                     f"{median('release_height_cm', True)} / {median('release_height_cm', False)} | "
                     f"{median('ahead_cm', True)} / {median('ahead_cm', False)} | "
                     f"{median('held_x_cm', True)} / {median('held_x_cm', False)} |")
    return "\n".join(lines) + "\n"


def restore_plot(reports: list[dict], out: Path) -> None:
    """One panel per report: at each held episode's release, the cube's and the left fingers' horizontal offsets
    from the box centre (cm), restored episodes filled, failed ones hollow; the square is the cube centre's
    2 cm of play inside the box."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(reports), figsize=(2.8 * len(reports), 2.6), sharex=True, sharey=True,
                             squeeze=False)
    for ax, r in zip(axes[0], reports):
        eps = [e for e in r["episodes"] if "release_xy_cm" in e]
        for restored, style in ((True, dict(facecolors="C0")), (False, dict(facecolors="none"))):
            sel = [e for e in eps if (e["restore"] == "restored") == restored]
            if not sel:
                continue
            box = np.array([e["box_xy_cm"] for e in sel])
            cube = np.array([e["release_xy_cm"] for e in sel]) - box
            ax.scatter(cube[:, 0], cube[:, 1], edgecolors="C0", s=22, **style,
                       label="cube, " + ("restored" if restored else "not restored"))
            if all("fingers_xy_cm" in e for e in sel):
                fingers = np.array([e["fingers_xy_cm"] for e in sel]) - box
                ax.scatter(fingers[:, 0], fingers[:, 1], marker="x" if restored else "+", color="C3", s=22,
                           label="fingers, " + ("restored" if restored else "not restored"))
        ax.add_patch(plt.Rectangle((-2, -2), 4, 4, fill=False, ls="--", color="gray"))
        name = checkpoint_name(r["run"])
        # a cube that fell far off the table edge would stretch the panel: the view stops at 11 cm
        ax.set(title=f"{name}\n{r['gains'] or 'stock'}", xlabel="x - box x (cm)", aspect="equal", xlim=(-11, 5),
               ylim=(-5, 5))
        ax.title.set_fontsize(8)
    axes[0][0].set_ylabel("y - box y (cm)")
    axes[0][-1].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def probe_parser(description: str, run_help: str) -> argparse.ArgumentParser:
    """The probes' shared flags: a checkpoint's rollouts on validation seeds, or ``--table`` of saved reports."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--run", type=Path, default=None, help=run_help)
    p.add_argument("--gains", default=None, help="servos (default: the checkpoint's)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=200_000, help="first seed (validation seeds by default)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--table", nargs="+", type=Path, default=None, metavar="JSON",
                   help="print the markdown table of these probe reports and exit")
    return p


def dataset_report(script: str, path: Path, episodes) -> dict | None:
    """A probe's report of the dataset at ``path``: its ``episodes(path)`` and the servos that recorded them;
    ``None``, after one line on stderr naming ``script``, where ``path`` holds no dataset."""
    if not (path / "meta.json").is_file():
        print(f"{script}: {path} is not a dataset (no meta.json)", file=sys.stderr)
        return None
    observations = json.loads((path / "meta.json").read_text()).get("observations") or {}
    return {"data": str(path), "gains": observations.get("servos", "stock"), "episodes": episodes(path)}


def table_or_data(script: str, args, table, episodes) -> tuple[int | None, dict | None]:
    """The probes' inputs other than a checkpoint, for ``main``: ``--table`` prints ``table`` of the saved reports
    (exit code 0); ``--data`` gives the dataset's report (or exit code 2 where it is none); with neither and no
    ``--run``, one line on stderr and exit code 2. ``(None, None)``: probe the checkpoint ``--run``."""
    if args.table:
        sys.stdout.write(table([json.loads(path.read_text()) for path in args.table]))
        return 0, None
    if args.data is not None:
        report = dataset_report(script, args.data, episodes)
        return (2, None) if report is None else (None, report)
    if args.run is None:
        print(f"{script}: --run (a checkpoint), --data (a dataset) or --table (probe reports) is needed",
              file=sys.stderr)
        return 2, None
    return None, None


def save_report(report: dict, shown: tuple[str, ...], path: Path | None) -> None:
    """Print ``report``'s ``shown`` entries; write the whole report to ``path`` (a JSON file) when given."""
    sys.stdout.write(json.dumps({k: report[k] for k in shown}, indent=1) + "\n")
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=1))


def main(argv=None) -> int:
    from sril_trl.envs.control import parse_gains
    from sril_trl.modules import load_policy

    p = probe_parser(__doc__.splitlines()[0], "a transfer_restore checkpoint (none: the scripted expert)")
    p.add_argument("--restore", action="store_true", help="with --table: the restore phase's table")
    p.add_argument("--plot", type=Path, default=None, help="with --table: a PNG of the release offsets")
    args = p.parse_args(argv)
    if args.table:
        reports = [json.loads(path.read_text()) for path in args.table]
        sys.stdout.write((restore_table if args.restore else table)(reports))
        if args.plot:
            restore_plot(reports, args.plot)
        return 0
    torch.set_num_threads(1)
    task = "transfer_restore"
    if args.run is None:
        episodes = [{"seed": args.seed + i, **expert_episode(args.seed + i)} for i in range(args.episodes)]
    else:
        policy = load_policy(args.run, task=task).eval()
        gains = parse_gains(args.gains) if args.gains else None
        episodes = [{"seed": args.seed + i, **rollout(policy, task, "act_te", args.seed + i, gains, args.max_steps)}
                    for i in range(args.episodes)]
    counts = Counter(e["class"] for e in episodes)
    timing = {k: [e[k] for e in episodes if k in e] for k in ("touch_to_held", "close_to_open")}
    report = {"run": str(args.run), "variant": "act_te", "gains": args.gains, "episodes": episodes,
              "classes": dict(counts.most_common()),
              "timing_median": {k: float(np.median(v)) if v else None for k, v in timing.items()}}
    save_report(report, ("run", "variant", "gains", "classes", "timing_median"), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
