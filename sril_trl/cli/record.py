"""``sril record``: scripted demonstrations into an on-disk dataset; ``--style human``: human-style ones
(slower, pausing, hesitant: :func:`sril_trl.data.human_style.record_human_style_demos`).

Examples:
    >>> from sril_trl.cli import build_parser
    >>> args = build_parser().parse_args(["record", "--task", "transfer_cube", "--out", "d", "--style", "human",
    ...                                   "--slowdown", "2", "--pauses", "0,2"])
    >>> args.style, args.slowdown, args.pauses
    ('human', 2.0, (0, 2))
"""
from __future__ import annotations

import logging
from pathlib import Path

from sril_trl.cli.common import parse_image_size, positive_int
from sril_trl.cli.common import add_gains_argument
from sril_trl.cli.downsample import add_spam_arguments, spam_from_args

logger = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("record", help="record scripted expert demonstrations")
    p.add_argument("--task", required=True, help="task name")
    p.add_argument("--episodes", type=positive_int, default=50, help="successful demos to keep")
    p.add_argument("--out", required=True, help="dataset folder to create")
    p.add_argument("--obs", choices=("state", "pixels"), default="state", help="observation mode")
    p.add_argument("--cameras", default="top", help="comma-separated camera names (pixels)")
    p.add_argument("--image-size", default="480x640", type=parse_image_size, metavar="HxW",
                   help="recorded image size (pixels)")
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument("--style", choices=("expert", "human"), default="expert",
                   help="expert: the scripted demos as they are; human: slowed down, with pauses and hesitations "
                   "(default: %(default)s)")
    p.add_argument("--slowdown", type=float, default=1.5, help="human style: mean slow-down factor (1.5)")
    p.add_argument("--pauses", type=_int_range, default=(1, 3), metavar="LO,HI",
                   help="human style: pauses per demo, drawn in LO..HI (default 1,3)")
    add_gains_argument(p, help_text="servos the joint replays run on: stock, high, firm or arm=A,gripper=G,damping=D,"
                       "force=F (default: %(default)s)")
    p.add_argument(
        "--spam-out", default=None,
        help="also write a SPAM-downsampled copy of the dataset to this folder (see `sril downsample`)",
    )
    p.add_argument("--spam-plot", default=None, help="Fig. 2-style PNG of the first SPAM episode")
    add_spam_arguments(p, prefix="spam-")
    p.set_defaults(func=run)


def _int_range(text: str) -> tuple[int, int]:
    import argparse

    try:
        parts = tuple(int(v) for v in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) not in (1, 2) or min(parts) < 0 or parts[0] > parts[-1]:
        raise argparse.ArgumentTypeError(f"expected N or LO,HI with 0 <= LO <= HI, got {text!r}")
    return (parts[0], parts[-1])


def _record_human(args):
    from sril_trl.data.human_style import record_human_style_demos

    if args.max_steps is not None or args.spam_out:
        raise ValueError("--style human takes neither --max-steps nor --spam-out (downsample the dataset "
                         "afterwards with `sril downsample --method idle+stride3`)")
    meta = record_human_style_demos(
        args.task, args.episodes, args.out, slowdown=args.slowdown, pauses=args.pauses, seed=args.seed,
        obs=args.obs, cameras=tuple(c for c in args.cameras.split(",") if c), image_size=args.image_size,
        gains=args.gains, overwrite=args.overwrite,
    )
    print(f"{args.out}: {meta['episodes']} human-style demos of {args.task}, mean "
          f"{meta['human_style']['mean_length'] * meta['dt']:.1f} s (expert "
          f"{meta['human_style']['mean_expert_length'] * meta['dt']:.1f} s), {meta['episodes']}/{meta['attempts']} "
          "replays succeeded")
    return 0


def run(args) -> int:
    from sril_trl.data import record_demos

    if args.style == "human":
        return _record_human(args)
    meta = record_demos(
        args.task,
        args.episodes,
        args.out,
        obs=args.obs,
        cameras=tuple(c for c in args.cameras.split(",") if c),
        image_size=args.image_size,
        seed=args.seed,
        max_steps=args.max_steps,
        overwrite=args.overwrite,
        gains=args.gains,
    )
    print(
        f"{args.out}: {meta['episodes']} demos of {args.task}, expert success rate "
        f"{100 * meta['expert_success_rate']:.1f}% ({meta['episodes']}/{meta['attempts']} attempts)"
    )
    if args.spam_out:
        from sril_trl.data.accelerate import downsample_dataset

        summary = downsample_dataset(
            Path(args.out), Path(args.spam_out), spam_from_args(args, prefix="spam-"),
            plot=args.spam_plot and Path(args.spam_plot), overwrite=args.overwrite,
        )
        print(f"{args.spam_out}: SPAM kept {summary['kept']} / {summary['original']} steps "
              f"({100 * summary['kept_ratio']:.1f}%)")
    return 0
