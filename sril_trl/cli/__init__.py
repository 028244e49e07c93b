"""The ``sril`` console command.

Each subcommand lives in its own module of this package, exposing ``register(subparsers)``
that adds its parser and sets ``func`` (called with the parsed namespace, returns an exit code).

Examples:
    >>> from sril_trl.cli import build_parser
    >>> "record" in build_parser().format_help()
    True
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Subcommand modules, in the order `sril --help` lists them.
SUBCOMMANDS = (
    "record", "downsample", "train", "eval", "calibrate", "bench", "sweep_cot", "demo",
    "import_lerobot", "export_lerobot",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sril", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch intra-op threads (default 1: small policies gain little from more, and two "
        "processes with several OpenMP threads each on 2 cores slow each other down ~10x)",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as err:
            if err.name == f"{__name__}.{name}":
                continue  # subcommand not written yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    import torch

    torch.set_num_threads(max(1, args.threads))
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
