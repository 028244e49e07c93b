"""Why latency decides ``conveyor_handover``: open-loop replays of the expert with inference holds.

An executor whose policy takes ``d`` control steps per call and that calls it every ``k`` plan steps
holds its last command for ``d`` steps before every ``k``-th step of its plan, so it runs the plan
``(k + d) / k`` times slower while the conveyor does not wait. For each seed this records the scripted
expert's joint targets (what ``sril record`` keeps), inserts those holds, replays the result open loop
and reports per call period: success, whether the part was caught (stage >= 2), when the right gripper
got into its catch pose and when the part fell off the conveyor's end (into the chute) instead.

It also measures the right arm's reach along the conveyor (``--reach``): the mocap holds the catch
orientation at points along the conveyor; a point is in reach when the gripper gets within 1 cm of it.

    python benchmarks/conveyor_latency.py --seeds 10                 # d = 12, k = 1, 2, 3, 4, 5, 10, and no holds
    python benchmarks/conveyor_latency.py --seeds 10 --reach --json conveyor_latency.json
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from sril_trl.envs import make_env  # noqa: E402
from sril_trl.envs.aloha import INIT_MOCAP_LEFT, AlohaEnv  # noqa: E402
from sril_trl.envs.experts import ee_rollout  # noqa: E402
from sril_trl.envs.tasks import get_task  # noqa: E402
from sril_trl.envs.tasks.base import MAX_STAGE, axis_angle_quat  # noqa: E402

TASK = "conveyor_handover"
#: the expert's right gripper reaches its catch pose at this plan step (its waypoint 85)
CATCH_READY = 85


def delayed_targets(targets: np.ndarray, start: np.ndarray, period: int | None, delay: int):
    """The commands an executor with holds sends: ``delay`` repeats of the last command before every
    ``period``-th plan step (``period=None``: no holds). Returns (commands [N, 14], plan step of each)."""
    commands, plan = [], []
    last = start
    for p, target in enumerate(targets):
        if period is not None and p % period == 0:
            commands.extend([last] * delay)
            plan.extend([p - 1] * delay)
        commands.append(target)
        plan.append(p)
        last = target
    return np.asarray(commands), np.asarray(plan)


def replay(commands: np.ndarray, poses: np.ndarray) -> dict:
    """Run ``commands`` open loop from ``poses``; stops at success or once the part is in the chute."""
    task = get_task(TASK)
    env = make_env(TASK, max_steps=len(commands), terminate_on_success=True)
    td = env.reset(TensorDict({"object_poses": torch.as_tensor(poses)}, []))
    part = env.physics.model.name2id("red_cube", "body")
    out = {"success": False, "max_stage": 0, "caught_step": None, "lost_step": None, "steps": 0}
    for t, command in enumerate(commands):
        td["action"] = torch.as_tensor(command, dtype=torch.float32)
        td = env.step(td)["next"]
        stage = int(td["stage"])
        out["max_stage"] = max(out["max_stage"], stage)
        if stage >= 2 and out["caught_step"] is None:
            out["caught_step"] = t + 1
        x, _, z = env.physics.data.xpos[part]
        if x > task.belt.end_x and z < task.belt.surface_z - task.belt.chute_top_gap:
            out["lost_step"] = t + 1
            break
        if stage >= MAX_STAGE or bool(td["done"]):
            out["success"] = stage >= MAX_STAGE
            break
    out["steps"] = t + 1
    env.close()
    return out


def reach_along_conveyor(xs: np.ndarray, steps: int = 150) -> list[float]:
    """For each x: how far (m) the right gripper stays from the expert's catch pose moved along the
    conveyor to x (mocap scene, through the expert's via point; the expert's own catch pose is the
    reference, so the error at ``catch_x`` is 0)."""
    from sril_trl.envs.tasks.base import Waypoint, interpolate_waypoints

    task = get_task(TASK)
    env = AlohaEnv(TASK, control="ee", seed=0, terminate_on_success=False)
    quat = axis_angle_quat([0, 1, 0], task.catch_tilt)
    gripper = env.physics.model.name2id("vx300s_right/gripper_link", "body")

    def settle(x: float) -> np.ndarray:
        td = env.reset()
        _, start = env.mocap_poses()
        catch = np.array([x, task.belt.y, task.belt.surface_z + task.catch_dz])
        right = [Waypoint(0, start[:3], start[3:], 0), Waypoint(30, [0.25, 0.55, 0.3], quat, 1),
                 Waypoint(55, catch + [0, 0, 0.06], quat, 1), Waypoint(85, catch, quat, 1),
                 Waypoint(steps, catch, quat, 1)]
        path = interpolate_waypoints(right, steps)
        for t in range(steps):
            td["action"] = torch.as_tensor(np.r_[INIT_MOCAP_LEFT, 0.0, path[t]], dtype=torch.float32)
            td = env.step(td)["next"]
        return env.physics.data.xpos[gripper].copy()

    reference = settle(task.catch_x)
    errors = [float(np.linalg.norm(settle(x) - reference - [x - task.catch_x, 0, 0])) for x in xs]
    env.close()
    return errors


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1")
    parser.add_argument("--delay", type=int, default=12, help="control steps held per policy call")
    parser.add_argument("--periods", type=int, nargs="+", default=[1, 2, 3, 4, 5, 10])
    parser.add_argument("--reach", action="store_true", help="also measure the reach along the conveyor")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    task = get_task(TASK)
    started = time.perf_counter()
    rows: dict[str, list] = {}
    seeds = []
    for seed in range(args.seeds):
        targets, poses, ee_stage = ee_rollout(TASK, seed)
        arrival = task.arrival_step(poses)
        seeds.append({"seed": seed, "arrival_step": arrival, "speed": float(poses[14]),
                      "ee_stage": ee_stage})
        start = make_env(TASK).reset(TensorDict({"object_poses": torch.as_tensor(poses)}, []))
        start = start["observation", "last_action"].double().numpy()
        for period in [None, *args.periods]:
            commands, plan = delayed_targets(targets, start, period, args.delay)
            result = replay(commands, poses)
            result["ready_step"] = int(np.argmax(plan >= CATCH_READY)) + 1
            result["seed"] = seed
            rows.setdefault("none" if period is None else str(period), []).append(result)
    lines = [
        f"d = {args.delay} held steps per call; {args.seeds} seeds; part arrival step (at the stop point) "
        f"{min(s['arrival_step'] for s in seeds):.0f}-{max(s['arrival_step'] for s in seeds):.0f}",
        "",
        "| call every k plan steps | slowdown | success | caught (stage >= 2) | gripper in catch pose at step "
        "| part lost in the chute at step |",
        "|---|---|---|---|---|---|",
    ]
    for name, results in rows.items():
        k = None if name == "none" else int(name)
        slow = 1.0 if k is None else (k + args.delay) / k
        ready = [r["ready_step"] for r in results]
        lost = [r["lost_step"] for r in results if r["lost_step"] is not None]
        lines.append(
            f"| {'no holds' if k is None else k} | {slow:.1f}x | {sum(r['success'] for r in results)}/{len(results)} "
            f"| {sum(r['max_stage'] >= 2 for r in results)}/{len(results)} | {min(ready)}-{max(ready)} "
            f"| {f'{min(lost)}-{max(lost)} ({len(lost)} episodes)' if lost else '-'} |"
        )
    report = {"delay": args.delay, "seeds": seeds, "rows": rows}
    if args.reach:
        xs = np.round(np.arange(-0.30, task.belt.end_x + 1e-9, 0.04), 3)
        err = np.asarray(reach_along_conveyor(xs))
        report["reach"] = {"x": xs.tolist(), "error_m": err.tolist()}
        lines += ["", "right gripper's error (mm) from the catch pose moved along the conveyor to x:",
                  " ".join(f"{x:+.2f}:{e * 1000:.0f}" for x, e in zip(xs, err))]
        inside = xs[err <= 0.01]
        if inside.size:
            lo = float(inside.min())
            window = [((lo - task.stop_x) / s["speed"] / 0.02 + s["arrival_step"],
                       (task.belt.end_x - task.stop_x) / s["speed"] / 0.02 + s["arrival_step"]) for s in seeds]
            report["reach"]["window_steps"] = window
            lines.append(
                f"within 1 cm from x = {lo:+.2f} to the end (x = {task.belt.end_x:.3f}): the part is in "
                f"reach from step {min(w[0] for w in window):.0f}-{max(w[0] for w in window):.0f} "
                f"to step {min(w[1] for w in window):.0f}-{max(w[1] for w in window):.0f}"
            )
    lines.append(f"\n({time.perf_counter() - started:.0f} s)")
    print("\n".join(lines))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
