"""How the reverse-chain sampler changes one trained Diffusion Policy checkpoint, as a Markdown table.

For each sampler setting (``SAMPLER:STEPS``, e.g. ``ddpm:10``), on the same checkpoint:

- chunk L1: mean absolute error (rad / gripper units) between the sampled chunk and the demonstrated
  chunk, over ``--states`` random dataset steps (padded chunk steps excluded), and over the first
  10 chunk steps only; the sampling noise is seeded, so the figures repeat;
- latency: mean seconds per batch-1 policy call on the first 20 of those states;
- success: closed-loop rollouts with open-loop chunks (``act_chunk``, the paper's execution of
  Diffusion Policy) on ``--episodes`` seeded episodes (seeds 100000..).

Usage::

    .venv/bin/python benchmarks/diffusion_samplers.py --run runs/dp_tc --data data/transfer_cube_50 \\
        --samplers ddim:10,ddim:100,ddpm:10,ddpm:100 --episodes 20 [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch

from sril_trl import keys
from sril_trl.data import load_episodes
from sril_trl.evaluation import evaluate
from sril_trl.modules import load_policy
from sril_trl.train import ChunkDataset


def chunk_errors(policy, data, states: int, seed: int = 0) -> tuple[float, float, float]:
    """(L1 over the chunk, L1 over its first 10 steps, seconds per batch-1 call)."""
    dataset = ChunkDataset(data, torch.arange(data.shape[0]), chunk_size=policy.chunk_size,
                           target_keys=[keys.ACTION_KEY], obs_keys=list(policy.in_keys))
    index = torch.randint(data.shape[0], (states,), generator=torch.Generator().manual_seed(seed))
    batch = dataset.get(index)
    valid = ~batch[keys.ACTION_IS_PAD_KEY]
    policy.set_seed(seed)
    with torch.no_grad():
        pred = policy(batch.clone())[keys.ACTION_CHUNK_KEY]
        err = (pred - batch[keys.ACTION_CHUNK_KEY]).abs()
        first = batch[:20].clone()
        start = time.perf_counter()
        for i in range(first.shape[0]):
            policy(first[i : i + 1].clone())
        latency = (time.perf_counter() - start) / first.shape[0]
    return err[valid].mean().item(), err[:, :10][valid[:, :10]].mean().item(), latency


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="diffusion run directory or checkpoint")
    parser.add_argument("--data", required=True, help="the dataset it was trained on (sril record)")
    parser.add_argument("--samplers", default="ddim:10,ddim:100,ddpm:10,ddpm:100")
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--task", default=None, help="default: the checkpoint's")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    policy = load_policy(args.run)
    if not hasattr(policy, "set_sampler"):
        raise SystemExit(f"{args.run} is a {policy.config['preset']!r} policy, not a diffusion one")
    data = load_episodes(args.data)
    task = args.task or policy.task
    if task is None:
        raise SystemExit(f"{args.run} records no task: pass --task")
    rows = []
    for spec in args.samplers.split(","):
        sampler, steps = spec.split(":")
        policy.set_sampler(sampler, int(steps))
        l1, l1_first, latency = chunk_errors(policy, data, args.states)
        row = dict(sampler=sampler, steps=int(steps), chunk_l1=l1, chunk_l1_first10=l1_first, latency_s=latency)
        if args.episodes:
            summary = evaluate(policy, task, "act_chunk", episodes=args.episodes, progress=False)["summary"]
            row.update(success_rate=summary["success_rate"], stage_rates=summary["stage_rates"])
        rows.append(row)

    machine = f"{platform.machine()} {platform.system()}, {os.cpu_count()} cores, torch {torch.__version__}"
    print(f"checkpoint {args.run} ({task}), {args.states} dataset states, {args.episodes} episodes; {machine}\n")
    stages = list(rows[0].get("stage_rates", {}))
    print("| " + " | ".join(["sampler", "steps", "chunk L1", "L1 first 10", "ms / call", *stages]) + " |")
    print("|---|" + "---:|" * (4 + len(stages)))
    for r in rows:
        cells = [r["sampler"], r["steps"], f"{r['chunk_l1']:.4f}", f"{r['chunk_l1_first10']:.4f}",
                 f"{1000 * r['latency_s']:.1f}", *(f"{100 * r['stage_rates'][s]:.0f}%" for s in stages)]
        print("| " + " | ".join(str(c) for c in cells) + " |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"run": args.run, "data": args.data, "machine": machine, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
