"""``sril export-lerobot``: a sril demo dataset as a LeRobotDataset v3.0 folder
(:func:`sril_trl.data.lerobot.export_lerobot`).

Examples:
    >>> from sril_trl.cli import build_parser
    >>> args = build_parser().parse_args(["export-lerobot", "data/demos", "--out", "lr", "--plain"])
    >>> args.plain, args.codec
    (True, 'h264')
"""
from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "export-lerobot", help="export a demo dataset as a LeRobotDataset v3.0 folder",
        description="Write a sril demo dataset as a LeRobotDataset v3.0 folder (parquet + mp4 videos).",
    )
    parser.add_argument("data", type=Path, help="the sril dataset directory")
    parser.add_argument("--out", required=True, type=Path, help="output LeRobotDataset folder")
    parser.add_argument("--plain", action="store_true",
                        help="only LeRobot's ALOHA features (state, action, cameras): no sril extra columns")
    parser.add_argument("--codec", default="h264", help="video codec: h264 or libsvtav1 (default: %(default)s)")
    parser.add_argument("--crf", type=int, default=18, help="video quality, lower is better (default: %(default)s)")
    parser.add_argument("--overwrite", action="store_true")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sril_trl.data.lerobot import export_lerobot

    info = export_lerobot(args.data, args.out, extras=not args.plain, codec=args.codec, crf=args.crf,
                          overwrite=args.overwrite)
    print(f"{args.out}: LeRobotDataset {info['codebase_version']}, {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames at {info['fps']} fps")
    return 0
