"""The inference delay a chunk policy's real forward pass implies on this machine (``delay="measured"``).

Runs one seeded episode of ``TransformedEnv(env, SRILOffload(delay="measured", execution=...))`` with a
policy of the given size, timing every call (``TimedPolicy``): per call ``d = ceil(compute / DT) - 1``.
Untrained weights are enough for a timing-only row (the forward pass costs the same); the arms then
move at random, so the episode's success means nothing. ``--save DIR`` also writes the untrained policy
as a checkpoint, so that ``sril eval --run DIR --delay measured`` (or ``sril latency-sweep --delays
measured``) runs the same forward pass.

Usage::

    .venv/bin/python benchmarks/measured_delay.py [--config paper|cpu-pixels|state] [--preset sril]
        [--variant act_te] [--execution sync|async] [--max-steps 100] [--threads 1] [--save runs/paper_untrained]
        [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics

import torch

from sril_trl.evaluation.rollout import TimedPolicy, make_eval_env
from sril_trl.keys import DT
from sril_trl.modules import PAPER_CONFIG, make_policy, policy_checkpoint, save_checkpoint

CONFIGS = {
    "state": dict(obs="state", chunk_size=100, d_model=256),
    "cpu-pixels": dict(obs="pixels", chunk_size=100, d_model=256, backbone="resnet18", image_size=(120, 160)),
    "paper": dict(PAPER_CONFIG),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=list(CONFIGS), default="paper")
    parser.add_argument("--preset", choices=("sril", "act"), default="sril")
    parser.add_argument("--task", default="transfer_cube")
    parser.add_argument("--variant", choices=("act_chunk", "act_te", "sril"), default="act_te")
    parser.add_argument("--execution", choices=("sync", "async"), default="sync")
    parser.add_argument("--max-steps", type=int, default=100, help="control steps of the episode")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--save", default=None, help="also save the untrained policy as RUN/checkpoint.pt")
    parser.add_argument("--json", default=None, help="write the per-call figures to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = make_policy(args.preset, task=args.task, **CONFIGS[args.config]).eval()
    if args.save:
        save_checkpoint(policy_checkpoint(policy), os.path.join(args.save, "checkpoint.pt"))
    env = make_eval_env(policy, args.task, args.variant, max_steps=args.max_steps, delay="measured",
                        execution=args.execution)
    timed = TimedPolicy(policy)
    timed(env.reset())  # the first call pays one-off costs, as a robot does before it starts
    env.set_seed(args.seed)
    rollout = env.rollout(args.max_steps, timed, break_when_any_done=True)
    env.close()
    compute = rollout.get(("timing", "policy_s")).reshape(-1).tolist()
    delays = rollout["next", "sril", "delay"].reshape(-1).tolist()
    steps = rollout["next", "sril", "steps"].reshape(-1).tolist()
    held = rollout["next", "sril", "held"].reshape(-1).tolist()
    result = {
        "machine": f"{platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} thread(s)"
                   + (", load average %.1f" % os.getloadavg()[0] if hasattr(os, "getloadavg") else ""),
        "config": args.config, "preset": args.preset, "variant": args.variant, "execution": args.execution,
        "params_M": sum(p.numel() for p in policy.parameters()) / 1e6,
        "calls": len(compute), "control_steps": sum(steps), "held_steps": sum(held),
        "compute_ms_median": 1e3 * statistics.median(compute), "compute_ms_max": 1e3 * max(compute),
        "delay_median": statistics.median(delays), "delays": delays, "compute_ms": [1e3 * c for c in compute],
    }
    print(f"Machine: {result['machine']}\n")
    print(f"{args.config} {args.preset} ({result['params_M']:.1f} M parameters), {args.variant} {args.execution}: "
          f"{result['calls']} calls over {result['control_steps']} control steps ({result['held_steps']} held); "
          f"compute median {result['compute_ms_median']:.0f} ms (max {result['compute_ms_max']:.0f}) = d "
          f"{result['delay_median']:g} at DT = {1e3 * DT:.0f} ms; per call d = {delays}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
