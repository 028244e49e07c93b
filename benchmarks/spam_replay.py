"""Can the robot execute accelerated demonstrations? Replay them open loop on several servo settings.

For each task, the scripted demos of seeds 0..N-1 are recorded (stock servos), accelerated (SPAM at
several target rates fm, every s-th target) and their kept joint targets sent one per control step
(50 Hz) from the demo's initial object poses, on each servo setting (``--gains``). The table gives the
replay success, the mean steps to success and the peak arm actuator force of the replays (the stock
force limits are 150 / 300 / 100 / 100 N m on waist / shoulder / elbow / forearm roll). With
``--feedforward`` a servo setting with damping also runs with the target velocities fed forward
(``control="joint_velocity"``): ``ff-`` uses the recorded convention (backward difference, what a policy
trained on ``action_qvel`` predicts), ``ff+`` the forward difference of the kept targets.

    python benchmarks/spam_replay.py --tasks all --episodes 4 --gains stock,high,arm=2 --feedforward \
        --out benchmarks/results/replay_gains
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from sril_trl.envs import TASKS, ServoGains, make_env, parse_gains, run_expert
from sril_trl.transforms import SPAMDownsample, StrideDownsample

ARM_ACTUATORS = [0, 1, 2, 3, 4, 5, 8, 9, 10, 11, 12, 13]


def replay(task: str, targets: np.ndarray, poses: np.ndarray, gains: ServoGains, feedforward: str | None):
    """(success, steps to success or None, peak |arm actuator force|) of one open-loop replay."""
    control = "joint_velocity" if feedforward else "joint"
    env = make_env(task, gains=gains, control=control, max_steps=len(targets) + 30)
    td = env.reset(TensorDict({"object_poses": torch.as_tensor(poses)}, []))
    velocity = np.zeros_like(targets)
    if feedforward == "backward":
        velocity[1:] = (targets[1:] - targets[:-1]) / 0.02
    elif feedforward == "forward":
        velocity[:-1] = (targets[1:] - targets[:-1]) / 0.02
    peak = 0.0
    for t in range(len(targets) + 30):  # 30 steps of holding the last target to finish the motion
        i = min(t, len(targets) - 1)
        action = targets[i] if not feedforward else np.concatenate([targets[i], velocity[i] * (t < len(targets))])
        td["action"] = torch.as_tensor(action, dtype=torch.float32)
        td = env.step(td)["next"]
        peak = max(peak, float(np.abs(env.physics.data.actuator_force[ARM_ACTUATORS]).max()))
        if bool(td["success"]):
            env.close()
            return True, t + 1, peak
        if bool(td["done"]):
            break
    env.close()
    return False, None, peak


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="transfer_cube,bimanual_insertion", help="comma-separated, or all")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--gains", default="stock,high", help="comma-separated presets; custom: arm=2;damping=0.01")
    parser.add_argument("--methods", default="original,spam10,spam2.5,stride2,stride3,stride4")
    parser.add_argument("--feedforward", action="store_true")
    parser.add_argument("--out", default=None, help="folder for results.json and table.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    gains = [parse_gains(g.replace(";", ",")) for g in args.gains.split(",")]
    settings = [(g, None) for g in gains]
    if args.feedforward:
        settings += [(g, ff) for g in gains if g.damping > 0 for ff in ("backward", "forward")]
    columns = [g.name + {None: "", "backward": " ff-", "forward": " ff+"}[ff] for g, ff in settings]
    rows = []
    for task in tasks:
        demos = [run_expert(task, seed)[0] for seed in range(args.episodes)]
        data = torch.cat(demos)
        for method in args.methods.split(","):
            if method == "original":
                accel = StrideDownsample(1)
            elif method.startswith("spam"):
                accel = SPAMDownsample(fm=float(method[4:])).fit(data)
            else:
                accel = StrideDownsample(int(method[6:]))
            kept = [accel.indices(d).numpy() for d in demos]
            ratio = sum(len(k) for k in kept) / sum(d.shape[0] for d in demos)
            row = {"task": task, "method": method, "kept": ratio, "results": {}}
            for (g, ff), col in zip(settings, columns):
                out = [replay(task, d["action"].double().numpy()[k], d["observation", "env_state"][0].double().numpy(),
                              g, ff) for d, k in zip(demos, kept)]
                wins = [s for ok, s, _ in out if ok]
                row["results"][col] = {"success": len(wins), "episodes": len(out),
                                       "steps_mean": float(np.mean(wins)) if wins else None,
                                       "peak_force": max(p for _, _, p in out)}
            rows.append(row)
            print(task, method, {c: (r["success"], r["steps_mean"]) for c, r in row["results"].items()}, flush=True)
    lines = ["| task | demo | kept | " + " | ".join(columns) + " |", "|---|---|---:|" + "---:|" * len(columns)]
    for row in rows:
        cells = []
        for col in columns:
            r = row["results"][col]
            steps = f" @{r['steps_mean']:.0f}" if r["steps_mean"] is not None else ""
            cells.append(f"{r['success']}/{r['episodes']}{steps} ({r['peak_force']:.0f} N m)")
        lines.append(f"| {row['task']} | {row['method']} | {100 * row['kept']:.0f}% | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps({"command": "python benchmarks/spam_replay.py " + " ".join(
            argv if argv is not None else __import__("sys").argv[1:]), "rows": rows}, indent=1))
        (out / "table.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
