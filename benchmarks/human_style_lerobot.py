"""How much SPAM and a fixed stride keep of human-style (slow, pausing, jittery) LeRobot demonstrations.

Human teleoperation (the ALOHA ``*_human`` LeRobot sets) is slower than the scripted expert, pauses, and
jitters. This script makes such demos from scripted ones, per episode:

- time-stretch by a factor drawn in [1.5, 2] (linear interpolation of qpos and action targets);
- 1 to 3 pauses of 0.3-1 s at random places (the operator holds still);
- gaussian jitter (``--jitter`` rad, 0.005) on the joint targets; the state follows the jittered target
  one step later (as the servos do);

writes them as a plain LeRobotDataset v3.0 folder (``observation.state``, ``action``: what a LeRobot ALOHA
set holds, so no ``eeft`` and no velocities), imports it back (qvel derived at 50 Hz, eeft zero-filled),
and prints the kept fraction of SPAM (paper defaults: one profile averaged over the demos; and with
``mode="episode"``, one profile per demo), stride 3 and, with ``--proxy ACT_RUN``, entropy-guided
acceleration for: the scripted demos as recorded, the same demos through a plain LeRobot folder (eeft
missing), and the human-style ones; then replays the accelerated human-style demos open loop on each
``--gains`` setting from their object poses (success and steps to success). No policy is trained; the
state proxy gets the object poses of the scripted source demos (a LeRobot ALOHA set has none).

Usage::

    .venv/bin/python benchmarks/human_style_lerobot.py --episodes 5 [--data DATASET] [--proxy ACT_RUN] \
        [--gains stock,high] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from sril_trl import keys
from sril_trl.data import export_lerobot, load_episodes, load_meta, read_lerobot, record_demos, split_episodes
from sril_trl.data.accelerate import make_accelerator
from sril_trl.envs.experts import replay_joint_trajectory

TASK = ["transfer_cube"]


def humanize(data: TensorDict, rng: np.random.Generator, jitter: float) -> tuple[TensorDict, dict]:
    """Slowed, pausing, jittered copies of the episodes (qpos, action, episode, step only)."""
    out, stretches, pauses = [], [], []
    for i, ep in enumerate(split_episodes(data)):
        qpos, action = ep[keys.QPOS].double().numpy(), ep["action"].double().numpy()
        n = len(qpos)
        stretch = rng.uniform(1.5, 2.0)
        u = np.arange(0.0, n - 1 + 1e-9, 1.0 / stretch)  # source step index of each new step
        held = []
        for _ in range(rng.integers(1, 4)):
            at = int(rng.uniform(0.1, 0.9) * len(u))
            frames = int(round(rng.uniform(0.3, 1.0) / keys.DT))
            u = np.concatenate([u[:at], np.full(frames, u[at]), u[at:]])
            held.append(frames * keys.DT)
        src = np.arange(n)
        q = np.stack([np.interp(u, src, qpos[:, j]) for j in range(qpos.shape[1])], 1)
        a = np.stack([np.interp(u, src, action[:, j]) for j in range(action.shape[1])], 1)
        env = ep[keys.ENV_STATE].double().numpy()  # object poses: kept for the proxy and the replays only
        e = np.stack([np.interp(u, src, env[:, j]) for j in range(env.shape[1])], 1)
        noise = rng.normal(0.0, jitter, a.shape)
        a = a + noise
        q[1:] += noise[:-1]  # the servos follow the jittered target a step later
        m = len(u)
        out.append(TensorDict({
            "observation": {"qpos": torch.from_numpy(q).float(), "env_state": torch.from_numpy(e).float()},
            "action": torch.from_numpy(a).float(),
            keys.EPISODE: torch.full((m,), i, dtype=torch.int64),
            "step": torch.arange(m),
        }, batch_size=[m]))
        stretches.append(stretch)
        pauses.append(held)
    return torch.cat(out, 0), {"stretch": stretches, "pauses_s": pauses}


def methods(proxy) -> list:
    out = [("spam", make_accelerator("spam")), ("spam_episode", make_accelerator("spam", spam={"mode": "episode"})),
           ("stride3", make_accelerator("stride3"))]
    if proxy is not None:
        out.append(("entropy", make_accelerator("entropy", proxy=proxy)))
    return out


def kept(data, proxy) -> dict:
    row = {}
    for name, method in methods(proxy):
        method.fit(data)
        row[name] = method.summary(data)["kept_ratio"]
    return row


def replays(data, poses, proxy, gains) -> dict:
    """Open-loop replays of each method's kept targets (the original too) from the demos' object poses:
    {method: (successes, episodes, mean steps to success)}."""
    out = {}
    for name, method in [("original", make_accelerator("stride1"))] + methods(proxy):
        method.fit(data)
        wins, steps = 0, []
        for ep, pose in zip(split_episodes(data), poses):
            targets = ep["action"][method.indices(ep)].double().numpy()
            stage = replay_joint_trajectory(TASK[0], targets, pose, gains=gains)["next", "stage"].reshape(-1)
            hit = (stage >= 4).nonzero()
            if len(hit):
                wins += 1
                steps.append(int(hit[0]) + 1)
        out[name] = (wins, len(poses), float(np.mean(steps)) if steps else None)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--task", default="transfer_cube")
    parser.add_argument("--data", type=Path, default=None, help="scripted demos to start from (default: record)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jitter", type=float, default=0.005, help="target jitter std (rad; gripper units)")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--proxy", type=Path, default=None,
                        help="an ACT run of the task (state obs) for the entropy-guided rows; the human-style demos "
                        "get the object poses of their scripted source (LeRobot ALOHA data has none)")
    parser.add_argument("--gains", default="stock,high", help="servo settings of the replays")
    args = parser.parse_args()
    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="human_style_"))
    t0 = time.time()
    if args.data is None:
        args.data = work / "scripted"
        record_demos(args.task, args.episodes, args.data, seed=args.seed, progress=False)
    scripted = load_episodes(args.data)[:]
    task = load_meta(args.data)["task"]
    TASK[0] = task
    ids = scripted[keys.EPISODE].unique()[: args.episodes]
    scripted = scripted[torch.isin(scripted[keys.EPISODE], ids)]
    human, how = humanize(scripted, np.random.default_rng(args.seed), args.jitter)
    export_lerobot(scripted, work / "scripted_lerobot", task=task, extras=False)
    export_lerobot(human, work / "human_lerobot", task=task, extras=False)
    plain, _ = read_lerobot(work / "scripted_lerobot", task=task)
    human_back, meta = read_lerobot(work / "human_lerobot", task=task)
    assert torch.equal(human_back[keys.QPOS], human[keys.QPOS]) and torch.equal(human_back["action"], human["action"])
    if args.proxy is not None:  # the state proxy needs object poses: those of the scripted source
        human_back[keys.ENV_STATE] = human[keys.ENV_STATE]
        plain[keys.ENV_STATE] = scripted[keys.ENV_STATE]
    poses = [ep[keys.ENV_STATE][0].double().numpy() for ep in split_episodes(scripted)]

    rows = []
    for name, data in (("scripted (recorded: measured qvel, eeft)", scripted),
                       ("scripted via plain LeRobot (qvel derived, eeft 0)", plain),
                       ("human-style via plain LeRobot (qvel derived, eeft 0)", human_back)):
        lengths = torch.unique_consecutive(data[keys.EPISODE], return_counts=True)[1].double()
        rows.append({"dataset": name, "episodes": len(lengths), "steps": int(data.shape[0]),
                     "mean_s": float(lengths.mean()) * keys.DT, **kept(data, args.proxy)})
    print(f"{len(ids)} {task} demos, stretch x{min(how['stretch']):.2f}-{max(how['stretch']):.2f}, "
          f"{sum(len(p) for p in how['pauses_s'])} pauses of {min(min(p) for p in how['pauses_s']):.2f}-"
          f"{max(max(p) for p in how['pauses_s']):.2f} s, jitter {args.jitter} rad; derived on import: "
          f"{', '.join(meta['derived'])}  ({time.time() - t0:.0f} s)\n")
    names = [n for n, _ in methods(args.proxy)]
    print("| dataset | episodes | steps | mean length (s) | " + " | ".join(f"{n} kept" for n in names) + " |")
    print("|---|---:|---:|---:|" + "---:|" * len(names))
    for r in rows:
        print(f"| {r['dataset']} | {r['episodes']} | {r['steps']} | {r['mean_s']:.1f} | "
              + " | ".join(f"{100 * r[n]:.1f}%" for n in names) + " |")
    print("\nOpen-loop replays of the human-style demos (kept targets one per 50 Hz step, from their object "
          "poses): successes, mean steps to success\n")
    gains_list = args.gains.split(",")
    results = {g: replays(human_back, poses, args.proxy, g) for g in gains_list}
    print("| demo | " + " | ".join(f"{g} servos" for g in gains_list) + " |")
    print("|---|" + "---:|" * len(gains_list))
    for name in ["original"] + names:
        cells = []
        for g in gains_list:
            w, n, st = results[g][name]
            cells.append(f"{w}/{n}" + (f" @{st:.0f} ({st * keys.DT:.1f} s)" if st else ""))
        print(f"| {name} | " + " | ".join(cells) + " |")
    spam_h, spam_p = rows[2]["spam"] * rows[2]["steps"], rows[1]["spam"] * rows[1]["steps"]
    print(f"\nSPAM keeps {spam_h:.0f} human-style steps vs {spam_p:.0f} of the scripted demos "
          f"(x{spam_h / spam_p:.2f}) for {rows[2]['steps'] / rows[1]['steps']:.2f}x the steps")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "humanize": how, "jitter": args.jitter,
                                         "seed": args.seed, "replays": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
