"""``sril latency-sweep``: success and time against inference delay, sync and async (Real-Time Chunking's sweep)."""
from __future__ import annotations

import shlex
import sys

from sril_trl.cli.eval import add_offload_arguments, offload_kwargs
from sril_trl.cli.common import comma_list, delay_type, json_object, positive_int

_strs = comma_list(str, "the list")


def _delays(text: str) -> list:
    """``--delays``: comma-separated ints >= 0 or ``measured``."""
    import argparse

    values = [v.strip() for v in text.split(",") if v.strip()]
    try:
        return [delay_type(v) for v in values]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"--delays must be comma-separated ints >= 0 or 'measured', got {text!r}") from None


def register(sub) -> None:
    p = sub.add_parser("latency-sweep", help="success, stages, steps, calls and loop time against inference delay d "
                       "for act_chunk, act_te and sril, sync and async")
    p.add_argument("--task", required=True, help="task of the checkpoints")
    p.add_argument("--act-run", type=_strs, default=[],
                   help="ACT checkpoints (run dirs or .pt files), comma-separated, one per training seed (default: none)")
    p.add_argument("--sril-run", type=_strs, default=[], help="SRIL checkpoints, comma-separated, one per training seed (default: none)")
    p.add_argument("--diffusion-run", type=_strs, default=[], help="Diffusion Policy checkpoints (diffusion* variants) (default: none)")
    p.add_argument("--variants", type=_strs, default=["act_chunk", "act_te", "sril"],
                   help="executors (bench rows: act_chunk, act_te, sril_no_sil, sril, diffusion, diffusion_te, "
                   "diffusion_sril); those without a checkpoint are skipped (default: act_chunk,act_te,sril)")
    p.add_argument("--executions", type=_strs, default=["sync", "async"], help="(default: sync,async)")
    p.add_argument("--delays", type=_delays, default=[0, 1, 2, 4, 8, 12],
                   help="control steps, comma-separated ints >= 0 or 'measured' (default: 0,1,2,4,8,12)")
    p.add_argument("--episodes", type=positive_int, default=50, help="evaluation episodes per point")
    p.add_argument("--seed", type=int, default=100_000, help="first episode seed")
    p.add_argument("--max-steps", type=positive_int, default=None, help="episode length (default: the task's)")
    p.add_argument("--gains", default=None, help="servos of every row (default: each checkpoint's own)")
    p.add_argument("--offload", type=json_object, default={}, help='JSON SRILOffload kwargs of the sril rows, '
                   'e.g. \'{"cot": 0.8}\'')
    add_offload_arguments(p)  # the same flags as sril eval; they override --offload
    p.add_argument("--no-calibration", action="store_true",
                   help="sril rows: ignore RUN/calibration.json (sril calibrate) and use the mode's defaults")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="local processes sharing the episodes of every evaluation (sril eval --workers)")
    p.add_argument("--name", default="latency", help="results go to <root>/<name>")
    p.add_argument("--root", default="benchmarks/results")
    p.set_defaults(func=run)


def run(args) -> int:
    from sril_trl.evaluation.latency import LatencySweepConfig, run_latency_sweep
    from sril_trl.evaluation.report import latency_table

    runs = {preset: r for preset, r in (("act", args.act_run), ("sril", args.sril_run),
                                        ("diffusion", args.diffusion_run)) if r}
    cfg = LatencySweepConfig(
        task=args.task, runs=runs, name=args.name, variants=args.variants, executions=args.executions,
        delays=args.delays, episodes=args.episodes, eval_seed=args.seed, max_steps=args.max_steps, gains=args.gains,
        offload={**args.offload, **offload_kwargs(args)}, calibration=not args.no_calibration, root=args.root,
        workers=args.workers,
    )
    summary = run_latency_sweep(cfg, command="sril " + shlex.join(sys.argv[1:]))
    print(latency_table(summary))
    return 0
