"""Argument types shared by the ``sril`` subcommands.

Examples:
    >>> parse_image_size("120x160")
    (120, 160)
    >>> image_size_arg(["120", "160"]), image_size_arg(["96x128"])
    ((120, 160), (96, 128))
"""
from __future__ import annotations

import argparse

from sril_trl.envs.control import parse_gains


def parse_image_size(text: str) -> tuple[int, int]:
    """``"120x160"`` -> (120, 160) (``argparse.ArgumentTypeError`` otherwise)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like HxW (e.g. 120x160), got {text!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"image size must be positive, got {text!r}")
    return h, w


def image_size_arg(values: list[str]) -> tuple[int, int]:
    """``--image-size HxW``, or the older two-int form ``--image-size H W``."""
    if len(values) == 1:
        return parse_image_size(values[0])
    if len(values) == 2 and all(v.isdigit() for v in values):
        return parse_image_size("x".join(values))
    raise argparse.ArgumentTypeError(f"--image-size takes HxW (e.g. 120x160), got {' '.join(values)!r}")


def comma_list(kind, what: str):
    """An argparse type: comma-separated values converted by ``kind`` (one-line error naming ``what``)."""

    def parse(text: str) -> list:
        try:
            return [kind(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{what} must be comma-separated {kind.__name__}s, got {text!r}") from None

    parse.__name__ = f"{kind.__name__}_list"
    return parse


def positive_int(text: str) -> int:
    """An argparse type: an int >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def delay_type(text: str) -> int | str:
    """An argparse type: an inference delay in control steps, an int >= 0 or ``measured``."""
    if text == "measured":
        return text
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an int >= 0 or 'measured', got {text!r}")
    return value


def add_latency_arguments(parser: argparse.ArgumentParser) -> None:
    """``--delay`` and ``--execution`` (SRILOffload's inference latency, sril_trl.transforms.latency)."""
    from sril_trl.modules.config import field_default
    from sril_trl.transforms.offload_config import OffloadConfig

    g = parser.add_argument_group("inference latency (sril_trl.transforms.latency)")
    execution = OffloadConfig.__dataclass_fields__["execution"]
    g.add_argument("--delay", type=delay_type, default=field_default(OffloadConfig, "delay"),
                   help="control steps between the observation a call sees and its chunk's arrival: an int >= 0, or "
                   "'measured' (ceil(call time / DT) - 1 per call) (default: 0, the world waits for the policy)")
    g.add_argument("--execution", choices=execution.metadata["choices"], default=execution.default,
                   help="during the delay: sync holds the last command and then starts the chunk from its first action "
                   "(the blocking loop), async executes the chunks already received (default: sync; the same "
                   "for --delay 0)")


def json_object(text: str) -> dict:
    """An argparse type: a JSON object (``'{"enc_layers": 2}'``)."""
    import json

    try:
        value = json.loads(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r} ({err})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object ({{...}}), got {text!r}")
    return value


def gains_type(text: str):
    """argparse type of ``--gains``: a preset name or ``arm=3,gripper=3,damping=0.01,force=3``."""
    try:
        return parse_gains(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_gains_argument(parser: argparse.ArgumentParser, default="stock", help_text: str | None = None) -> None:
    parser.add_argument(
        "--gains", type=gains_type, default=default,
        help=help_text or "servos: stock, high (kp x3, damping 0.01 s, force limits x3), firm (kp x2) or "
        "arm=A,gripper=G,damping=D,force=F, optionally with a command boost made in software after a preset: "
        "stock,boost=1,boost_clip=0.03,boost_gripper=1 (default: %(default)s)",
    )
