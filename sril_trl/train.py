"""Training of the chunk policies from recorded demonstrations.

``train(config)`` reads flat TED steps (a dataset dir from ``sril_trl.data.load_demos``, or an
in-memory tensordict such as ``synthetic_dataset``), holds out validation episodes, computes the
normalization stats on the training episodes, and optimizes the preset's loss with AdamW and
gradient clipping. ``RUN/checkpoint.pt`` is written atomically every ``ckpt_every`` steps and at
the end, ``RUN/best.pt`` at each new best validation loss, ``RUN/log.json`` holds the losses;
``resume=True`` continues from ``RUN/checkpoint.pt`` (weights, optimizer, step, RNG states), so
an interrupted run ends with the same weights as an uninterrupted one.

Batches (:class:`~sril_trl.data.chunks.ChunkDataset`): B start steps drawn uniformly over the training steps; each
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
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from sril_trl import distributed, keys
from sril_trl.data.chunks import ChunkDataset, check_finite, episode_segments
from sril_trl.data.demos import atomic_write_json, write_error
from sril_trl.versions import software_versions
from sril_trl.files.lock import output_lock
from sril_trl.errors import NonFiniteError, WriteError
from sril_trl.modules import (
    CHECKPOINT_NAME,
    TOTAL_LOSS_KEYS,
    ChunkPolicy,
    compute_stats,
    make_loss,
    make_policy,
    policy_checkpoint,
    save_checkpoint,
    total_loss,
)
from sril_trl.modules.config import PolicyConfig
from sril_trl.modules.normalization import STATE_KEYS, TARGET_KEYS
from sril_trl.train_config import TrainConfig
from sril_trl.train_setup import (INFERENCE_ONLY_KWARGS, TrainingData, check_config, find_checkpoint, load_data,
                                  set_threads)

#: ChunkDataset, episode_segments and check_finite live in sril_trl.data.chunks, TrainConfig in
#: sril_trl.train_config (re-exported here)
__all__ = ["TrainConfig", "ChunkDataset", "train", "episode_segments", "check_finite"]

logger = logging.getLogger(__name__)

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


def train(config: TrainConfig | dict, *, data=None) -> Path:
    """Train a chunk policy; returns the path of the final ``RUN/checkpoint.pt``.

    The run directory is locked while training (``RUN.lock``, :func:`~sril_trl.files.lock.output_lock`).
    The dataset is checked first: its metadata against its checksum and its files against their recorded sizes
    (read-only), its task (a known one, whose ``env_state`` and ``action`` sizes the data has,
    :func:`~sril_trl.data.integrity.check_task`) against ``config.task``, its floating entries for NaN/inf
    (:func:`check_finite`) and, on ``resume``, its identity against the checkpoint's (``data_fingerprint``:
    another dataset is refused unless ``config.allow_data_change``); a non-finite loss stops training with
    :class:`~sril_trl.errors.NonFiniteError` naming the step. A full disk is a
    :class:`~sril_trl.errors.WriteError` naming the file (the checkpoints written before it are kept).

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
    except WriteError:
        raise
    except OSError as err:  # a full disk anywhere else in the run directory: one line naming the file
        failure = write_error(err, err.filename or cfg.out, "the checkpoints written before it are kept")
        if failure is None:
            raise
        raise failure from None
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


def _mean_over_ranks(values: dict[str, float]) -> dict[str, float]:
    """``values`` (a log window's mean losses) averaged over the ranks: one small all-reduce."""
    names = sorted(values)
    reduced = distributed.all_reduce_mean(torch.tensor([values[k] for k in names], dtype=torch.float64))
    return dict(zip(names, reduced.tolist()))


def _non_finite(what: str, step: int, out: Path) -> str:
    return (f"{what} at step {step + 1} of {out}; stopped (checkpoints written before it are kept); check the "
            "data, lower lr or grad_clip")


class _TrainingRun:
    """One training on one rank: the policy, its loss and optimizer, the batch stream and the log.

    Set up from the checked data (a fresh policy, or the resumed checkpoint's weights, optimizer, step and RNG
    streams); :meth:`step` takes one optimizer step, :meth:`validate` the validation losses (and ``best.pt``),
    :meth:`save` a checkpoint. The order of every random draw is the single-process code's, so a resumed run
    ends with the weights of an uninterrupted one.
    """

    def __init__(self, cfg: TrainConfig, data: TrainingData, resumed: dict | None) -> None:
        self.cfg, self.data, self.resumed = cfg, data, resumed
        self.out = Path(cfg.out)
        self.world, self.rank = distributed.world_size(), distributed.rank()
        self.main = self.rank == 0
        self.device = distributed.rank_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.policy = self._policy().to(self.device).train()
        self.loss_module = make_loss(self.policy)
        self.optim = _optimizer(self.policy, cfg)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        if self.rank > 0:  # each rank draws its own batches and dropout masks; rank 0 keeps the single-process ones
            self.gen.manual_seed(distributed.rank_seed(cfg.seed, self.rank, "sampler"))
            torch.manual_seed(distributed.rank_seed(cfg.seed, self.rank, "torch"))
        self.step_count = 0
        self.log: dict = {"train": [], "val": []}
        self.best = math.inf
        if resumed is not None:
            self._restore(resumed)
        # gradients averaged over the ranks in backward (DDP); one process computes the loss directly
        self.forward = (self.loss_module if self.world == 1
                        else distributed.DataParallelLoss(self.loss_module, self.device))
        if self.world > 1:
            self._log_data_parallel()
        targets = [keys.ACTION_KEY, keys.ACTION_QVEL] if cfg.preset == "sril" else [keys.ACTION_KEY]
        self.dataset = ChunkDataset(data.flat, data.train_idx, chunk_size=data.policy_kwargs["chunk_size"],
                                    target_keys=targets, obs_keys=self.policy.in_keys)
        val_idx = data.val_idx
        if val_idx.numel() > cfg.val_samples:
            val_idx = val_idx[torch.linspace(0, val_idx.numel() - 1, cfg.val_samples).round().long()]
        self.val_idx = val_idx
        self.window: dict[str, list[float]] = {}
        if self.main:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write_json(cfg.to_json(), self.out / "config.json")

    def _policy(self) -> ChunkPolicy:
        data, resumed = self.data, self.resumed
        if resumed is not None:
            sampling = {k: data.policy_kwargs[k] for k in INFERENCE_ONLY_KWARGS
                        if data.policy_kwargs.get(k) is not None}
            stored = PolicyConfig.from_dict({**resumed["config"], **sampling})
            policy = make_policy(stored, stats=TensorDict(resumed["stats"]))
            policy.load_state_dict(resumed["state_dict"])
            return policy
        flat = data.flat
        stat_keys = [k for k in (*TARGET_KEYS, *STATE_KEYS) if flat.get(k, None) is not None]
        stats = compute_stats(flat.select(*stat_keys)[data.train_idx].to_tensordict())
        return make_policy(self.cfg.preset, **data.policy_kwargs, stats=stats, task=data.task)

    def _restore(self, resumed: dict) -> None:
        self.optim.load_state_dict(resumed["optimizer"])
        self.step_count = int(resumed["step"])
        _restore_rng(resumed["rng"], self.gen, self.cfg.seed, self.rank, self.step_count)
        self.best = float(resumed.get("best_val", math.inf))
        if self.main and (self.out / "log.json").exists():
            old = json.loads((self.out / "log.json").read_text())
            self.log = {k: [e for e in old.get(k, []) if e["step"] <= self.step_count] for k in ("train", "val")}
        if self.main:
            logger.info("resumed %s at step %d", self.out / CHECKPOINT_NAME, self.step_count)

    def _log_data_parallel(self) -> None:
        world, batch, backend = self.world, self.cfg.batch_size, distributed.backend_for(self.device)
        self.log["distributed"] = {"world_size": world, "backend": backend, "batch_size_per_rank": batch,
                                   "effective_batch_size": world * batch}
        if self.main:
            logger.info("data-parallel training on %d ranks (%s): batch %d per rank, effective batch %d x %d = %d",
                        world, backend, batch, world, batch, world * batch)

    def step(self) -> None:
        """One optimizer step on a fresh batch; its losses go to the current log window."""
        batch = self.dataset.sample(self.cfg.batch_size, self.gen).to(self.device)
        loss_td = self.forward(batch)
        loss = total_loss(loss_td)
        loss_value = loss.item()
        if self.world == 1 and not math.isfinite(loss_value):
            raise NonFiniteError(_non_finite(f"training loss is {loss_value}", self.step_count, self.out))
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.cfg.grad_clip))
        # data-parallel: the gradients are the ranks' average, so a non-finite loss on any rank makes the
        # gradient norm non-finite on every rank, and all stop at the same step (no extra collective per step)
        if self.world > 1 and not (math.isfinite(loss_value) and math.isfinite(grad_norm)):
            raise NonFiniteError(_non_finite(
                f"training loss {loss_value} / gradient norm {grad_norm} on rank {self.rank} (a rank's non-finite "
                "loss reaches every rank's gradients)", self.step_count, self.out))
        self.optim.step()
        self.step_count += 1
        self.window.setdefault("loss", []).append(loss_value)
        self.window.setdefault("grad_norm", []).append(grad_norm)
        for k in ("loss_reconstruction", "loss_kl"):
            if k in loss_td.keys():
                self.window.setdefault(k, []).append(float(loss_td[k]))

    def close_window(self, seconds: float) -> dict:
        """The log entry of the steps since the last one (mean losses, samples/s over ``seconds``)."""
        means = {k: sum(v) / len(v) for k, v in self.window.items()}
        if self.world > 1:  # the window's losses averaged over the ranks (grad_norm is the same on every rank)
            means.update(_mean_over_ranks({k: v for k, v in means.items() if k != "grad_norm"}))
        # samples of every rank: the effective batch is world x batch_size
        entry = {"step": self.step_count, **means,
                 "samples_per_s": len(self.window["loss"]) * self.cfg.batch_size * self.world / seconds}
        self.log["train"].append(entry)
        self.window = {}
        return entry

    def validate(self) -> None:
        """The validation losses into the log, ``best.pt`` at a new best (nothing without validation episodes)."""
        if self.val_idx.numel() == 0:
            return
        val = _validate(self.loss_module, self.dataset, self.val_idx, self.cfg.batch_size, self.device, self.rank,
                        self.world)
        self.log["val"].append({"step": self.step_count, **val})
        if val["loss"] < self.best:
            self.best = val["loss"]
            self.save(self.out / "best.pt", resumable=False)
        self.write_log()

    def save(self, path: Path, resumable: bool = True) -> None:
        """Rank 0 writes; a resumable checkpoint is collective (every rank's RNG streams, replica check)."""
        data = self.data
        extra = dict(step=self.step_count, best_val=self.best, train_config=self.cfg.to_json(),
                     data_dir=data.data_dir, data_fingerprint=data.fingerprint, gains=data.gains.to_dict(),
                     train_data=data.train_data, software=software_versions())
        if resumable:
            rng = {"sampler": self.gen.get_state(), "torch": torch.get_rng_state()}
            if self.world > 1:
                streams = distributed.gather_to_main(rng)
                prints = distributed.check_replicas(self.policy, self.step_count)
                self.log.setdefault("replicas", []).append({"step": self.step_count, "sha256": prints})
                rng = dict(streams[0], ranks=streams[1:]) if self.main else rng
                extra.update(world_size=self.world)
            extra.update(optimizer=self.optim.state_dict(), rng=rng)
        if self.main:
            save_checkpoint(policy_checkpoint(self.policy, **extra), path)

    def save_curve_point(self) -> None:
        """A learning-curve point: the weights now as their own run folder ``RUN/steps/<step>``."""
        folder = self.out / "steps" / str(self.step_count)
        self.save(folder / CHECKPOINT_NAME, resumable=False)
        if self.main:
            atomic_write_json(self.cfg.to_json(), folder / "config.json")

    def write_log(self) -> None:
        if self.main:
            atomic_write_json(self.log, self.out / "log.json")


def _train(cfg: TrainConfig) -> Path:
    check_config(cfg)
    ckpt_path = Path(cfg.out) / CHECKPOINT_NAME
    # rank 0 reads the run directory (the only rank that writes it) and sends the checkpoint to the others
    resumed = distributed.run_on_main(lambda: find_checkpoint(cfg))
    set_threads(cfg, resumed)
    run = _TrainingRun(cfg, load_data(cfg, resumed), resumed)
    if resumed is None:
        run.validate()
    world = run.world
    desc = "train" if world == 1 else f"train [{world} ranks x batch {cfg.batch_size} = {world * cfg.batch_size}]"
    bar = tqdm(total=cfg.steps, initial=run.step_count, desc=desc, disable=not cfg.progress or not run.main,
               dynamic_ncols=True)
    save_at = set(cfg.save_at)
    t0 = time.perf_counter()
    while run.step_count < cfg.steps:
        run.step()
        step = run.step_count
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            entry = run.close_window(time.perf_counter() - t0)
            bar.set_postfix(loss=f"{entry['loss']:.4f}")
            t0 = time.perf_counter()
        if step % cfg.eval_every == 0 or step == cfg.steps:
            run.validate()
            bar.set_postfix(loss=f"{run.log['train'][-1]['loss']:.4f}" if run.log["train"] else None,
                            val=f"{run.best:.4f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            run.save(ckpt_path)
            run.write_log()
        if step in save_at:
            run.save_curve_point()
    bar.close()
    if run.main and resumed is not None and int(resumed["step"]) >= cfg.steps:
        logger.info("checkpoint already at step %d >= steps=%d, nothing to do", run.step_count, cfg.steps)
    if not distributed.run_on_main(ckpt_path.exists):
        run.save(ckpt_path)
    run.write_log()
    distributed.barrier()  # the checkpoint is written when train() returns, on every rank
    return ckpt_path
