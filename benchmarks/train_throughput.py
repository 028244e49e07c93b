"""Training throughput of ``sril train`` against the bare forward + backward of the same model and batch.

Three loops over the same dataset, model and batch size, each for ``--steps`` optimizer steps:

* ``bare``: one fixed batch; loss, ``zero_grad``, ``backward``, gradient clipping and ``AdamW.step`` -- the
  least any training loop of this model can cost.
* ``bare + sampling``: the same with a fresh :class:`~sril_trl.data.chunks.ChunkDataset` batch each step (the
  data path's share).
* ``sril train``: :func:`sril_trl.train.train` itself (validation and checkpoints at their default periods, as
  ``sril bench`` trains): a run of ``1 + steps`` steps minus a run of 1 step, so the set-up both share
  (reading the data, the stats, building the model) drops out and the periodic validation and checkpoints stay.

Each loop is timed twice: wall time, and the process's CPU time (``time.process_time``), which another
process on the machine does not inflate: on a loaded machine compare the CPU-time column (with one thread it
is the wall time an idle machine would give, up to cache effects). The loops run in turn, ``--repeats`` times
each (their order rotated); the table reports each loop's best repeat and the ratio to ``bare``. ``--threads
1,2`` repeats it all for each torch thread count (the wall time of two threads means something only on an
idle machine).

Usage::

    .venv/bin/python benchmarks/train_throughput.py [--data DIR] [--task transfer_cube] [--steps 300]
        [--threads 1,2] [--repeats 3] [--json out.json]

Without ``--data`` it records 10 expert demos of ``--task`` into a temporary folder first.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from sril_trl import keys
from sril_trl.data.chunks import ChunkDataset, load_source, split_episodes
from sril_trl.modules import compute_stats, make_loss, make_policy, total_loss
from sril_trl.modules.normalization import STATE_KEYS, TARGET_KEYS
from sril_trl.train import TrainConfig, train

#: the bench's small ACT configuration (sril bench --chunk-size 50 --d-model 128 --policy ...)
POLICY = dict(obs="state", chunk_size=50, d_model=128, nheads=4, enc_layers=2, ff_dim=256)


def _setup(data: str, preset: str, batch_size: int):
    flat, _, _ = load_source(data)
    train_idx, _ = split_episodes(flat, 1, 0)
    stat_keys = [k for k in (*TARGET_KEYS, *STATE_KEYS) if flat.get(k, None) is not None]
    stats = compute_stats(flat.select(*stat_keys)[train_idx].to_tensordict())
    torch.manual_seed(0)
    policy = make_policy(preset, **POLICY, stats=stats).train()
    targets = [keys.ACTION_KEY, keys.ACTION_QVEL] if preset == "sril" else [keys.ACTION_KEY]
    dataset = ChunkDataset(flat, train_idx, chunk_size=POLICY["chunk_size"], target_keys=targets,
                           obs_keys=policy.in_keys)
    return policy, dataset


class _Clock:
    """Wall and CPU seconds since it started."""

    def __init__(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def elapsed(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall, time.process_time() - self.cpu


def _bare(policy, dataset, steps: int, batch_size: int, sample: bool) -> tuple[float, float]:
    """(wall, CPU) seconds of the bare optimizer loop (``sample``: a new batch every step)."""
    loss_module = make_loss(policy)
    optim = torch.optim.AdamW(policy.parameters(), lr=3e-4, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(1)
    batch = dataset.sample(batch_size, gen)
    clock = _Clock()
    for _ in range(steps):
        if sample:
            batch = dataset.sample(batch_size, gen)
        loss = total_loss(loss_module(batch))
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        optim.step()
    return clock.elapsed()


def _train_run(data: str, preset: str, steps: int, batch_size: int, threads: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(data=data, preset=preset, out=out, steps=steps, batch_size=batch_size, lr=3e-4,
                          chunk_size=POLICY["chunk_size"], d_model=POLICY["d_model"],
                          policy={k: POLICY[k] for k in ("nheads", "enc_layers", "ff_dim")},
                          progress=False, threads=threads)
        clock = _Clock()
        train(cfg)
        return clock.elapsed()


def _train_loop(data: str, preset: str, steps: int, batch_size: int, threads: int) -> tuple[float, float]:
    """(wall, CPU) seconds of ``steps`` steps of :func:`train`, its set-up subtracted."""
    full = _train_run(data, preset, 1 + steps, batch_size, threads)
    setup = _train_run(data, preset, 1, batch_size, threads)
    return full[0] - setup[0], full[1] - setup[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="a dataset folder (default: record 10 demos of --task)")
    parser.add_argument("--task", default="transfer_cube")
    parser.add_argument("--preset", default="act", choices=("act", "sril"))
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    tmp = None
    if args.data is None:
        from sril_trl.data import record_demos

        tmp = tempfile.TemporaryDirectory()
        args.data = str(Path(tmp.name) / args.task)
        record_demos(args.task, 10, args.data, seed=0, progress=False)
    results = {"machine": f"{platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}, load "
                          f"average {os.getloadavg()[0]:.1f} at the start",
               "preset": args.preset, "policy": POLICY, "batch_size": args.batch_size, "steps": args.steps,
               "rows": []}
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        best = {"bare": [0.0, 0.0], "bare + sampling": [0.0, 0.0], "sril train": [0.0, 0.0]}
        for r in range(args.repeats):
            order = list(best)[r % 3:] + list(best)[: r % 3]
            for name in order:
                if name == "sril train":
                    seconds = _train_loop(args.data, args.preset, args.steps, args.batch_size, threads)
                else:
                    policy, dataset = _setup(args.data, args.preset, args.batch_size)
                    seconds = _bare(policy, dataset, args.steps, args.batch_size, sample=name != "bare")
                rates = [args.steps * args.batch_size / s for s in seconds]
                best[name] = [max(b, x) for b, x in zip(best[name], rates)]
        for name, (wall, cpu) in best.items():
            results["rows"].append({"threads": threads, "loop": name, "samples_per_s": wall,
                                    "samples_per_cpu_s": cpu, "of_bare": wall / best["bare"][0],
                                    "of_bare_cpu": cpu / best["bare"][1]})
    print(f"{results['machine']}; {args.preset} {POLICY}, batch {args.batch_size}, {args.steps} steps, best of "
          f"{args.repeats}\n")
    print("| threads | loop | samples/s (wall) | of bare | samples per CPU-s | of bare |\n|---|---|---|---|---|---|")
    for row in results["rows"]:
        print(f"| {row['threads']} | {row['loop']} | {row['samples_per_s']:.0f} | {row['of_bare']:.0%} | "
              f"{row['samples_per_cpu_s']:.0f} | {row['of_bare_cpu']:.0%} |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
