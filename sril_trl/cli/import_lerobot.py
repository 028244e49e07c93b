"""``sril import-lerobot``: a local LeRobotDataset folder (v3.0, v2.1) as a sril demo dataset
(:func:`sril_trl.data.lerobot.import_lerobot`).

Examples:
    >>> from sril_trl.cli import build_parser
    >>> args = build_parser().parse_args(["import-lerobot", "data/lr", "--task", "transfer_cube", "--out", "d"])
    >>> args.task, args.resample, args.force_task
    ('transfer_cube', False, False)
"""
from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "import-lerobot", help="import a local LeRobotDataset folder",
        description="Import a local LeRobotDataset folder (codebase v3.0 or v2.1; never downloads) as a sril demo "
        "dataset; missing signals (qvel, last_action, action_qvel, eeft, env_state) are derived or zero-filled "
        "and listed in meta.json.",
    )
    parser.add_argument("path", help="the LeRobotDataset folder (a local clone, not a hub repo id)")
    parser.add_argument("--task", default=None, help="the sril task of the demos, e.g. transfer_cube "
                        "(default: what the dataset records: a sril export's task, or a known task's LeRobot "
                        "instruction text)")
    parser.add_argument("--force-task", action="store_true",
                        help="import as --task even though the dataset records another task (else refused)")
    parser.add_argument("--out", required=True, type=Path, help="output dataset directory")
    parser.add_argument("--resample", action="store_true",
                        help="resample a dataset recorded at another rate than 50 Hz (else refused); its "
                        "timestamps must agree with the fps of its info.json")
    parser.add_argument("--overwrite", action="store_true")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sril_trl.data.lerobot import import_lerobot

    meta = import_lerobot(args.path, args.out, task=args.task, resample=args.resample, force_task=args.force_task,
                          overwrite=args.overwrite)
    derived = ", ".join(meta["derived"]) or "nothing"
    print(f"{args.out}: {meta['episodes']} episodes, {meta['total_steps']} steps of {meta['task']} "
          f"(derived or zero-filled: {derived})")
    return 0
