"""How far the joints trail the last command: in recorded demos, in accelerated demos, and in policy rollouts.

A policy trained on accelerated demos sees, at every training step, the joint positions the demonstrator's
servos reached while following the *slow* demo: with stride N the previous kept target was commanded N
steps earlier, so the joints have nearly caught up with it. Executed one kept target per control step,
the robot moves N times faster and its joints trail the last command further; how much further depends on
the servos. This script measures that gap (mean over the 12 arm joints of |last command - position|, in
degrees, per step) so the train/test shift of the recorded-data path can be read off:

    python benchmarks/observation_lag.py --data runs/bench/recorded/data/transfer_cube \
        runs/bench/recorded/data/transfer_cube_stride3_stock runs/bench/fast_actnet/data/transfer_cube_stride3_high_sim \
        --run runs/bench/recorded/runs/transfer_cube/act_stride3_stock_s0 --gains stock,high --episodes 5

Rollouts execute the checkpoint with ``act_te`` (one call per step, so every step's observation is seen) on
validation seeds (200000..).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

ARM = [i for i in range(14) if i not in (6, 13)]  # the grippers are normalised, not angles


def lag_stats(qpos: torch.Tensor, last: torch.Tensor, moving: torch.Tensor | None = None) -> dict:
    """Mean / 90th percentile over steps of the mean |last - qpos| over the arm joints, in degrees; only the
    steps where the command moved (``moving``) when given (a held arm has no lag to speak of)."""
    gap = (last[:, ARM] - qpos[:, ARM]).abs().mean(-1) * 180 / math.pi
    if moving is not None:
        gap = gap[moving]
    return {"steps": int(gap.numel()), "mean_deg": float(gap.mean()), "p90_deg": float(gap.quantile(0.9))}


def _moving(last: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    prev = torch.roll(last, 1, 0)
    same_episode = torch.roll(episode, 1, 0) == episode
    return same_episode & ((last[:, ARM] - prev[:, ARM]).abs().amax(-1) > 1e-6)


def dataset_lag(path: Path) -> dict:
    from sril_trl.data import load_demos, load_meta
    from sril_trl.envs import ServoGains

    data = load_demos(path)[:]
    meta = load_meta(path)
    qpos, last = data["observation", "qpos"].double(), data["observation", "last_action"].double()
    obs = meta.get("observations") or {  # datasets from before meta.json said it
        "source": "resimulated" if "resimulated" in meta.get("downsample", {}) else "recorded",
        "servos": ServoGains.resolve(meta.get("gains")).name}
    kept = meta.get("downsample", {}).get("kept_ratio")
    return {"what": f"{path.name} ({obs['source']} on {obs['servos']}"
                    + (f", keeps {100 * kept:.0f}% of the steps)" if kept else ")"),
            **lag_stats(qpos, last, _moving(last, data["episode"].reshape(-1)))}


def rollout_lag(run: Path, gains: str, episodes: int, seed: int = 200_000) -> dict:
    from torchrl.envs import TransformedEnv

    from sril_trl.envs import make_env
    from sril_trl.evaluation.rollout import TimedPolicy
    from sril_trl.modules import load_policy
    from sril_trl.transforms import SRILOffload

    policy = load_policy(run)
    env = TransformedEnv(make_env(policy.task, obs="state", gains=gains), SRILOffload.from_policy(policy, mode="act_te"))
    qpos, last, episode = [], [], []
    with torch.no_grad():
        for i in range(episodes):
            env.set_seed(seed + i)
            td = env.rollout(env.base_env.max_steps, TimedPolicy(policy), break_when_any_done=True)
            qpos.append(td["observation", "qpos"].double())
            last.append(td["observation", "last_action"].double())
            episode.append(torch.full((td.shape[0],), i))
    qpos, last, episode = torch.cat(qpos), torch.cat(last), torch.cat(episode)
    return {"what": f"rollout of {policy.task} {run.name} on {gains} servos ({episodes} episodes)",
            **lag_stats(qpos, last, _moving(last, episode))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="*", type=Path, default=[], help="dataset folders")
    parser.add_argument("--run", nargs="*", type=Path, default=[], help="checkpoints to roll out")
    parser.add_argument("--gains", default="stock", help="comma-separated servo settings for the rollouts")
    parser.add_argument("--episodes", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = [dataset_lag(p) for p in args.data]
    rows += [rollout_lag(r, g, args.episodes) for r in args.run for g in args.gains.split(",")]
    print("| what | moving steps | mean lag (deg) | 90th percentile (deg) |")
    print("|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['what']} | {r['steps']} | {r['mean_deg']:.2f} | {r['p90_deg']:.2f} |")


if __name__ == "__main__":
    main()
