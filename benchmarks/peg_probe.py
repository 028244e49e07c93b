"""Where insertion's peg and socket move in their grips: rollouts with each object's pose in its gripper (issue 27.4).

In ``bimanual_insertion`` the right arm grasps the red peg and the left arm the blue socket, both lift them
(stage 2: both grippers touch their object, neither object touches the table), the peg touches the socket in
the air (stage 3) and then the pin inside it (stage 4, success). The servo diagnostics
(``benchmarks/servo_components.py``) found that the compressed plan needs the fingers' stiffness as well as
the arms', and read it from success alone; this probe measures what the fingers' stiffness holds. It rolls a
checkpoint out (every step a policy call and the temporal ensemble, ``act_te``: what ``sril_act_no_sil`` runs;
the offloading executor's rollouts hold one entry per policy call, not per control step), and for every
episode that lifts both objects it records each object's pose in the frame of the gripper that holds it (its
centre relative to the midpoint of the gripper's two finger links, its orientation relative to the gripper
link; the gripper's pose from the observed joint positions by forward kinematics) at two moments:

* ``lift``: the first step of stage 2;
* ``attempt``: the first step of stage 3 (the peg touches the socket), else, in an episode that never gets
  there, the step, while both are still held, at which the peg's centre comes closest to the socket's.

The report gives each object's move in its grip between the two (``peg_slip_mm``, ``peg_turn_deg``,
``socket_slip_mm``, ``socket_turn_deg``), how the peg meets the socket at the attempt (``offset_yz_mm``: the
distance of their centres across the insertion axis, world x; ``tilt_deg``: the angle between their
orientations; in the expert's demos about 2 mm and 5 degrees, both objects tilted toward each other),
whether an object was dropped after the lift (carried more than :data:`CARRIED` over its height at the lift,
then back within a third of that: ``dropped``), and the furthest stage. The table shows the medians over the
episodes that succeeded and over those that did not, so a grip that lets the peg turn on the way shows as a
larger move in the failures.

``--data DIR`` measures a dataset's episodes the same way (the demos a checkpoint was trained on, the
reference), from their recorded stages and observations.

    python benchmarks/peg_probe.py --run runs/bench/recorded10k/runs/bimanual_insertion/act_stride3_stock_s0 \\
        --gains stock --episodes 20 --json /tmp/peg_stock.json
    python benchmarks/peg_probe.py --data runs/bench/recorded10k/data/bimanual_insertion --json /tmp/peg_demos.json
    python benchmarks/peg_probe.py --table /tmp/peg_*.json
"""
from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import handover_probe  # noqa: E402
import stack_probe  # noqa: E402

TASK = "bimanual_insertion"
PEG, PEG_QUAT, SOCKET, SOCKET_QUAT = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 14)  # in env_state
#: an object higher than this over its height at the lift is carried; back within a third of it, dropped (m)
CARRIED = 0.03
_PHYSICS = {}


def gripper_frames(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The left and the right gripper's frames at the arm joint positions ``qpos`` [T, 14] (the observation's
    layout), by forward kinematics of the task's model: origins [T, 2, 3] (the midpoint of the two finger
    links) and rotations [T, 2, 3, 3] (the gripper link's; the fingers' opening moves neither)."""
    import mujoco

    from sril_trl.envs import AlohaEnv

    if "physics" not in _PHYSICS:
        physics = AlohaEnv(TASK).physics
        model = physics.model.ptr
        _PHYSICS.update(physics=physics, ids=[
            ([model.body(f"vx300s_{side}/{f}_finger_link").id for f in ("left", "right")],
             model.body(f"vx300s_{side}/gripper_link").id) for side in ("left", "right")])
    physics, ids = _PHYSICS["physics"], _PHYSICS["ids"]
    model, data = physics.model.ptr, physics.data.ptr
    origins, rotations = np.empty((len(qpos), 2, 3)), np.empty((len(qpos), 2, 3, 3))
    for t, q in enumerate(qpos):
        data.qpos[0:6], data.qpos[8:14] = q[0:6], q[7:13]
        mujoco.mj_kinematics(model, data)
        for arm, (fingers, gripper) in enumerate(ids):
            origins[t, arm] = data.xpos[fingers].mean(axis=0)
            rotations[t, arm] = data.xmat[gripper].reshape(3, 3)
    return origins, rotations


def in_grip(position: np.ndarray, quat: np.ndarray, origin: np.ndarray, rotation: np.ndarray):
    """An object's pose in a gripper's frame: (its centre [3] in the frame, its rotation [3, 3] relative to it)."""
    return rotation.T @ (position - origin), rotation.T @ handover_probe._rotation(quat)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation that takes rotation matrix ``a`` to ``b``.

    Examples:
        >>> import numpy as np
        >>> turn = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 degrees about z
        >>> round(angle_deg(np.eye(3), turn), 6), round(angle_deg(turn, turn), 6)
        (90.0, 0.0)
    """
    cos = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def measure(stage: np.ndarray, env_state: np.ndarray, origins: np.ndarray, rotations: np.ndarray) -> dict:
    """One episode's moves in the grips from its per-step ``stage`` [T], ``env_state`` [T, 14] (peg pose, then
    the socket's) and gripper frames (:func:`gripper_frames`; arm 0 the left, which holds the socket).

    Examples:
        >>> import numpy as np
        >>> T = 6
        >>> stage = np.array([0, 1, 2, 2, 3, 4])
        >>> env_state = np.zeros((T, 14)); env_state[:, 3] = env_state[:, 10] = 1.0  # identity quaternions
        >>> env_state[:, 0] = [0, 0, 0, 0.001, 0.004, 0.004]  # the peg slides 4 mm along x in a still grip
        >>> origins, rotations = np.zeros((T, 2, 3)), np.tile(np.eye(3), (T, 2, 1, 1))
        >>> m = measure(stage, env_state, origins, rotations)
        >>> m["furthest_stage"], m["lift"], m["attempt"], round(m["peg_slip_mm"], 3), m["socket_slip_mm"]
        (4, 2, 4, 4.0, 0.0)
        >>> round(m["offset_yz_mm"], 3), m["tilt_deg"], m["dropped"]  # on the socket's axis, not tilted
        (0.0, 0.0, False)
    """
    furthest = int(stage.max())
    out = {"furthest_stage": furthest}
    if furthest < 2:
        return out
    lift = int(np.argmax(stage >= 2))
    if furthest >= 3:
        attempt = int(np.argmax(stage >= 3))
    else:  # closest approach while both are held
        held = np.flatnonzero(stage == 2)
        gaps = np.linalg.norm(env_state[held, PEG] - env_state[held, SOCKET], axis=1)
        attempt = int(held[np.argmin(gaps)])
    rest = env_state[lift, [PEG.start + 2, SOCKET.start + 2]]  # the objects' heights as they leave the table
    heights = env_state[lift:, [PEG.start + 2, SOCKET.start + 2]] - rest
    carried = np.maximum.accumulate(heights, axis=0) > CARRIED
    out.update(lift=lift, attempt=attempt,
               dropped=bool(furthest < 4 and (carried & (heights < CARRIED / 3)).any()))
    gap = env_state[attempt, PEG] - env_state[attempt, SOCKET]
    out["offset_yz_mm"] = float(np.linalg.norm(gap[1:]) * 1000)
    out["tilt_deg"] = angle_deg(handover_probe._rotation(env_state[attempt, PEG_QUAT]),
                                handover_probe._rotation(env_state[attempt, SOCKET_QUAT]))
    for name, (pos, quat, arm) in {"peg": (PEG, PEG_QUAT, 1), "socket": (SOCKET, SOCKET_QUAT, 0)}.items():
        start = in_grip(env_state[lift, pos], env_state[lift, quat], origins[lift, arm], rotations[lift, arm])
        end = in_grip(env_state[attempt, pos], env_state[attempt, quat], origins[attempt, arm],
                      rotations[attempt, arm])
        out[f"{name}_slip_mm"] = float(np.linalg.norm(end[0] - start[0]) * 1000)
        out[f"{name}_turn_deg"] = angle_deg(start[1], end[1])
    return out


def rollout(policy, seed: int, gains, max_steps) -> dict:
    stage, _, td = handover_probe.traced_rollout(policy, TASK, "act_te", seed, gains, max_steps)
    return measure(stage, td["next", "observation", "env_state"].numpy(),
                   *gripper_frames(td["next", "observation", "qpos"].numpy()))


def dataset_episodes(path: Path) -> list[dict]:
    """Every episode of the dataset at ``path``, measured as a rollout is (its ``seed`` is its index)."""
    from sril_trl.data.demos import load_episodes, split_episodes

    out = []
    for i, ep in enumerate(split_episodes(load_episodes(path, verify=True))):
        nxt = ep["next"]
        out.append({"seed": i, **measure(nxt["stage"].reshape(-1).numpy(), nxt["observation", "env_state"].numpy(),
                                         *gripper_frames(nxt["observation", "qpos"].numpy()))})
    return out


MOVES = ("peg_slip_mm", "peg_turn_deg", "socket_slip_mm", "socket_turn_deg", "offset_yz_mm", "tilt_deg")


def table(reports: list[dict]) -> str:
    """One row per probe report: success, lifts and drops, and each move's median over the successful and the
    failed episodes that lifted both objects."""
    lines = ["| checkpoint | servos | episodes | inserted | lifted both | dropped | "
             + " | ".join(f"{m.replace('_mm', ' (mm)').replace('_deg', ' (deg)').replace('_', ' ')}, in / failed"
                          for m in MOVES) + " |",
             "|---|---|---:|---:|---:|---:|" + "---:|" * len(MOVES)]
    for r in reports:
        eps = r["episodes"]
        lifted = [e for e in eps if "lift" in e]

        def median(key, inserted):
            values = [e[key] for e in lifted if (e["furthest_stage"] == 4) == inserted]
            return f"{np.median(values):.1f}" if values else "-"

        name = f"demos: {Path(r['data']).name}" if "data" in r else stack_probe.checkpoint_label(r["run"])
        lines.append(f"| {name} | {r.get('gains') or 'its own'} | {len(eps)} | "
                     f"{sum(e['furthest_stage'] == 4 for e in eps)} | {len(lifted)} | "
                     f"{sum(e.get('dropped', False) for e in eps)} | "
                     + " | ".join(f"{median(m, True)} / {median(m, False)}" for m in MOVES) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from sril_trl.envs.control import parse_gains
    from sril_trl.modules import load_policy

    p = handover_probe.probe_parser(__doc__.splitlines()[0], "a bimanual_insertion checkpoint")
    p.add_argument("--data", type=Path, default=None, help="measure this dataset's episodes instead of rollouts")
    args = p.parse_args(argv)
    code, report = handover_probe.table_or_data("peg_probe", args, table, dataset_episodes)
    if code is not None:
        return code
    if report is None:
        torch.set_num_threads(1)
        policy = load_policy(args.run, task=TASK).eval()
        gains = parse_gains(args.gains) if args.gains else None
        report = {"run": str(args.run), "variant": "act_te", "gains": args.gains, "episodes": [
            {"seed": args.seed + i, **rollout(policy, args.seed + i, gains, args.max_steps)}
            for i in range(args.episodes)]}
    report["furthest_stages"] = dict(sorted(Counter(e["furthest_stage"] for e in report["episodes"]).items()))
    handover_probe.save_report(report, tuple(k for k in ("run", "data", "gains", "furthest_stages") if k in report),
                               args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
