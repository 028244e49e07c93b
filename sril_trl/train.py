"""Training of the chunk policies from recorded demonstrations, and an open-loop rollout.

``train(config)`` reads flat TED steps (a dataset dir from ``sril_trl.data.load_demos``, or an
in-memory tensordict such as ``synthetic_dataset``), holds out validation episodes, computes the
normalization stats on the training episodes, and optimizes the preset's loss with AdamW and
gradient clipping. ``RUN/checkpoint.pt`` is written atomically every ``ckpt_every`` steps and at
the end, ``RUN/best.pt`` at each new best validation loss, ``RUN/log.json`` holds the losses;
``resume=True`` continues from ``RUN/checkpoint.pt`` (weights, optimizer, step, RNG states), so
an interrupted run ends with the same weights as an uninterrupted one.

Batches (:class:`ChunkDataset`): B start steps drawn uniformly over the training steps; each
sample is the observation at its start step t and the target chunk of steps t..t+K-1 of the same
episode, the steps past the episode's end repeating its last action and flagged in
``action_is_pad`` -- the chunks torchrl's ``ActionChunkTransform`` builds (tested equal).

Data-parallel: called on every rank of a ``torch.distributed`` job (``torchrun ... -m sril_trl train``,
``sril train --nproc N``; :func:`sril_trl.distributed.process_group`), the loss runs under
``DistributedDataParallel`` (gradients averaged over the ranks), each rank draws its own batches from its own
generator (rank 0 keeps the single-process seed, rank r one from (seed, r)), so the effective batch is
world x ``batch_size``; validation batches are shared out and the losses combined; rank 0 alone writes the run
directory. Resumable checkpoints hold every rank's RNG streams (a resume on as many ranks continues each one;
with more ranks the new ones start fresh streams, with fewer the extra streams are dropped) and check that the
replicas' weights are equal (``log.json`` ``replicas``). One process runs exactly the single-process code.

Examples:
    >>> import tempfile
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> from sril_trl.train import TrainConfig, train
    >>> path = train(TrainConfig(data=synthetic_dataset([12, 12, 12]), steps=2, batch_size=4,
    ...     chunk_size=4, d_model=16, policy={"nheads": 2, "enc_layers": 1}, eval_every=2,
    ...     out=tempfile.mkdtemp(), progress=False))
    >>> path.name
    'checkpoint.pt'
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer
from tqdm.auto import tqdm

from sril_trl import distributed, keys
from sril_trl.data.demos import atomic_write_json
from sril_trl.data.lock import output_lock
from sril_trl.errors import NonFiniteError
from sril_trl.envs.control import ServoGains
from sril_trl.modules import (
    CHECKPOINT_NAME,
    PAPER_CONFIG,
    PRESETS,
    TOTAL_LOSS_KEYS,
    ChunkPolicy,
    compute_stats,
    load_checkpoint,
    make_loss,
    make_policy,
    policy_checkpoint,
    save_checkpoint,
    total_loss,
)
from sril_trl.modules.normalization import STATE_KEYS, TARGET_KEYS

__all__ = ["TrainConfig", "ChunkDataset", "train", "rollout_open_loop", "episode_segments", "check_finite"]

logger = logging.getLogger(__name__)

@dataclass
class TrainConfig:
    """Training configuration (every field has a CLI flag of ``sril train``).

    Args:
        data: dataset directory (``sril_trl.data.load_demos``) or an in-memory flat TED tensordict.
        preset, obs: policy preset (``"sril"``/``"act"``/``"diffusion"``) and observation mode
            (``"state"``/``"pixels"``).
        out: run directory (checkpoints, ``log.json``, ``config.json``).
        steps: total optimizer steps (a resumed run continues up to it).
        chunk_size, d_model: K and the transformer width (default 100 and 256, or the paper's with ``paper``).
        policy: further ``make_policy`` kwargs (nheads, enc_layers, backbone, cameras, image_size, ...).
        paper: start from ``PAPER_CONFIG`` (ResNet34, d_model 512, 480x640, K = 100).
        lr, lr_backbone (default: lr), weight_decay, grad_clip: AdamW and gradient-norm clipping.
        val_episodes: episodes held out for validation (0: none); val_samples: at most this many
            fixed validation start steps (evenly spaced).
        eval_every, ckpt_every, log_every: periods in steps.
        task: the task name saved in the checkpoint (default: the dataset's meta.json).
        gains: the servos the policy is meant to run on, saved in the checkpoint (a preset name or a
            mapping, :class:`~sril_trl.envs.control.ServoGains`; default: the dataset's ``"gains"``, i.e. the
            servos its demonstrations were recorded or re-simulated with, else ``"stock"``).
        device: torch device; progress: show a tqdm bar; resume: continue ``out/checkpoint.pt``.
        threads: torch intra-op threads while training (``torch.set_num_threads``; default: the current
            count, ``sril`` sets 1). The count is saved in the checkpoint and reused on ``resume``, since a
            bit-exact resume needs the same one (a different explicit value is used with a warning).
    """

    data: Any = None
    preset: str = "sril"
    obs: str = "state"
    out: str = "runs/train"
    steps: int = 2000
    batch_size: int = 8
    lr: float = 1e-4
    lr_backbone: float | None = None
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    chunk_size: int | None = None
    d_model: int | None = None
    policy: dict = field(default_factory=dict)
    paper: bool = False
    val_episodes: int = 1
    val_samples: int = 256
    eval_every: int = 200
    ckpt_every: int = 500
    log_every: int = 20
    seed: int = 0
    task: str | None = None
    gains: Any = None
    device: str = "cpu"
    progress: bool = True
    resume: bool = False
    threads: int | None = None

    def policy_kwargs(self) -> dict:
        kwargs = dict(PAPER_CONFIG) if self.paper else {}
        kwargs.update(obs=self.obs)
        kwargs.setdefault("chunk_size", 100)
        kwargs.setdefault("d_model", 256)
        if self.chunk_size is not None:
            kwargs["chunk_size"] = self.chunk_size
        if self.d_model is not None:
            kwargs["d_model"] = self.d_model
        kwargs.update(self.policy)
        return kwargs

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if not isinstance(d["data"], (str, os.PathLike, type(None))):
            d["data"] = f"<in-memory {type(d['data']).__name__}>"
        elif d["data"] is not None:
            d["data"] = str(d["data"])
        d["policy"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["policy"].items()}
        if isinstance(d["gains"], ServoGains):
            d["gains"] = d["gains"].to_dict()
        return d


# -- data ---------------------------------------------------------------------------------------------


def episode_segments(data: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """(segment id, flat index of the segment's last step) of each step of flat TED ``data``.

    A segment is a run of consecutive steps of one episode: it ends where ``episode`` changes or
    ``("next", "done")`` is set, so chunks never cross episodes, as ActionChunkTransform's done cut.
    """
    episode = data.get(keys.EPISODE, None)
    if episode is None:
        raise KeyError(f"the dataset has no {keys.EPISODE!r} entry (int64 [N] episode index per step)")
    episode = episode.reshape(-1)
    n = episode.shape[0]
    new = torch.ones(n, dtype=torch.bool)
    new[1:] = episode[1:] != episode[:-1]
    done = data.get(("next", "done"), None)
    if done is not None:
        new[1:] |= done.reshape(n)[:-1].bool()
    seg = new.long().cumsum(0) - 1
    first = new.nonzero().squeeze(-1)
    last = torch.cat([first[1:] - 1, torch.tensor([n - 1])])
    return seg, last[seg]


class ChunkDataset:
    """Samples (observation at step t, target chunk t..t+K-1, ``action_is_pad``) from flat TED steps.

    Only the observation rows of the sampled start steps are read (a memory-mapped dataset's images
    stay on disk); the targets ([N, C] floats) are held in memory. A
    ``SliceSampler`` + ``ActionChunkTransform`` pipeline would read all K observations (images) of
    every slice and build K chunks per slice (O(B K^2 C)) to use one, and by default never starts a
    slice in an episode's last K-1 steps (the padded chunks); gathering the first chunk directly is
    O(B K C) with ActionChunkTransform's semantics.

    Args:
        data: flat TED tensordict [N] (may be memory-mapped).
        starts: flat indices of the steps that may start a sample (e.g. the training episodes).
        chunk_size: K.
        target_keys: per-step targets concatenated into the chunk (``action`` [, ``action_qvel``]).
        obs_keys: observation entries to return.

    Examples:
        >>> import torch
        >>> from sril_trl.data.synthetic import synthetic_dataset
        >>> data = synthetic_dataset([3, 4])
        >>> ds = ChunkDataset(data, torch.arange(7), chunk_size=3, target_keys=["action"],
        ...                   obs_keys=[("observation", "qpos")])
        >>> ds.get(torch.tensor([1, 3]))["action_is_pad"]
        tensor([[False, False,  True],
                [False, False, False]])
    """

    def __init__(self, data: TensorDictBase, starts: torch.Tensor, *, chunk_size: int,
                 target_keys: Sequence[NestedKey], obs_keys: Sequence[NestedKey]) -> None:
        self.chunk_size = int(chunk_size)
        self.starts = torch.as_tensor(starts, dtype=torch.long)
        _, self.seg_last = episode_segments(data)
        self.targets = torch.cat([torch.as_tensor(data.get(k)).float().reshape(data.shape[0], -1)
                                  for k in target_keys], -1)
        self.obs = data.select(*obs_keys)

    def __len__(self) -> int:
        return self.starts.numel()

    def get(self, index: torch.Tensor) -> TensorDict:
        """The samples starting at the flat step indices ``index`` [B]."""
        index = torch.as_tensor(index, dtype=torch.long)
        steps = index[:, None] + torch.arange(self.chunk_size)
        last = self.seg_last[index][:, None]
        batch = self.obs[index]  # plain tensors, also from a memory-mapped dataset
        batch.set(keys.ACTION_CHUNK_KEY, self.targets[torch.minimum(steps, last)])
        batch.set(keys.ACTION_IS_PAD_KEY, steps > last)
        return batch

    def sample(self, batch_size: int, generator: torch.Generator) -> TensorDict:
        pick = torch.randint(len(self), (batch_size,), generator=generator)
        return self.get(self.starts[pick])


def _load_source(data) -> tuple[TensorDictBase, dict, str | None]:
    """(flat steps, meta, data dir) of a dataset dir, a replay buffer or a flat tensordict."""
    if isinstance(data, TensorDictBase):
        return data, {}, None
    if data is None:
        raise ValueError("TrainConfig.data is required: a dataset directory or a flat TED tensordict")
    if isinstance(data, ReplayBuffer):
        return data.storage[: len(data.storage)], {}, None
    path = Path(data)
    if not path.is_dir():
        raise FileNotFoundError(f"dataset directory {str(path)!r} does not exist")
    try:
        from sril_trl.data import load_demos, load_meta
    except ImportError as err:
        raise ImportError(f"reading a dataset directory needs sril_trl.data.load_demos/load_meta: {err}") from err
    rb = load_demos(path)
    meta = dict(load_meta(path) or {})
    # the stored steps, bypassing any sample-path transform of the buffer
    return rb.storage[: len(rb.storage)], meta, str(path)


def _check_dataset(data: TensorDictBase, policy_kwargs: dict, preset: str) -> None:
    if data.batch_dims != 1:
        raise ValueError(f"the dataset must be flat steps (batch_dims 1), got batch_size {tuple(data.batch_size)}")
    needed = [keys.ACTION_KEY] + ([keys.ACTION_QVEL] if preset == "sril" else [])
    for key in needed:
        if data.get(key, None) is None:
            raise KeyError(f"preset={preset!r} trains on {key!r} targets but the dataset has no such entry")
    if policy_kwargs["obs"] == "pixels":
        images = data.get(keys.IMAGE_KEY, None)
        cams = list(policy_kwargs.get("cameras", ("top",)))
        if images is None:
            raise ValueError(
                f"obs='pixels' trains on images {keys.IMAGE_KEY} but the dataset has none "
                "(recorded with obs='state'?); train with obs='state' or record with images"
            )
        missing = [c for c in cams if c not in images.keys()]
        if missing:
            raise ValueError(f"cameras {missing} not in the dataset (it has {sorted(images.keys())})")


def check_finite(data: TensorDictBase) -> None:
    """Raise :class:`~sril_trl.errors.NonFiniteError` naming the first floating entry of flat steps ``data``
    holding NaN/inf, with its step and episode.

    Examples:
        >>> from sril_trl.data.synthetic import synthetic_dataset
        >>> data = synthetic_dataset([3, 4])
        >>> data["action"][5, 2] = float("nan")
        >>> check_finite(data)
        Traceback (most recent call last):
        ...
        sril_trl.errors.NonFiniteError: the dataset has NaN/inf in 'action': 1 step(s), the first at flat step 5 (episode 1, its step 2); fix or re-record the data
    """
    n = data.shape[0]
    episode = data.get(keys.EPISODE, None)
    for key in data.keys(include_nested=True, leaves_only=True):
        value = data.get(key)
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            continue
        bad = ~torch.isfinite(value.reshape(n, -1)).all(-1)
        if bool(bad.any()):
            first = int(bad.nonzero()[0])
            where = f"flat step {first}"
            if episode is not None:
                ep = episode.reshape(-1)
                start = int((ep[:first] != ep[first]).nonzero().max()) + 1 if bool((ep[:first] != ep[first]).any()) else 0
                where += f" (episode {int(ep[first])}, its step {first - start})"
            name = "/".join(key) if isinstance(key, tuple) else key
            raise NonFiniteError(
                f"the dataset has NaN/inf in {name!r}: {int(bad.sum())} step(s), the first at {where}; "
                "fix or re-record the data"
            )


def _split_episodes(data: TensorDictBase, val_episodes: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    episode = data.get(keys.EPISODE).reshape(-1)
    ids = episode.unique()
    if val_episodes < 0 or val_episodes >= ids.numel():
        raise ValueError(
            f"val_episodes must be in [0, {ids.numel() - 1}] for {ids.numel()} episodes, got {val_episodes}"
        )
    perm = torch.randperm(ids.numel(), generator=torch.Generator().manual_seed(seed))
    val_ids = ids[perm[:val_episodes]]
    is_val = torch.isin(episode, val_ids)
    return (~is_val).nonzero().squeeze(-1), is_val.nonzero().squeeze(-1)


# -- training -----------------------------------------------------------------------------------------


def _optimizer(policy: ChunkPolicy, cfg: TrainConfig) -> torch.optim.Optimizer:
    backbone, rest = [], []
    for name, p in policy.named_parameters():
        if p.requires_grad:
            (backbone if ".backbone." in f".{name}" else rest).append(p)
    groups = [{"params": rest, "lr": cfg.lr}]
    if backbone:
        groups.append({"params": backbone, "lr": cfg.lr if cfg.lr_backbone is None else cfg.lr_backbone})
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


@torch.no_grad()
def _validate(loss_module, dataset: ChunkDataset, index: torch.Tensor, batch_size: int, device,
              rank: int = 0, world: int = 1) -> dict:
    """Mean validation losses; with ``world`` ranks each takes every ``world``-th batch and the sums are
    combined, so the result is the single-process one (up to the order of the float sums)."""
    policy = loss_module.actor_network
    was_training = policy.training
    policy.eval()
    sums, count = {}, 0
    for j, i in enumerate(range(0, index.numel(), batch_size)):
        if j % world != rank:
            continue
        idx = index[i : i + batch_size]
        out = loss_module(dataset.get(idx).to(device))
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v) * idx.numel()
        count += idx.numel()
    if world > 1:
        parts, sums, count = distributed.all_gather((sums, count)), {}, 0
        for part_sums, part_count in parts:
            for k, v in part_sums.items():
                sums[k] = sums.get(k, 0.0) + v
            count += part_count
    policy.train(was_training)
    return {("loss" if k in TOTAL_LOSS_KEYS else k): v / count for k, v in sums.items()}


#: policy kwargs that only change how a trained policy samples: a resumed run may change them
INFERENCE_ONLY_KWARGS = ("sampler", "inference_steps")


def _check_resume(cfg: TrainConfig, policy_kwargs: dict, saved_config: dict) -> None:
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


def train(config: TrainConfig | dict, *, data=None) -> Path:
    """Train a chunk policy; returns the path of the final ``RUN/checkpoint.pt``.

    The run directory is locked while training (``RUN.lock``, :func:`~sril_trl.data.lock.output_lock`).
    The dataset is checked first: its files against their recorded sizes (read-only), its floating entries
    for NaN/inf (:func:`check_finite`), its task against ``config.task``; a non-finite loss stops training
    with :class:`~sril_trl.errors.NonFiniteError` naming the step.

    Threads: ``sril train`` runs with ``torch.set_num_threads(1)`` (its ``--threads`` default); from Python
    the current ``torch.get_num_threads()`` is used unless ``config.threads`` is given. The count is saved in
    the checkpoint and reused by ``resume`` (results are bit-exact only with the same count).

    Args:
        config: a :class:`TrainConfig` or a dict of its fields.
        data: overrides ``config.data`` (a dataset dir or a flat TED tensordict).
    """
    cfg = TrainConfig(**config) if isinstance(config, dict) else dataclasses.replace(config)
    if data is not None:
        cfg.data = data
    if distributed.world_size() > 1:
        cfg = _rank0_config(cfg)
    threads_before = torch.get_num_threads()
    try:
        with contextlib.ExitStack() as stack:
            # one writer: rank 0 holds the run's lock (every rank fails if it cannot)
            distributed.run_on_main(lambda: stack.enter_context(output_lock(cfg.out)) and None)
            return _train(cfg)
    finally:
        torch.set_num_threads(threads_before)


def _rank0_config(cfg: TrainConfig) -> TrainConfig:
    """Every rank trains rank 0's config (its ``--resume`` read the run's settings, which other nodes may not
    have); an in-memory dataset stays each rank's own."""
    in_memory = not isinstance(cfg.data, (str, os.PathLike, type(None)))
    shared = distributed.broadcast_from_main(dataclasses.replace(cfg, data=None) if in_memory else cfg)
    return dataclasses.replace(shared, data=cfg.data) if in_memory else shared


def _restore_rng(rng: dict, gen: torch.Generator, seed: int, rank: int, step: int) -> None:
    """Rank ``rank`` continues its saved sampler and torch streams; a rank the checkpoint has none for (resumed
    with more ranks than it was saved with) starts fresh ones seeded from (seed, rank, step)."""
    saved = [{"sampler": rng["sampler"], "torch": rng["torch"]}, *rng.get("ranks", [])]
    if rank < len(saved):
        gen.set_state(saved[rank]["sampler"])
        torch.set_rng_state(saved[rank]["torch"])
    else:
        gen.manual_seed(distributed.rank_seed(seed, rank, "sampler", step))
        torch.manual_seed(distributed.rank_seed(seed, rank, "torch", step))


def _mean_over_ranks(loss: torch.Tensor, loss_td: TensorDictBase) -> dict:
    """The total loss and the ACT loss parts, averaged over the ranks (one small all-reduce)."""
    names = ["loss"] + [k for k in ("loss_reconstruction", "loss_kl") if k in loss_td.keys()]
    values = torch.stack([loss.detach(), *(loss_td[k].detach() for k in names[1:])]).double()
    return dict(zip(names, distributed.all_reduce_mean(values).tolist()))


def _train(cfg: TrainConfig) -> Path:
    if cfg.preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {cfg.preset!r}")
    for name in ("steps", "batch_size", "eval_every", "ckpt_every", "log_every", "val_samples"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    out = Path(cfg.out)
    ckpt_path = out / CHECKPOINT_NAME
    world, rank = distributed.world_size(), distributed.rank()
    main = rank == 0

    def find_checkpoint():
        if ckpt_path.exists():
            if not cfg.resume:
                raise FileExistsError(f"{str(ckpt_path)!r} exists: pass resume=True (--resume) or another out dir")
            return load_checkpoint(ckpt_path)
        if cfg.resume:
            logger.warning("resume: no checkpoint in %s, starting from scratch", out)
        return None

    # rank 0 reads the run directory (the only rank that writes it) and sends the checkpoint to the others
    resumed = distributed.run_on_main(find_checkpoint)
    saved_threads = (resumed or {}).get("train_config", {}).get("threads") if resumed is not None else None
    if cfg.threads is None:
        cfg.threads = int(saved_threads or torch.get_num_threads())
    elif saved_threads is not None and int(saved_threads) != cfg.threads:
        logger.warning("resume: %s was trained with %d threads, continuing with %d: the result will not be "
                       "bit-identical to an uninterrupted run", out, saved_threads, cfg.threads)
    if cfg.threads < 1:
        raise ValueError(f"threads must be >= 1, got {cfg.threads}")
    torch.set_num_threads(cfg.threads)

    flat, meta, data_dir = _load_source(cfg.data)
    policy_kwargs = cfg.policy_kwargs()
    if cfg.obs == "pixels" and meta.get("cameras") and "cameras" not in policy_kwargs:
        policy_kwargs["cameras"] = list(meta["cameras"])
    _check_dataset(flat, policy_kwargs, cfg.preset)
    check_finite(flat)
    if resumed is not None:
        _check_resume(cfg, policy_kwargs, resumed["config"])
    data_task = meta.get("task")
    if cfg.task is not None and data_task is not None and cfg.task != data_task:
        raise ValueError(
            f"task {cfg.task!r} does not match the dataset's: {data_dir} holds demos of {data_task!r} "
            "(the dataset's task decides; leave task unset)"
        )
    task = cfg.task or data_task
    if resumed is not None and resumed.get("task") is not None and task is not None and resumed["task"] != task:
        raise ValueError(f"resume: {ckpt_path} was trained for task {resumed['task']!r}, the data is {task!r}")
    gains = ServoGains.resolve(cfg.gains if cfg.gains is not None else meta.get("gains"))

    train_idx, val_idx = _split_episodes(flat, cfg.val_episodes, cfg.seed)
    seg, seg_last = episode_segments(flat)
    longest = int((seg_last - torch.arange(seg.numel())).max()) + 1
    chunk_size = policy_kwargs["chunk_size"]
    if chunk_size > longest:
        raise ValueError(
            f"chunk_size={chunk_size} is longer than every episode (the longest has {longest} steps); "
            "use a chunk_size <= the episode length"
        )

    device = distributed.rank_device(cfg.device)
    torch.manual_seed(cfg.seed)
    if resumed is not None:
        sampling = {k: policy_kwargs[k] for k in INFERENCE_ONLY_KWARGS if policy_kwargs.get(k) is not None}
        policy = make_policy(**{**resumed["config"], **sampling}, stats=TensorDict(resumed["stats"]))
        policy.load_state_dict(resumed["state_dict"])
    else:
        stat_keys = [k for k in (*TARGET_KEYS, *STATE_KEYS) if flat.get(k, None) is not None]
        stats = compute_stats(flat.select(*stat_keys)[train_idx].to_tensordict())
        policy = make_policy(cfg.preset, **policy_kwargs, stats=stats, task=task)
    policy = policy.to(device).train()
    loss_module = make_loss(policy)
    optim = _optimizer(policy, cfg)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    if rank > 0:  # each rank draws its own batches and dropout masks; rank 0 keeps the single-process streams
        gen.manual_seed(distributed.rank_seed(cfg.seed, rank, "sampler"))
        torch.manual_seed(distributed.rank_seed(cfg.seed, rank, "torch"))
    step = 0
    log = {"train": [], "val": []}
    best = math.inf
    if resumed is not None:
        optim.load_state_dict(resumed["optimizer"])
        step = int(resumed["step"])
        _restore_rng(resumed["rng"], gen, cfg.seed, rank, step)
        best = float(resumed.get("best_val", math.inf))
        if main and (out / "log.json").exists():
            old = json.loads((out / "log.json").read_text())
            log = {k: [e for e in old.get(k, []) if e["step"] <= step] for k in ("train", "val")}
        if main:
            logger.info("resumed %s at step %d", ckpt_path, step)
    # gradients averaged over the ranks in backward (DDP); one process computes the loss directly
    forward = loss_module if world == 1 else distributed.DataParallelLoss(loss_module, device)
    if world > 1:
        log["distributed"] = {"world_size": world, "backend": distributed.backend_for(device),
                              "batch_size_per_rank": cfg.batch_size, "effective_batch_size": world * cfg.batch_size}
        if main:
            logger.info("data-parallel training on %d ranks (%s): batch %d per rank, effective batch %d x %d = %d",
                        world, distributed.backend_for(device), cfg.batch_size, world, cfg.batch_size,
                        world * cfg.batch_size)

    targets = [keys.ACTION_KEY, keys.ACTION_QVEL] if cfg.preset == "sril" else [keys.ACTION_KEY]
    dataset = ChunkDataset(flat, train_idx, chunk_size=chunk_size, target_keys=targets, obs_keys=policy.in_keys)
    if val_idx.numel() > cfg.val_samples:
        val_idx = val_idx[torch.linspace(0, val_idx.numel() - 1, cfg.val_samples).round().long()]
    if main:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(cfg.to_json(), out / "config.json")

    def checkpoint(path: Path, resumable: bool = True) -> None:
        """Rank 0 writes; a resumable checkpoint is collective (every rank's RNG streams, replica check)."""
        extra = dict(step=step, best_val=best, train_config=cfg.to_json(), data_dir=data_dir,
                     gains=gains.to_dict())
        if resumable:
            rng = {"sampler": gen.get_state(), "torch": torch.get_rng_state()}
            if world > 1:
                streams = distributed.gather_to_main(rng)
                prints = distributed.check_replicas(policy, step)
                log.setdefault("replicas", []).append({"step": step, "sha256": prints})
                rng = dict(streams[0], ranks=streams[1:]) if main else rng
                extra.update(world_size=world)
            extra.update(optimizer=optim.state_dict(), rng=rng)
        if main:
            save_checkpoint(policy_checkpoint(policy, **extra), path)

    def evaluate() -> None:
        nonlocal best
        if val_idx.numel() == 0:
            return
        val = _validate(loss_module, dataset, val_idx, cfg.batch_size, device, rank, world)
        log["val"].append({"step": step, **val})
        if val["loss"] < best:
            best = val["loss"]
            checkpoint(out / "best.pt", resumable=False)
        if main:
            atomic_write_json(log, out / "log.json")

    if resumed is None:
        evaluate()
    window: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    desc = "train" if world == 1 else f"train [{world} ranks x batch {cfg.batch_size} = {world * cfg.batch_size}]"
    bar = tqdm(total=cfg.steps, initial=step, desc=desc, disable=not cfg.progress or not main, dynamic_ncols=True)
    while step < cfg.steps:
        batch = dataset.sample(cfg.batch_size, gen).to(device)
        loss_td = forward(batch)
        loss = total_loss(loss_td)
        reduced = _mean_over_ranks(loss, loss_td) if world > 1 else None
        loss_value = loss.item() if reduced is None else reduced["loss"]
        if not math.isfinite(loss_value):
            raise NonFiniteError(
                f"training loss is {loss_value} at step {step + 1} of {out}; stopped (checkpoints written "
                "before it are kept); check the data, lower lr or grad_clip"
            )
        optim.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        optim.step()
        step += 1
        bar.update(1)
        window.setdefault("loss", []).append(loss_value)
        window.setdefault("grad_norm", []).append(float(grad_norm))
        for k in ("loss_reconstruction", "loss_kl"):
            if k in loss_td.keys():
                window.setdefault(k, []).append(float(loss_td[k]) if reduced is None else reduced[k])
        if step % cfg.log_every == 0 or step == cfg.steps:
            # samples of every rank: the effective batch is world x batch_size
            entry = {"step": step, **{k: sum(v) / len(v) for k, v in window.items()},
                     "samples_per_s": len(window["loss"]) * cfg.batch_size * world / (time.perf_counter() - t0)}
            log["train"].append(entry)
            bar.set_postfix(loss=f"{entry['loss']:.4f}")
            window, t0 = {}, time.perf_counter()
        if step % cfg.eval_every == 0 or step == cfg.steps:
            evaluate()
            bar.set_postfix(loss=f"{log['train'][-1]['loss']:.4f}" if log["train"] else None,
                            val=f"{best:.4f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            checkpoint(ckpt_path)
            if main:
                atomic_write_json(log, out / "log.json")
    bar.close()
    if main and resumed is not None and int(resumed["step"]) >= cfg.steps:
        logger.info("checkpoint already at step %d >= steps=%d, nothing to do", step, cfg.steps)
    if not distributed.run_on_main(ckpt_path.exists):
        checkpoint(ckpt_path)
    if main:
        atomic_write_json(log, out / "log.json")
    distributed.barrier()  # the checkpoint is written when train() returns, on every rank
    return ckpt_path


# -- open-loop execution ------------------------------------------------------------------------------


def _positions(chunk: torch.Tensor) -> torch.Tensor:
    return chunk[..., : keys.ACTION_DIM]


def rollout_open_loop(policy: ChunkPolicy, env, max_steps: int | None = None) -> dict:
    """Run one episode executing each predicted chunk open loop (one policy call every K steps).

    Built from torchrl's :class:`~torchrl.modules.tensordict_module.MultiStepActorWrapper` (the
    policy's first 14 chunk dims are the cached actions) on ``env`` plus an ``InitTracker``; when
    the env takes ``"skip_render"``, only the step before the next inference renders.

    Args:
        policy: a ChunkPolicy (used in eval mode, without gradients).
        env: an unbatched torchrl env with the observation keys the policy reads.
        max_steps: step limit (default: ``env.max_steps``).

    Returns:
        ``dict(success, steps, stage, policy_calls, rendered)`` (``rendered``: frames rendered, or
        None when the env has no ``"rendered"`` output).
    """
    from torchrl.envs import BatchSizeTransform, Compose, InitTracker, TransformedEnv
    from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

    if max_steps is None:
        max_steps = getattr(env, "max_steps", None)
        if max_steps is None:
            raise ValueError("max_steps is required: the env has no max_steps attribute")
    transforms = [] if "is_init" in env.observation_spec.keys() else [InitTracker()]
    if env.batch_size == ():
        # MultiStepActorWrapper indexes the tensordict with its [1]-shaped is_init: it needs a batch dim
        transforms.append(BatchSizeTransform(reshape_fn=lambda data: data.unsqueeze(0)))
    if transforms:
        env = TransformedEnv(env, Compose(*transforms), auto_unwrap=False)
    k = policy.chunk_size
    position_chunk = "action_chunk"
    actor = MultiStepActorWrapper(
        TensorDictSequential(policy, TensorDictModule(_positions, [keys.ACTION_CHUNK_KEY], [position_chunk])),
        n_steps=k, chunk_keys=[position_chunk], action_keys=[env.action_key],
    )
    modules = [actor]
    if keys.SKIP_RENDER in env.full_state_spec.keys(True, True):
        # counter = index + 1 of the cached action about to run; the K-th one's result feeds the next call
        modules.append(TensorDictModule(lambda c: c < k, [actor.counter_key], [keys.SKIP_RENDER]))
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            rollout = env.rollout(max_steps, policy=TensorDictSequential(*modules), break_when_any_done=True)
    finally:
        policy.train(was_training)
    nxt = rollout["next"]
    success = nxt.get(keys.SUCCESS, None)
    stage = nxt.get(keys.STAGE, None)
    rendered = nxt.get(keys.RENDERED, None)
    return {
        "success": bool(success.any()) if success is not None else False,
        "steps": int(rollout.shape[-1]),
        "stage": int(stage.max()) if stage is not None else None,
        "policy_calls": int((rollout[actor.counter_key] == 1).sum()),
        "rendered": int(rendered.sum()) if rendered is not None else None,
    }
