"""What a training run starts from, checked before its first step: the config, the checkpoint a resume
continues (the same policy, the same dataset), the thread count, and the dataset (its task, sizes and
values), split into training and validation episodes (see :func:`sril_trl.train.train`)."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from sril_trl import keys
from sril_trl.data.chunks import check_dataset, check_finite, episode_segments, load_source, split_episodes
from sril_trl.data.integrity import check_task, dataset_fingerprint
from sril_trl.envs.control import ServoGains
from sril_trl.modules import CHECKPOINT_NAME, PRESETS, load_checkpoint
from sril_trl.train_config import TrainConfig

logger = logging.getLogger(__name__)


#: policy kwargs that only change how a trained policy samples: a resumed run may change them
INFERENCE_ONLY_KWARGS = ("sampler", "inference_steps")


def check_resume(cfg: TrainConfig, policy_kwargs: dict, saved_config: dict) -> None:
    """The policy the config asks for must be the checkpoint's (loop settings such as steps may change)."""
    asked = {"preset": cfg.preset, **policy_kwargs}
    for name, value in asked.items():
        value = list(value) if isinstance(value, tuple) else value
        if (name not in saved_config or value is None or (name == "backbone_norm" and value == "auto")
                or name in INFERENCE_ONLY_KWARGS):
            continue
        if value != saved_config[name]:
            raise ValueError(
                f"resume: {name}={value!r} differs from the checkpoint's {saved_config[name]!r}; "
                "resume with the same policy settings or train into a new --out"
            )


def check_resume_data(cfg: TrainConfig, resumed: dict, ckpt_path: Path, data_dir: str | None,
                       fingerprint: str | None) -> None:
    """A resume continues on the checkpoint's dataset: the same content (``data_fingerprint``), wherever it is."""
    saved = resumed.get("data_fingerprint")
    if saved is None or fingerprint is None:
        if saved is None and fingerprint is not None:
            logger.info("resume: %s records no dataset identity (older checkpoint): %s not compared", ckpt_path,
                        data_dir)
        return
    if saved == fingerprint:
        return
    trained_on = resumed.get("data_dir")
    where = f" (it was trained on {trained_on})" if trained_on and trained_on != data_dir else ""
    if cfg.allow_data_change:
        logger.warning("resume: %s is not the dataset %s was trained on%s; continuing on it (allow_data_change)",
                       data_dir, ckpt_path, where)
        return
    raise ValueError(
        f"resume: {data_dir} is not the dataset {ckpt_path} was trained on{where}: its content differs ("
        f"{'replaced or re-recorded since; ' if not where else ''}dataset fingerprint {fingerprint[:12]}, the "
        f"checkpoint's {saved[:12]}); resume with that dataset, train into a new "
        "--out, or pass --allow-data-change (allow_data_change=True) to continue on this one")


def check_config(cfg: TrainConfig) -> None:
    if cfg.preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {cfg.preset!r}")
    for name in ("steps", "batch_size", "eval_every", "ckpt_every", "log_every", "val_samples"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    bad = [x for x in cfg.save_at if isinstance(x, bool) or not isinstance(x, int) or not 1 <= x <= cfg.steps]
    if bad:
        raise ValueError(f"save_at: every step must be an int in 1..steps={cfg.steps}, got {bad}")


def find_checkpoint(cfg: TrainConfig) -> dict | None:
    """The checkpoint a ``resume`` continues (``None``: a fresh run); an existing one without ``resume`` is refused."""
    out = Path(cfg.out)
    ckpt_path = out / CHECKPOINT_NAME
    if ckpt_path.exists():
        if not cfg.resume:
            raise FileExistsError(f"{str(ckpt_path)!r} exists: pass resume=True (--resume) or another out dir")
        return load_checkpoint(ckpt_path)
    if cfg.resume:
        logger.warning("resume: no checkpoint in %s, starting from scratch", out)
    return None


def set_threads(cfg: TrainConfig, resumed: dict | None) -> None:
    """``cfg.threads``: as asked, else the checkpoint's, else the current count; then set for this process."""
    saved_threads = (resumed or {}).get("train_config", {}).get("threads") if resumed is not None else None
    if cfg.threads is None:
        cfg.threads = int(saved_threads or torch.get_num_threads())
    elif saved_threads is not None and int(saved_threads) != cfg.threads:
        logger.warning("resume: %s was trained with %d threads, continuing with %d: the result will not be "
                       "bit-identical to an uninterrupted run", cfg.out, saved_threads, cfg.threads)
    if cfg.threads < 1:
        raise ValueError(f"threads must be >= 1, got {cfg.threads}")
    torch.set_num_threads(cfg.threads)


@dataclass
class TrainingData:
    """The checked training data and what the checkpoint records of it."""

    flat: Any
    data_dir: str | None
    policy_kwargs: dict
    task: str | None
    fingerprint: str | None
    gains: ServoGains
    train_data: dict
    train_idx: torch.Tensor
    val_idx: torch.Tensor


def load_data(cfg: TrainConfig, resumed: dict | None) -> TrainingData:
    """Read and check the dataset against the config, its task and (on resume) the checkpoint; split episodes."""
    ckpt_path = Path(cfg.out) / CHECKPOINT_NAME
    flat, meta, data_dir = load_source(cfg.data)
    policy_kwargs = cfg.policy_kwargs()
    if cfg.obs == "pixels" and meta.get("cameras") and "cameras" not in policy_kwargs:
        policy_kwargs["cameras"] = list(meta["cameras"])
    check_dataset(flat, policy_kwargs, cfg.preset)
    check_finite(flat)
    if resumed is not None:
        check_resume(cfg, policy_kwargs, resumed["config"])
    task = check_data_task(cfg, flat, meta.get("task"), data_dir)
    if resumed is not None and resumed.get("task") is not None and task is not None and resumed["task"] != task:
        raise ValueError(f"resume: {ckpt_path} was trained for task {resumed['task']!r}, the data is {task!r}")
    fingerprint = dataset_fingerprint(meta) if data_dir is not None else None
    if resumed is not None:
        check_resume_data(cfg, resumed, ckpt_path, data_dir, fingerprint)
    gains = ServoGains.resolve(cfg.gains if cfg.gains is not None else meta.get("gains"))
    # what the observations are: recorded on the dataset's servos, or the simulator's replay on them
    train_data = dict(meta.get("observations") or {
        "source": "recorded", "servos": ServoGains.resolve(meta.get("gains")).name})

    train_idx, val_idx = split_episodes(flat, cfg.val_episodes, cfg.seed)
    seg, seg_last = episode_segments(flat)
    longest = int((seg_last - torch.arange(seg.numel())).max()) + 1
    if policy_kwargs["chunk_size"] > longest:
        raise ValueError(
            f"chunk_size={policy_kwargs['chunk_size']} is longer than every episode (the longest has {longest} "
            "steps); use a chunk_size <= the episode length"
        )
    return TrainingData(flat, data_dir, policy_kwargs, task, fingerprint, gains, train_data, train_idx, val_idx)


def check_data_task(cfg: TrainConfig, flat, data_task: str | None, data_dir: str | None) -> str | None:
    """The task trained for: the dataset's (a known one, whose sizes the data has), which ``cfg.task`` must match."""
    shapes = {key: tuple(flat.get(key).shape) for key in (keys.ENV_STATE, ("next", *keys.ENV_STATE), keys.ACTION_KEY)
              if flat.get(key, None) is not None}
    if data_dir is not None:
        check_task(data_task, shapes, data_dir)
    if cfg.task is not None and data_task is not None and cfg.task != data_task:
        raise ValueError(
            f"task {cfg.task!r} does not match the dataset's: {data_dir} holds demos of {data_task!r} "
            "(the dataset's task decides; leave task unset)"
        )
    if cfg.task is not None and data_task is None:
        from sril_trl.envs import get_task

        get_task(cfg.task)  # unknown: ValueError listing the known ones
        check_task(cfg.task, shapes, "the training data")
    return cfg.task or data_task
