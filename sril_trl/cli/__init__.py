"""The ``sril`` console command.

Each subcommand lives in its own module of this package, exposing ``register(subparsers)``
that adds its parser and sets ``func`` (called with the parsed namespace, returns an exit code).

Expected errors (bad arguments, missing or broken files, refusals, a busy lock: :class:`~sril_trl.errors.UserError`
and ``ValueError``/``KeyError``/``FileNotFoundError``/``FileExistsError`` from the library) are reported here,
once, as one line ``sril <cmd>: <message>`` on stderr with exit code 2; ``--debug`` shows the traceback.

Examples:
    >>> from sril_trl.cli import build_parser
    >>> "record" in build_parser().format_help()
    True
    >>> main(["eval", "--run", "nowhere", "--task", "transfer_cube", "--episodes", "0"])
    2
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from sril_trl.errors import UserError

# Subcommand modules, in the order `sril --help` lists them.
SUBCOMMANDS = (
    "record", "downsample", "train", "eval", "calibrate", "bench", "table1", "sweep_cot", "latency_sweep", "demo",
    "verify", "import_lerobot", "export_lerobot",
)

#: library exceptions printed as one line (anything else is a bug: traceback)
EXPECTED_ERRORS = (UserError, ValueError, KeyError, FileNotFoundError, FileExistsError, NotADirectoryError,
                   IsADirectoryError, PermissionError)

logger = logging.getLogger(__name__)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: X)`` after every option with a default its help does not already mention."""

    def _format_action(self, action):
        if action.help is None and action.option_strings and action.default not in (None, False, argparse.SUPPRESS):
            action.help = "(default: %(default)s)"
        return super()._format_action(action)

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line: ``sril <cmd>: <message>`` (exit code 2)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"{self.prog}: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="sril", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    parser.add_argument(
        "--threads", type=int, default=None,
        help="torch intra-op threads (default 1; `sril train --resume` reuses the run's: bit-exact resume needs "
        "the same count). Small policies gain little from more, and two processes with several OpenMP threads "
        "each on 2 cores slow each other down ~10x",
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


def error_message(err: BaseException) -> str:
    """The one-line message of an expected error (a KeyError's message without its quotes)."""
    if isinstance(err, KeyError) and len(err.args) == 1:
        text = str(err.args[0])
    else:
        text = str(err) or type(err).__name__
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # before the subcommands import dm_control: its absl logging calls logging.basicConfig() on first use, and a
    # root handler set up there would turn this one into a no-op (and hide every INFO line)
    logging.basicConfig(format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("sril_trl").setLevel(logging.INFO)  # this package's INFO lines; others' from WARNING
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # --help, or a usage error already printed as one line
        return int(exit_.code or 0) if not isinstance(exit_.code, str) else 2
    if args.verbose:
        logging.getLogger("sril_trl").setLevel(logging.DEBUG)
    import torch

    torch.set_num_threads(max(1, args.threads or 1))
    args.argv = argv  # the command line, for the commands that relaunch themselves on several ranks
    command = f"sril {args.command}"
    if os.environ.get("RANK", "0") != "0":  # a torchrun rank other than 0
        command += f" [rank {os.environ['RANK']}]"
    try:
        return int(args.func(args) or 0)
    except EXPECTED_ERRORS as err:
        if args.debug:
            raise
        print(f"{command}: {error_message(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"{command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
