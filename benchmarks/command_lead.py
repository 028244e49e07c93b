"""Does a command lead close the recorded-data gap on the stock servos? (issue 27, item 4)

Policies trained on stride-N demos recorded on the stock servos see, when rolled out 3x faster on the same
servos, joint states that trail their commands 1.4-2x further than in training
(``benchmarks/observation_lag.py``). :class:`~sril_trl.transforms.lead.CommandLead` sends each executed
command ``gain`` steps ahead along its last step (velocity feed-forward from the commands). This script
evaluates checkpoints under each gain, on validation seeds only (200000..), with the ``sril`` execution and
each checkpoint's calibrated COT/MCOD for those servos (``sril calibrate``; none: the defaults).

Usage::

    .venv/bin/python benchmarks/command_lead.py --task bimanual_insertion \\
        --run runs/bench/recorded/runs/bimanual_insertion/act_stride3_stock_s0,... \\
        --gains stock --leads 0,0.5,1,2 --episodes 20 [--arms-only] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform

import mujoco
import torch

from sril_trl.envs import ServoGains
from sril_trl.evaluation.calibrate import with_calibration
from sril_trl.evaluation.metrics import wilson_interval
from sril_trl.evaluation.rollout import TimedPolicy, make_eval_env, run_episode
from sril_trl.keys import DT
from sril_trl.modules import load_policy
from sril_trl.transforms.lead import CommandLead
from sril_trl.transforms.settle import ARM_DIMS



def evaluate_with(run: str, task: str, gains, transform, episodes: int, seed: int,
                  calibration_gains=None) -> dict:
    """Validation episodes of a checkpoint's ``sril`` execution (its calibrated COT/MCOD on
    ``calibration_gains``, default ``gains``) with ``transform`` (``None``: none) under the offload (nearer the
    base env, so it sees every executed command). Steps count every control step the robot ran (a
    transform's own held steps, ``("settle", "held")``, included)."""
    policy = load_policy(run, task=task).eval()
    offload = with_calibration({}, run, task, gains if calibration_gains is None else calibration_gains)
    env = make_eval_env(policy, task, "sril", gains=gains, **offload)
    if transform is not None:
        env.insert_transform(0, transform)
    timed = TimedPolicy(policy)
    results, held, unstable = [], [], 0
    for i in range(episodes):
        result, rollout = run_episode(env, timed, seed + i)
        results.append(result)
        # MuJoCo resets a state whose accelerations blew up, with a warning counted until the next reset
        unstable += int(env.base_env.physics.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0)
        extra = rollout.get(("next", "settle", "held"), None) if rollout is not None else None
        held.append(int(extra.reshape(-1)[-1]) if extra is not None else 0)
    env.close()
    wins = [(r, h) for r, h in zip(results, held) if r.success]
    return {"run": run, "gains": ServoGains.resolve(gains).to_dict(), "episodes": episodes,
            "successes": len(wins), "faults": sum(bool(r.fault) for r in results),
            "unstable": unstable,
            "max_stage_mean": sum(r.max_stage for r in results) / episodes,
            "steps_mean": sum(r.control_steps + h for r, h in wins) / len(wins) if wins else None,
            "held_mean": sum(h for _, h in wins) / len(wins) if wins else None,
            "calls_mean": sum(r.policy_calls for r, _ in wins) / len(wins) if wins else None,
            "offload": offload}


def pooled(group: list[dict], *fields: str) -> tuple:
    """Rows of checkpoints pooled: (successes, episodes, 95% CI low, high), then each of ``fields`` (a per-row mean
    over its successes, such as ``"steps_mean"``) averaged over all the successes (None where none)."""
    wins, n = sum(r["successes"] for r in group), sum(r["episodes"] for r in group)
    means = [sum(r[f] * r["successes"] for r in group if r["successes"]) / wins if wins else None for f in fields]
    return (wins, n, *wilson_interval(wins, n), *means)


def evaluate_lead(run: str, task: str, gains: str, lead: float, episodes: int, seed: int,
                  arms_only: bool) -> dict:
    transform = CommandLead(lead, dims=ARM_DIMS if arms_only else None)
    return {**evaluate_with(run, task, gains, transform, episodes, seed), "lead": lead, "arms_only": arms_only}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--run", required=True, help="comma-separated checkpoint folders")
    parser.add_argument("--gains", default="stock")
    parser.add_argument("--leads", default="0,0.5,1,2")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=200_000, help="validation seeds by default")
    parser.add_argument("--arms-only", action="store_true", help="no lead on the grippers")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for lead in (float(x) for x in args.leads.split(",")):
        for run in args.run.split(","):
            rows.append(evaluate_lead(run, args.task, args.gains, lead, args.episodes, args.seed, args.arms_only))
    print(f"{platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}; {args.task} on {args.gains} "
          f"servos, seeds {args.seed}.. ({args.episodes} per checkpoint), sril execution, calibrated COT\n")
    print("| lead (steps) | success | 95% CI | per checkpoint | steps | robot time |\n|---:|---:|---:|---|---:|---:|")
    for lead in sorted({r["lead"] for r in rows}):
        group = [r for r in rows if r["lead"] == lead]
        wins, n = sum(r["successes"] for r in group), sum(r["episodes"] for r in group)
        lo, hi = wilson_interval(wins, n)
        steps = [r["steps_mean"] for r in group if r["steps_mean"] is not None]
        mean_steps = sum(steps) / len(steps) if steps else float("nan")
        print(f"| {lead:g} | {wins / n:.0%} | {lo:.0%}-{hi:.0%} | "
              f"{'/'.join(str(r['successes']) for r in group)} | {mean_steps:.0f} | {mean_steps * DT:.2f} s |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": platform.platform(), "task": args.task, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
