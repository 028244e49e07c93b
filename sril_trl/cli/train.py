"""``sril train``: train a chunk policy (sril or act preset) on a recorded demo dataset.

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser(prog="sril")
    >>> register(parser.add_subparsers(dest="command"))
    >>> args = parser.parse_args(["train", "--data", "demos", "--preset", "act", "--steps", "10"])
    >>> config_from_args(args).preset, config_from_args(args).steps
    ('act', 10)
"""
from __future__ import annotations

import argparse
import logging

from sril_trl.cli.common import add_gains_argument, comma_list, positive_int
from sril_trl.cli.config_args import add_config_arguments, config_kwargs
from sril_trl.errors import UserError
from sril_trl.modules import CHECKPOINT_NAME
from sril_trl.modules.config import PRESETS, ACTConfig, DiffusionConfig, SRILConfig

logger = logging.getLogger(__name__)

#: the policy configs whose fields are ``sril train``'s policy flags (every preset's settings)
POLICY_CONFIGS = (SRILConfig, ACTConfig, DiffusionConfig)
#: the policy fields with a flag: ``obs``, ``chunk_size`` and ``d_model`` go to the TrainConfig fields of those
#: names, the others into ``TrainConfig.policy`` when given
POLICY_FLAGS = ("obs", "chunk_size", "d_model", "nheads", "enc_layers", "dec_layers", "ff_dim", "dropout", "backbone",
                "cameras", "image_size", "kl_weight", "pretrained_backbone", "sampler", "inference_steps",
                "hidden_inputs", "loss", "cvae")
#: the policy fields set by TrainConfig fields of their own
_TRAIN_POLICY_FIELDS = ("obs", "chunk_size", "d_model")
#: CLI dest -> TrainConfig field
_TRAIN_ARGS = ("data", "preset", "out", "steps", "batch_size", "lr", "lr_backbone", "weight_decay",
               "grad_clip", "paper", "val_episodes", "val_samples", "eval_every",
               "ckpt_every", "log_every", "save_at", "seed", "task", "gains", "device")


def add_policy_arguments(p, *, only=POLICY_FLAGS, defaults=None, default_text=None) -> list[str]:
    """The policy flags (``--nheads``, ``--enc-layers``, ``--image-size HxW``, ...), derived from the policy
    configs' fields (:mod:`sril_trl.modules.config`), in a group; returns their dests."""
    group = p.add_argument_group("policy settings (sril_trl.modules.config)")
    return add_config_arguments(group, POLICY_CONFIGS, only=only, defaults=defaults, default_text=default_text)


def policy_arguments(args, *, only=POLICY_FLAGS) -> dict:
    """The policy settings given on the command line (see :func:`add_policy_arguments`)."""
    return config_kwargs(args, POLICY_CONFIGS, only=only)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="train a chunk policy on demonstrations",
        description="Train a chunking transformer policy (sril or act preset); writes RUN/checkpoint.pt, "
                    "RUN/best.pt and RUN/log.json.",
    )
    p.add_argument("--data", help="dataset directory (sril record); with --resume default: the run's")
    p.add_argument("--preset", choices=PRESETS, help="policy preset (default sril)")
    p.add_argument("--out", default="runs/train", help="run directory (default runs/train)")
    p.add_argument("--resume", action="store_true", help=f"continue from OUT/{CHECKPOINT_NAME}")
    p.add_argument("--allow-data-change", action="store_true",
                   help="with --resume: continue even though the dataset's content is not the one the checkpoint was "
                   "trained on (refused by default)")
    p.add_argument("--paper", action="store_true", default=None,
                   help="paper sizes: pixels 480x640, resnet34, d_model 512, K=100")
    p.add_argument("--steps", type=int, help="total optimizer steps (default 2000)")
    p.add_argument("--batch-size", type=int, help="default 8")
    p.add_argument("--lr", type=float, help="AdamW learning rate (default 1e-4)")
    p.add_argument("--lr-backbone", type=float, help="backbone learning rate (default: --lr)")
    p.add_argument("--weight-decay", type=float, help="AdamW weight decay (default 1e-4)")
    p.add_argument("--grad-clip", type=float, help="gradient-norm clip (default 10)")
    add_policy_arguments(p, default_text={"cameras": "the dataset's"})
    p.add_argument("--val-episodes", type=int, help="held-out validation episodes (default 1)")
    p.add_argument("--val-samples", type=int, help="max validation start steps (default 256)")
    p.add_argument("--eval-every", type=int, help="validation period in steps (default 200)")
    p.add_argument("--ckpt-every", type=int, help="checkpoint period in steps (default 500)")
    p.add_argument("--save-at", type=comma_list(int, "steps"), metavar="STEP,STEP,...",
                   help="also keep the weights at these steps as run folders OUT/steps/STEP (a learning curve from "
                   "one training), e.g. 3000,10000,30000")
    p.add_argument("--log-every", type=int, help="log period in steps (default 20)")
    p.add_argument("--seed", type=int, help="default 0")
    p.add_argument("--task", help="expected task: must be the dataset's, which decides (default: the dataset's)")
    add_gains_argument(p, default=None, help_text="servos the policy is meant for, saved with it (default: the "
                       "dataset's): stock, high, firm or arm=A,gripper=G,damping=D,force=F")
    p.add_argument("--device", help="torch device (default cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--nproc", type=positive_int, default=1,
                   help="data-parallel processes on this machine (DDP: gloo on CPU, nccl on CUDA; the effective batch "
                   "is NPROC x --batch-size); the same as torchrun --standalone --nproc-per-node NPROC -m sril_trl "
                   "train ..., which also runs on several machines (default 1)")
    p.set_defaults(func=run)


def add_sampler_arguments(p) -> None:
    """``--sampler`` / ``--inference-steps`` (diffusion preset), shared with eval, bench and sweep-cot."""
    add_config_arguments(p, DiffusionConfig, only=("sampler", "inference_steps"))


def apply_sampler_arguments(policy, args):
    """Override a loaded diffusion policy's sampler with ``--sampler`` / ``--inference-steps`` when given."""
    sampler, steps = getattr(args, "sampler", None), getattr(args, "inference_steps", None)
    if sampler is None and steps is None:
        return policy
    if not hasattr(policy, "set_sampler"):
        raise UserError(f"--sampler/--inference-steps apply to diffusion policies; {args.run!r} is "
                        f"preset {policy.config['preset']!r}")
    return policy.set_sampler(sampler, steps)


def config_from_args(args: argparse.Namespace):
    """The TrainConfig of parsed ``sril train`` arguments (on --resume: the run's, updated by the given flags)."""
    from pathlib import Path

    from sril_trl.modules import load_checkpoint
    from sril_trl.modules.config import preset_settings
    from sril_trl.train import TrainConfig

    settings = policy_arguments(args)
    base = {}
    if args.resume and (Path(args.out) / CHECKPOINT_NAME).exists():
        base = dict(load_checkpoint(f"{args.out}/{CHECKPOINT_NAME}").get("train_config", {}))
        base = {k: v for k, v in base.items() if k in TrainConfig.__dataclass_fields__}
        if isinstance(base.get("data"), str) and base["data"].startswith("<in-memory"):
            base.pop("data")
        # a stored policy dict: settings of another preset (older versions took them) are dropped
        base["policy"] = preset_settings(base.get("preset", "sril"), base.get("policy", {}))
    given = {k: getattr(args, k) for k in _TRAIN_ARGS if getattr(args, k, None) is not None}
    given.update({k: v for k, v in settings.items() if k in _TRAIN_POLICY_FIELDS})
    policy = dict(base.get("policy", {}))
    policy.update({k: v for k, v in settings.items() if k not in _TRAIN_POLICY_FIELDS})
    if getattr(args, "threads", None) is not None:  # the global --threads, when given explicitly
        given["threads"] = args.threads
    config = {**base, **given, "policy": policy, "resume": args.resume, "progress": not args.no_progress,
              "allow_data_change": bool(getattr(args, "allow_data_change", False))}  # never inherited from the run
    return TrainConfig(**config)


def without_option(argv: list[str], option: str) -> list[str]:
    """``argv`` without ``option VALUE`` / ``option=VALUE``.

    Examples:
        >>> without_option(["--threads", "1", "train", "--nproc", "2", "--steps", "5"], "--nproc")
        ['--threads', '1', 'train', '--steps', '5']
    """
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == option:
            skip = True
        elif not arg.startswith(option + "="):
            out.append(arg)
    return out


def run(args: argparse.Namespace) -> int:
    from sril_trl import distributed, launcher
    from sril_trl.train import train

    config = config_from_args(args)
    if config.data is None:
        raise UserError("--data DIR is required (unless --resume finds a run that names it)")
    if args.nproc > 1:
        if distributed.env_world_size() > 1:
            raise UserError("--nproc starts its own processes; under torchrun leave it out (--nproc-per-node sets them)")
        return launcher.launch_command(without_option(args.argv, "--nproc"), args.nproc, config.device)
    with distributed.process_group(config.device):
        path = train(config)
        if distributed.is_main():
            print(path)
    return 0
