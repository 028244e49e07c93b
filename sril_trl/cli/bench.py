"""``sril bench``: the paper's Table I side by side (record, train ACT and SRIL, evaluate four rows)."""
from __future__ import annotations

import shlex
import sys

from sril_trl.cli.eval import add_offload_arguments, offload_kwargs
from sril_trl.cli.common import comma_list, json_object, positive_int
from sril_trl.cli.train import POLICY_FLAGS, add_policy_arguments, policy_arguments
from sril_trl.modules.config import PolicyConfig, field_default

_ints = comma_list(int, "the list")
_strs = comma_list(str, "the list")

#: BenchConfig's own policy fields (flags with its defaults); the other policy flags (spelled as ``sril train``'s)
#: go into BenchConfig.policy, over --policy's JSON
_CONFIG_FLAGS = ("obs", "chunk_size", "d_model", "cameras", "image_size")
_SHARED_FLAGS = tuple(f for f in POLICY_FLAGS if f not in _CONFIG_FLAGS)


def register(sub) -> None:
    p = sub.add_parser("bench", help="Table I: ACT vs SRIL rows, trained and evaluated in one run")
    p.add_argument("--name", default="bench", help="results go to <root>/<name>")
    p.add_argument("--tasks", type=_strs, default=["transfer_cube"])
    p.add_argument("--variants", type=_strs, default=["act_chunk", "act_te", "sril_no_sil", "sril"])
    p.add_argument("--train-seeds", type=_ints, default=[0])
    p.add_argument("--demos", type=positive_int, default=50, help="recorded demos per task")
    p.add_argument("--episodes", type=positive_int, default=50, help="evaluation episodes per row")
    p.add_argument("--eval-seed", type=int, default=100_000)
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="evaluation episode length (default: the task's; shorter only for smoke runs)")
    p.add_argument("--steps", type=positive_int, default=2000, help="training steps per policy")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--policy", type=json_object, default={},
                   help='JSON make_policy kwargs, e.g. \'{"enc_layers": 2}\' (the policy flags below override it)')
    p.add_argument("--diffusion", type=json_object, default={},
                   help='JSON training overrides for the diffusion rows, e.g. \'{"steps": 18000, "batch_size": 32, '
                        '"policy": {"dec_layers": 4}}\'')
    p.add_argument("--spam", type=json_object, default={}, help='JSON SPAMDownsample kwargs, e.g. \'{"fm": 5}\'')
    p.add_argument("--resimulate", "--spam-resimulate", dest="resimulate", action="store_true",
                   help="train SRIL on the simulator's replays of the accelerated demos, on each --gains setting "
                   "(see sril downsample --resimulate; needed for non-stock servos)")
    p.add_argument("--downsample", type=_strs, default=["spam"],
                   help="demo accelerations of the SRIL checkpoints: spam, spamP (SPAM keeping ~P%% of the steps), "
                   "strideN (e.g. stride2.5), phaseP-C[qQ], gripperP-C[lL], entropy, entropyP-C (default: spam)")
    p.add_argument("--gains", type=_strs, default=["stock"],
                   help="servo settings, each run by every row: stock, high, firm, arm=A;damping=D... or a preset with "
                   "a software command boost, stock;boost=1;boost_clip=0.03;boost_gripper=1 (default: stock)")
    p.add_argument("--sril-gains", type=_strs, default=None,
                   help="servo settings of the SRIL checkpoints (default: all of --gains)")
    p.add_argument("--calibrate", action="store_true",
                   help="the sril row uses COT/MCOD picked on validation seeds (sril calibrate) per checkpoint")
    p.add_argument("--calibrate-episodes", type=int, default=20, help="validation episodes per calibration setting")
    p.add_argument("--offload", type=json_object, default={}, help='JSON SRILOffload kwargs for the sril row')
    add_offload_arguments(p)  # the same flags as sril eval; they override --offload
    p.add_argument("--task-offload", type=json_object, default={},
                   help='JSON per-task SRILOffload kwargs, e.g. \'{"transfer_cube": {"cot": 0.8}}\'')
    p.add_argument("--workers", type=positive_int, default=1,
                   help="local processes sharing the episodes of every evaluation (sril eval --workers)")
    p.add_argument("--train-jobs", type=positive_int, default=1,
                   help="checkpoints trained side by side, each in its own process with --threads threads "
                   "(the same tensors as one after the other; at most one per core)")
    p.add_argument("--root", default="benchmarks/results")
    p.add_argument("--cache", default="runs/bench", help="datasets and checkpoints")
    _add_policy_flags(p)
    p.set_defaults(func=run)


def _add_policy_flags(p) -> None:
    """The policy flags: BenchConfig's own with its defaults (PolicyConfig's), the shared ones unset."""
    defaults = {k: field_default(PolicyConfig, k) for k in _CONFIG_FLAGS}
    defaults["cameras"] = list(defaults["cameras"])  # as the comma-list flag gave it
    add_policy_arguments(p, only=POLICY_FLAGS, defaults=defaults)


def config_from_args(args):
    from sril_trl.evaluation.bench import BenchConfig

    settings = policy_arguments(args)
    shared = {k: v for k, v in settings.items() if k in _SHARED_FLAGS}
    return BenchConfig(
        name=args.name, tasks=args.tasks, variants=args.variants, obs=settings["obs"], train_seeds=args.train_seeds,
        demos=args.demos, episodes=args.episodes, eval_seed=args.eval_seed, max_steps=args.max_steps,
        steps=args.steps,
        batch_size=args.batch_size, lr=args.lr, chunk_size=settings["chunk_size"], d_model=settings["d_model"],
        policy={**args.policy, **shared}, diffusion=args.diffusion, spam=args.spam, resimulate=args.resimulate,
        downsample=args.downsample, gains=[g.replace(";", ",") for g in args.gains],
        sril_gains=None if args.sril_gains is None else [g.replace(";", ",") for g in args.sril_gains],
        calibrate=args.calibrate,
        calibrate_episodes=args.calibrate_episodes, offload={**args.offload, **offload_kwargs(args)},
        task_offload=args.task_offload,
        root=args.root, cache=args.cache, cameras=settings["cameras"], image_size=settings["image_size"],
        workers=args.workers, train_jobs=args.train_jobs,
    )


def run(args) -> int:
    from sril_trl.evaluation.bench import run_bench
    from sril_trl.evaluation.report import bench_table

    summary = run_bench(config_from_args(args), command="sril " + shlex.join(sys.argv[1:]))
    print(bench_table(summary))
    return 0
