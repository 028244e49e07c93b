"""``sril downsample``: SPAM-downsample a recorded demo dataset into a new dataset.

Reads ``--data`` with :func:`sril_trl.data.load_demos`, fits :class:`SPAMDownsample` on it,
writes the downsampled episodes to ``--out`` with :func:`sril_trl.data.save_demos`, the source
meta extended by ``{"spam": {"params", "kept_ratio", "kept", "original", "episodes"}}``.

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

from sril_trl.transforms.spam import SPAMDownsample

__all__ = ["register", "run", "downsample_dataset", "add_spam_arguments", "spam_from_args", "parse_weights"]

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
        help="SPAM-downsample a demo dataset",
        description="SPAM-downsample a recorded demo dataset (SRIL eq. 4-8) into a new dataset.",
    )
    parser.add_argument("--data", required=True, type=Path, help="source dataset directory")
    parser.add_argument("--out", required=True, type=Path, help="output dataset directory")
    parser.add_argument("--plot", type=Path, default=None,
                        help="save a Fig.2-style PNG of the first episode's profile here")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--resimulate", action="store_true",
                        help="replay the kept targets in the simulator and train on what it observes "
                        "(drops episodes that no longer succeed)")
    add_spam_arguments(parser)
    parser.set_defaults(func=run)


def downsample_dataset(
    data_dir: Path, out: Path, spam: SPAMDownsample, *, plot: Path | None = None, overwrite: bool = False,
    resimulate: bool = False,
) -> dict:
    """Fit ``spam`` on the dataset ``data_dir``, write the downsampled dataset ``out``; the summary.

    ``resimulate``: replace each downsampled episode by the simulator's replay of its kept targets
    (:func:`sril_trl.data.resimulate.resimulate_demos`), dropping those that no longer succeed.
    """
    from sril_trl.data import load_demos, load_meta, save_demos

    if Path(out).resolve() == Path(data_dir).resolve():
        raise SystemExit("sril downsample: --out must differ from --data")
    data = load_demos(data_dir)[:]
    data = data.exclude("index")  # storage indices of a source buffer, meaningless in the output
    meta = dict(load_meta(data_dir))
    spam.fit(data)
    summary = spam.summary(data)
    for ep in summary["episodes"]:
        logger.info("episode %d: kept %d / %d steps (%.1f%%)",
                    ep["episode"], ep["kept"], ep["original"], 100 * ep["ratio"])
    logger.info("overall: kept %d / %d steps (%.1f%%) over %d episodes", summary["kept"],
                summary["original"], 100 * summary["kept_ratio"], len(summary["episodes"]))
    meta["spam"] = {"params": spam.params(), **summary}
    meta["source"] = str(data_dir)
    downsampled = spam.downsample(data)
    if resimulate:
        from sril_trl.data.resimulate import resimulate_demos

        downsampled, report = resimulate_demos(
            downsampled, meta["task"], obs=meta.get("obs", "state"), cameras=meta.get("cameras") or ("top",),
            image_size=tuple(meta.get("image_size", (480, 640))), progress=True,
        )
        meta["spam"]["resimulated"] = report
        logger.info("resimulated: %d / %d downsampled episodes still succeed", report["kept"], report["episodes"])
    save_demos(downsampled, out, meta, overwrite=overwrite)
    logger.info("wrote %s", out)
    if plot is not None and summary["episodes"]:
        first = summary["episodes"][0]["episode"]
        episode = data[(data.get(spam.episode_key).reshape(-1) == first)]
        spam.plot(episode, plot, title=f"SPAM: episode {first} of {data_dir}")
        logger.info("saved %s", plot)
    return summary


def run(args: argparse.Namespace) -> int:
    try:
        spam = spam_from_args(args)
    except ValueError as err:
        raise SystemExit(f"sril downsample: {err}") from None
    summary = downsample_dataset(args.data, args.out, spam, plot=args.plot, overwrite=args.overwrite,
                                 resimulate=args.resimulate)
    print(f"{args.out}: kept {summary['kept']} / {summary['original']} steps "
          f"({100 * summary['kept_ratio']:.1f}%) of {len(summary['episodes'])} episodes")
    return 0
