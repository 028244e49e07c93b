"""Can the robot execute SPAM-downsampled demonstrations? Replay them open loop and count successes.

For each of the first N demos of a dataset, the kept joint targets are sent one per control step
(50 Hz) from the demo's initial object poses; the table gives the success rate and the steps to
success against the original demos, for several target rates fm.

    python benchmarks/spam_replay.py --data data/transfer_cube_50 --episodes 20 --fm 10,5,2.5
"""
from __future__ import annotations

import argparse

import torch

from sril_trl.data import load_episodes, load_meta, split_episodes
from sril_trl.envs.experts import replay_joint_trajectory
from sril_trl.transforms import SPAMDownsample


def replay(task: str, episode) -> tuple[bool, int]:
    poses = episode["observation", "env_state"][0].double().numpy()
    rollout = replay_joint_trajectory(task, episode["action"].double().numpy(), poses)
    stage = rollout["next", "stage"].reshape(-1)
    hit = (stage >= 4).nonzero()
    return (True, int(hit[0]) + 1) if len(hit) else (False, -1)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--fm", default="10,5,2.5")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    task = load_meta(args.data)["task"]
    data = load_episodes(args.data).to_tensordict()
    episodes = split_episodes(data)[: args.episodes]
    print(f"| {task} | kept steps | replay success | steps to success |")
    print("|---|---:|---:|---:|")
    rows = [("original (50 Hz)", None)] + [(f"SPAM fm={fm}", float(fm)) for fm in args.fm.split(",")]
    for name, fm in rows:
        eps = episodes if fm is None else [SPAMDownsample(fm=fm).fit(data).downsample(e) for e in episodes]
        results = [replay(task, e) for e in eps]
        wins = [s for ok, s in results if ok]
        kept = sum(e.shape[0] for e in eps) / sum(e.shape[0] for e in episodes)
        steps = f"{sum(wins) / len(wins):.0f}" if wins else "-"
        print(f"| {name} | {100 * kept:.0f}% | {len(wins)}/{len(results)} | {steps} |")


if __name__ == "__main__":
    main()
