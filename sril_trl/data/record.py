"""Record scripted demonstrations into an on-disk dataset, resumably.

Each attempt ``j`` draws its object poses from seed ``seed + j``; a replay that fails is discarded (ACT's
rule), so ``episodes`` successful demos take ``attempts >= episodes`` tries. Finished episodes are kept in
``<out>.partial/`` as they come; an interrupted run resumes from there, and the dataset itself appears at
``<out>`` only when complete. A recording holds the lock ``<out>.lock`` (:func:`~sril_trl.files.lock.output_lock`):
a second writer of the same ``out`` is refused. Resuming with fewer ``episodes`` than the partial folder
holds keeps the first ``episodes`` ones: the metadata (seeds, attempts, failed seeds, success rate) then
describes the attempts up to the last kept episode only.

A full disk stops the recording with a :class:`~sril_trl.errors.WriteError` naming the file: the episode
being written is removed, the ones kept in ``<out>.partial/`` stay (the same command resumes once space is
freed), the lock is released. Every file is allocated before it is written through a memory map, so a full
disk is never a SIGBUS; temporary folders of ``out`` left by a killed run are removed when a run starts.

Examples:
    >>> import tempfile, os
    >>> from sril_trl.data import load_meta, record_demos
    >>> out = os.path.join(tempfile.mkdtemp(), "cube")
    >>> meta = record_demos("transfer_cube", 2, out, seed=0, progress=False)
    >>> meta["episodes"], meta["expert_success_rate"], load_meta(out)["task"]
    (2, 1.0, 'transfer_cube')
"""
from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from sril_trl import keys
from sril_trl.data.demos import atomic_write_json, save_demos, write_error, write_memmap
from sril_trl.files.lock import output_lock, remove_orphans
from sril_trl.errors import WriteError
from sril_trl.versions import software_versions

__all__ = ["record_demos"]

logger = logging.getLogger(__name__)

PROGRESS_FILE = "progress.json"


def _config(task, obs, cameras, image_size, seed, max_steps, gains) -> dict:
    return {
        "task": task,
        "obs": obs,
        "cameras": list(cameras) if obs == "pixels" else [],
        "image_size": list(image_size),
        "seed": seed,
        "max_steps": max_steps,
        "dt": keys.DT,
        "control": "joint",
        "gains": gains.to_dict(),
    }


def record_demos(
    task: str,
    episodes: int,
    out: str | os.PathLike,
    *,
    obs: str = "state",
    cameras: Sequence[str] = ("top",),
    image_size: tuple[int, int] = (480, 640),
    seed: int = 0,
    max_steps: int | None = None,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    gains="stock",
) -> dict:
    """Record ``episodes`` successful scripted demos of ``task`` into the dataset ``out``, replayed on the
    servos ``gains`` (a preset name or a mapping, :class:`~sril_trl.envs.control.ServoGains`; recorded in
    the metadata as ``"gains"``).

    Returns the dataset metadata (also in ``out/meta.json``), with the expert success rate
    ``episodes / attempts`` and the seeds kept. Pixel datasets store images for the root observation
    only (the ``next`` images of step t are the root images of step t + 1).
    """
    from sril_trl.envs import ServoGains, get_task

    gains = ServoGains.resolve(gains)
    get_task(task)  # unknown task: fail before anything is written
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    out = Path(out)
    with output_lock(out):
        return _record(task, episodes, out, obs=obs, cameras=cameras, image_size=image_size, seed=seed,
                       max_steps=max_steps, max_attempts=max_attempts, overwrite=overwrite, progress=progress,
                       gains=gains)


def _record(task, episodes, out: Path, *, obs, cameras, image_size, seed, max_steps, max_attempts, overwrite,
            progress, gains) -> dict:
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    remove_orphans(out, (".writing", ".old"), unowned_age=0)  # left by a killed run (this one holds the lock)
    config = _config(task, obs, cameras, image_size, seed, max_steps, gains)
    max_attempts = max_attempts or 2 * episodes + 10
    partial = out.with_name(out.name + ".partial")
    progress_file = partial / PROGRESS_FILE
    state = {"config": config, "attempts": 0, "kept_seeds": [], "failed_seeds": []}
    if progress_file.exists():
        saved = json.loads(progress_file.read_text())
        if saved["config"] != config:
            raise ValueError(
                f"{partial} holds an interrupted recording with another configuration "
                f"({saved['config']}); remove it or record with the same options"
            )
        state = saved
        logger.info("resuming %s: %d episodes kept after %d attempts", out, len(state["kept_seeds"]), state["attempts"])
    try:
        return _record_episodes(task, episodes, out, partial, state, seed=seed, obs=obs, cameras=cameras,
                                image_size=image_size, max_steps=max_steps, max_attempts=max_attempts,
                                overwrite=overwrite, progress=progress, gains=gains)
    except OSError as err:
        failure = err if isinstance(err, WriteError) else write_error(err, partial, "nothing half-written was kept")
        if failure is None:
            raise
        try:  # the episodes a resume finds
            kept = len(json.loads(progress_file.read_text())["kept_seeds"])
        except (OSError, ValueError, KeyError, TypeError):
            kept = 0
        raise WriteError(f"{failure}; {partial} keeps the {kept} episode(s) recorded so far: free some space and run "
                         "the same command to resume") from None


def write_partial_episode(episode: TensorDictBase, partial: Path, index: int) -> Path:
    """Write one finished episode of a resumable recording as ``partial/ep_<index>`` (its ``next`` images, the
    root images of the step after, dropped): written beside, then renamed, so a killed writer leaves no
    half-written episode; a full disk is one :class:`~sril_trl.errors.WriteError` line naming the file."""
    episode.pop(("next", "observation", "image"), None)
    final, tmp = partial / f"ep_{index:05d}", partial / f".ep_{index:05d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(final, ignore_errors=True)
    try:
        write_memmap(episode, tmp)
        os.replace(tmp, final)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        failure = write_error(err, final, "the partial episode was removed", "episode")
        if failure is not None:
            raise failure from None
        raise
    return final


def load_partial_episodes(partial: Path, episodes: int) -> TensorDict:
    """The first ``episodes`` episodes of ``partial`` (:func:`write_partial_episode`), in memory, concatenated."""
    return torch.cat([TensorDict.load_memmap(partial / f"ep_{i:05d}").clone() for i in range(episodes)], 0)


def _record_episodes(task, episodes, out: Path, partial: Path, state: dict, *, seed, obs, cameras, image_size,
                     max_steps, max_attempts, overwrite, progress, gains) -> dict:
    from sril_trl.envs import run_expert

    progress_file = partial / PROGRESS_FILE
    partial.mkdir(parents=True, exist_ok=True)
    atomic_write_json(state, progress_file)

    bar = tqdm(total=episodes, initial=len(state["kept_seeds"]), desc=f"record {task}", disable=not progress)
    try:
        while len(state["kept_seeds"]) < episodes:
            if state["attempts"] >= max_attempts:
                raise RuntimeError(
                    f"only {len(state['kept_seeds'])}/{episodes} successful demos of {task} after "
                    f"{state['attempts']} attempts; the expert is failing (see the log)"
                )
            episode_seed = seed + state["attempts"]
            index = len(state["kept_seeds"])
            episode, success = run_expert(
                task, episode_seed, obs=obs, cameras=cameras, image_size=image_size,
                episode=index, max_steps=max_steps, gains=gains,
            )
            state["attempts"] += 1
            if success:
                write_partial_episode(episode, partial, index)
                state["kept_seeds"].append(episode_seed)
                bar.update(1)
            else:
                state["failed_seeds"].append(episode_seed)
                logger.info("%s seed %d: replay failed, discarded", task, episode_seed)
            atomic_write_json(state, progress_file)
            bar.set_postfix(success=f"{len(state['kept_seeds'])}/{state['attempts']}")
    finally:
        bar.close()

    data = load_partial_episodes(partial, episodes)
    kept = state["kept_seeds"][:episodes]
    if len(state["kept_seeds"]) > episodes:
        logger.info("%s holds %d episodes, %d requested: keeping the first %d (seeds %s)",
                    partial, len(state["kept_seeds"]), episodes, episodes, kept)
    # the attempts up to the last kept episode (attempt j used seed + j)
    attempts = kept[-1] - seed + 1
    meta = dict(state["config"])
    meta.update(
        expert_success_rate=len(kept) / attempts,
        attempts=attempts,
        seeds=kept,
        failed_seeds=[s for s in state["failed_seeds"] if s < kept[-1]],
        software=software_versions(),  # the simulator's version changes what the expert records
    )
    meta = save_demos(data, out, meta, overwrite=overwrite)
    shutil.rmtree(partial, ignore_errors=True)
    logger.info(
        "%s: %d demos, expert success %.1f%% (%d attempts)",
        out, episodes, 100 * meta["expert_success_rate"], meta["attempts"],
    )
    return meta
