"""The benchmark's checkpoints: where each one lives, training one, and training several side by side.

A :class:`CheckpointJob` names one checkpoint of a :class:`~sril_trl.evaluation.bench.BenchConfig` (task,
preset, training seed, dataset, name tag); :func:`train_checkpoint` trains it into
``<cache>/<name>/runs/<task>/<preset>[_<tag>]_s<seed>`` unless its ``done.json`` is there (an interrupted
training resumes from its ``checkpoint.pt``). :func:`train_checkpoints` trains a list of them ``processes`` at a
time, each in its own spawned process with the caller's torch thread count, so a checkpoint is the same tensors
whether it was trained alone or beside others (``sril bench --train-jobs N``). As with any spawned process, a
script that calls it with ``processes`` > 1 needs the ``if __name__ == "__main__":`` guard. Ctrl-C or a ``kill`` of
the caller (SIGTERM) stops every training it started (each resumes from its ``checkpoint.pt`` on the next run);
only a ``kill -9`` of the caller leaves them running to their end.

Examples:
    >>> from sril_trl.evaluation.bench import BenchConfig
    >>> from sril_trl.evaluation.bench_checkpoints import CheckpointJob, checkpoint_dir
    >>> cfg = BenchConfig(name="b", cache="runs/bench")
    >>> str(checkpoint_dir(cfg, CheckpointJob("transfer_cube", "act", 1, "data", tag="stride3_high")))
    'runs/bench/b/runs/transfer_cube/act_stride3_high_s1'
"""
from __future__ import annotations

import logging
import multiprocessing
import time
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from sril_trl.data.demos import atomic_write_json
from sril_trl.launcher import sigterm_as_interrupt

__all__ = ["CheckpointJob", "DIFFUSION_OVERRIDES", "checkpoint_dir", "train_checkpoint", "train_checkpoints"]

logger = logging.getLogger(__name__)

#: the TrainConfig fields ``BenchConfig.diffusion`` may override ("policy" is merged into ``policy``)
DIFFUSION_OVERRIDES = ("steps", "batch_size", "lr", "chunk_size", "d_model", "weight_decay", "grad_clip",
                       "eval_every", "ckpt_every", "policy")


@dataclass(frozen=True)
class CheckpointJob:
    """One checkpoint of a bench: ``preset`` trained with ``seed`` on the dataset at ``data``; ``tag`` names the
    demo acceleration in the run folder ("" for the raw demos)."""

    task: str
    preset: str
    seed: int
    data: Path | str
    tag: str = ""


def checkpoint_dir(cfg, job: CheckpointJob) -> Path:
    """The run folder of ``job`` under ``cfg.work``."""
    name = f"{job.preset}_{job.tag}_s{job.seed}" if job.tag else f"{job.preset}_s{job.seed}"
    return cfg.work / "runs" / job.task / name


def _done(run: Path) -> bool:
    return (run / "done.json").exists()


def train_checkpoint(cfg, job: CheckpointJob, progress: bool = True) -> Path:
    """Train ``job`` with the bench's settings (``cfg.diffusion`` overrides them for the diffusion preset)
    unless it is done; returns its run folder."""
    from sril_trl.modules.config import preset_settings
    from sril_trl.train import TrainConfig, train

    run = checkpoint_dir(cfg, job)
    if not _done(run):
        overrides = dict(cfg.diffusion) if job.preset == "diffusion" else {}
        pixels = {"cameras": list(cfg.cameras), "image_size": list(cfg.image_size)} if cfg.obs == "pixels" else {}
        # the bench's shared settings, less the other presets' (e.g. ACT's kl_weight for a sril checkpoint)
        policy = preset_settings(job.preset, {**cfg.policy, **overrides.pop("policy", {}), **pixels})
        settings = dict(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, chunk_size=cfg.chunk_size,
                        d_model=cfg.d_model)
        train(TrainConfig(
            data=str(job.data), preset=job.preset, obs=cfg.obs, out=str(run), **{**settings, **overrides},
            policy=policy, seed=job.seed, task=job.task, resume=(run / "checkpoint.pt").exists(),
            progress=progress,
        ))
        atomic_write_json({"finished": time.strftime("%Y-%m-%dT%H:%M:%S")}, run / "done.json")
    return run


def _train_in_process(cfg, job: CheckpointJob, threads: int, log_level: int) -> str:
    """A worker of :func:`train_checkpoints` (spawned: a fresh interpreter without the caller's logging)."""
    logging.basicConfig(format="%(levelname)s %(name)s: %(message)s")  # as the CLI does
    logging.getLogger("sril_trl").setLevel(log_level)
    torch.set_num_threads(threads)
    start = time.monotonic()
    run = train_checkpoint(cfg, job, progress=False)
    logger.info("trained %s in %.0f s", run, time.monotonic() - start)
    return str(run)


def train_checkpoints(cfg, jobs: list[CheckpointJob], processes: int) -> list[Path]:
    """Train the ``jobs`` that are not done yet, ``processes`` at a time (1: one after the other, here);
    returns every job's run folder. The first failure stops the rest and is raised here."""
    runs = [checkpoint_dir(cfg, job) for job in jobs]
    todo = [job for job, run in zip(jobs, runs) if not _done(run)]
    if processes <= 1 or len(todo) <= 1:
        for job in todo:
            train_checkpoint(cfg, job)
        return runs
    processes = min(processes, len(todo))
    threads = torch.get_num_threads()
    logger.info("training %d checkpoints, %d at a time (%d torch thread(s) each)", len(todo), processes, threads)
    level = logging.getLogger("sril_trl").getEffectiveLevel()
    context = multiprocessing.get_context("spawn")  # fork is unsafe once torch's thread pools exist
    pool = ProcessPoolExecutor(max_workers=processes, mp_context=context)
    try:
        with sigterm_as_interrupt(), tqdm(total=len(todo), desc="train checkpoints", unit="ckpt") as bar:
            pending = {pool.submit(_train_in_process, cfg, job, threads, level) for job in todo}
            while pending:
                finished, pending = wait(pending, return_when=FIRST_EXCEPTION)
                for future in finished:
                    future.result()  # re-raises the worker's exception
                    bar.update(1)
    except BaseException:
        # the other trainings stop too (each resumes from its checkpoint.pt on the next run)
        for process in list(getattr(pool, "_processes", {}).values()):
            process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return runs
