"""``sril demo``: the README's main command, a small Table I on transfer cube in minutes on a CPU.

Records a few scripted transfer-cube demos, trains a small state-obs ACT on the raw demos and evaluates it
on the stock and on the stiff (``high``) servos, trains SRIL on the best fast-execution configuration of
the README's benchmark (ACT's network on every 3rd target, re-simulated on the ``high`` servos, executed
with SRIL's ensemble and offloading) and prints the side-by-side table. ``--net sril`` trains the paper's
pattern-augmented network instead; ``--paper-spam`` runs the paper's recipe (the pattern-augmented network
on the SPAM-downsampled recordings, stock servos). It is ``sril bench`` with small settings; everything is
cached under ``--out``, so a second run only prints. On two cores it trains the two checkpoints side by side
and shares each evaluation's episodes between two processes (``--jobs``; the same numbers as one process).
"""
from __future__ import annotations

import shlex
import sys

from sril_trl.cli.common import positive_int
from sril_trl.cli.train import add_policy_arguments, policy_arguments

#: small settings that train in a few minutes each on 2 CPU cores (the benchmark's CPU config)
DEMO_POLICY = {"nheads": 4, "enc_layers": 2, "ff_dim": 256}
#: the demo's K and transformer width
DEMO_SIZES = {"chunk_size": 50, "d_model": 128}
#: the policy flags of ``sril demo`` (spelled as ``sril train``'s), with the demo's defaults
DEMO_FLAGS = ("chunk_size", "d_model", "nheads", "enc_layers", "dec_layers", "ff_dim", "dropout")


def register(sub) -> None:
    p = sub.add_parser("demo", help="record, train small ACT and SRIL policies, print the Table I rows")
    p.add_argument("--out", default="runs/demo", help="cache and results folder")
    p.add_argument("--task", default="transfer_cube", help="task")
    p.add_argument("--demos", type=positive_int, default=30, help="recorded demos")
    p.add_argument("--steps", type=positive_int, default=3000, help="training steps per policy")
    p.add_argument("--downsample", default="stride3", help="SRIL's demo acceleration")
    p.add_argument("--sril-gains", default="high", help="SRIL's servos")
    p.add_argument("--paper-spam", action="store_true",
                   help="the paper's recipe: SRIL on the SPAM-downsampled recordings (stock servos, no "
                   "re-simulation)")
    p.add_argument("--net", choices=("act", "sril"), default=None,
                   help="network of the SRIL rows: act (ACT's, the default) or sril (the paper's pattern-augmented "
                   "one, the default with --paper-spam)")
    p.add_argument("--episodes", type=positive_int, default=10, help="evaluation episodes per row")
    p.add_argument("--jobs", type=positive_int, default=None,
                   help="processes: checkpoints trained side by side and evaluation workers (default: 2, or 1 "
                   "on a one-core machine)")
    add_policy_arguments(p, only=DEMO_FLAGS, defaults={**DEMO_SIZES, **DEMO_POLICY})
    p.set_defaults(func=run)


def run(args) -> int:
    from sril_trl import launcher
    from sril_trl.evaluation.bench import BenchConfig, run_bench
    from sril_trl.evaluation.report import bench_table

    jobs = args.jobs or min(2, launcher.available_processes())

    if args.paper_spam:
        fast = dict(downsample=["spam"], gains=["stock"], resimulate=False)
    else:
        gains = ["stock"] + ([args.sril_gains] if args.sril_gains != "stock" else [])
        fast = dict(downsample=[args.downsample], gains=gains, sril_gains=[args.sril_gains], resimulate=True)
    policy = policy_arguments(args, only=DEMO_FLAGS)
    sizes = {k: policy.pop(k) for k in DEMO_SIZES}
    net = args.net or ("sril" if args.paper_spam else "act")
    srils = ["sril_act_no_sil", "sril_act"] if net == "act" else ["sril_no_sil", "sril"]
    cfg = BenchConfig(
        name="demo", tasks=[args.task], demos=args.demos, episodes=args.episodes, steps=args.steps, **fast,
        variants=["act_chunk", "act_te", *srils],
        batch_size=16, lr=3e-4, **sizes, policy=policy,
        root=args.out, cache=args.out, train_jobs=jobs, workers=jobs,
    )
    summary = run_bench(cfg, command="sril " + shlex.join(sys.argv[1:]))
    print(bench_table(summary))
    print(f"results: {cfg.out}/summary.json, {cfg.out}/table.md")
    return 0
