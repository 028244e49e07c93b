"""``sril downsample``: accelerate a recorded demo dataset (SPAM, a fixed stride, or entropy-guided) into a
new dataset, optionally re-simulated on chosen servos (:func:`sril_trl.data.accelerate.downsample_dataset`).

:func:`add_spam_arguments` and :func:`spam_from_args` are shared with ``sril record --spam``.

Examples:
    >>> import argparse
    >>> from sril_trl.cli.downsample import add_spam_arguments, spam_from_args
    >>> parser = argparse.ArgumentParser()
    >>> add_spam_arguments(parser)
    >>> spam_from_args(parser.parse_args(["--fm", "12.5", "--mode", "episode"]))
    SPAMDownsample(fd=50.0, fm=12.5, cutoff_hz=2.0, order=2, weights=None, mode='episode', fitted=False)
    >>> parser = argparse.ArgumentParser()
    >>> add_spam_arguments(parser, prefix="spam-")  # e.g. in `sril record --spam`
    >>> spam_from_args(parser.parse_args(["--spam-cutoff", "3"]), prefix="spam-").cutoff_hz
    3.0
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from sril_trl.cli.common import add_gains_argument
from sril_trl.transforms.spam import SPAMDownsample

__all__ = ["register", "run", "add_spam_arguments", "spam_from_args", "parse_weights"]

logger = logging.getLogger(__name__)


def parse_weights(text: str | None) -> list[float] | None:
    """``"w1,w2,..."`` -> list of floats (``None``/empty -> ``None``, uniform weights)."""
    if text is None or not text.strip():
        return None
    try:
        return [float(w) for w in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--weights must be comma-separated numbers (16 = 14 velocity + 2 torque dims), got {text!r}"
        ) from None


def add_spam_arguments(parser: argparse.ArgumentParser, *, prefix: str = "") -> None:
    """Add the SPAM parameters (``--{prefix}fd``, ``--{prefix}fm``, ``--{prefix}cutoff``,
    ``--{prefix}order``, ``--{prefix}mode``, ``--{prefix}weights``) to ``parser``."""
    group = parser.add_argument_group("SPAM downsampling")
    p = f"--{prefix}"
    group.add_argument(f"{p}fd", type=float, default=50.0, help="original sampling rate in Hz (50)")
    group.add_argument(f"{p}fm", type=float, default=10.0,
                       help="target minimum sampling rate in Hz (10: strides 1..6)")
    group.add_argument(f"{p}cutoff", type=float, default=2.0, help="Butterworth cutoff in Hz (2)")
    group.add_argument(f"{p}order", type=int, default=2, help="Butterworth order (2)")
    group.add_argument(f"{p}mode", choices=("dataset", "episode"), default="dataset",
                       help="one profile averaged over the demos (paper) or one per episode")
    group.add_argument(f"{p}weights", type=parse_weights, default=None,
                       help="w1,...,w16: 14 joint-velocity then 2 gripper-torque weights (uniform)")


def spam_from_args(args: argparse.Namespace, *, prefix: str = "") -> SPAMDownsample:
    """The (unfitted) :class:`SPAMDownsample` described by :func:`add_spam_arguments` options."""
    dest = prefix.replace("-", "_")

    def get(name):
        return getattr(args, f"{dest}{name}")

    return SPAMDownsample(
        fd=get("fd"), fm=get("fm"), cutoff_hz=get("cutoff"), order=get("order"),
        weights=get("weights"), mode=get("mode"),
    )


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "downsample",
        help="accelerate a demo dataset (SPAM, stride, entropy-guided, pause removal)",
        description="Accelerate a recorded demo dataset into a new dataset: SPAM (SRIL eq. 4-8), every N-th "
        "target, or entropy-guided (DemoSpeedup-style, with an ACT proxy checkpoint).",
    )
    parser.add_argument("--data", required=True, type=Path, help="source dataset directory")
    parser.add_argument("--out", required=True, type=Path, help="output dataset directory")
    parser.add_argument("--method", default="spam",
                        help="spam, spamP (SPAM with f_m solved to keep ~P%% of the steps, e.g. spam33), strideN "
                        "(e.g. stride3; stride2.5 alternates gaps of 3 and 2), phaseP-C (stride P in precise phases, C "
                        "in casual ones, e.g. phase2-4; phase2-6q25: 25%% of the steps precise), gripperP-C (stride P over each "
                        "grasp and release and the 40 steps before it, C elsewhere; gripper2-5l25: 25 steps), entropy or "
                        "entropyP-C (its precise and casual strides, e.g. entropy2-6), "
                        "idle (pause removal) or stages joined by + "
                        "(idle+stride3: pauses removed, then every 3rd remaining step) (default: %(default)s)")
    parser.add_argument("--proxy", default=None, help="entropy: ACT run dir trained on the raw demos")
    parser.add_argument("--plot", type=Path, default=None,
                        help="save a Fig.2-style PNG of the first episode's SPAM profile here")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--resimulate", action="store_true",
                        help="replay the kept targets in the simulator (on --gains) and train on what it "
                        "observes (drops episodes that no longer succeed)")
    add_gains_argument(parser, default=None,
                       help_text="servos of the re-simulation (default: the dataset's): stock, high, firm or "
                       "arm=A,gripper=G,damping=D,force=F")
    add_spam_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sril_trl.data.accelerate import downsample_dataset, make_accelerator

    method = spam_from_args(args) if args.method == "spam" else make_accelerator(args.method, proxy=args.proxy)
    summary = downsample_dataset(args.data, args.out, method, plot=args.plot, overwrite=args.overwrite,
                                 resimulate=args.resimulate, gains=args.gains)
    print(f"{args.out}: {args.method} kept {summary['kept']} / {summary['original']} steps "
          f"({100 * summary['kept_ratio']:.1f}%) of {len(summary['episodes'])} episodes")
    return 0
