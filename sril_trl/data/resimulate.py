"""Re-simulate downsampled demonstrations: observations consistent with compressed execution.

A SPAM-downsampled episode keeps the observations recorded at the original speed, but a policy that
executes the kept targets back to back (one per 50 Hz step) moves faster, so its joints lag their
targets more than the recorded ones did. Replaying the kept targets in the simulator from the episode's
initial object poses gives the observations that execution really produces; a replay that no longer
reaches stage 4 is dropped. This goes beyond the paper (which trains on the subsampled recordings).

Examples:
    >>> from sril_trl.data.resimulate import resimulate_demos
    >>> from sril_trl.envs import run_expert
    >>> from sril_trl.transforms import SPAMDownsample
    >>> demo, _ = run_expert("transfer_cube", seed=0)
    >>> fast = SPAMDownsample(mode="episode").downsample(demo)
    >>> data, report = resimulate_demos(fast, "transfer_cube")
    >>> report["kept"], data.shape == fast.shape
    (1, True)
"""
from __future__ import annotations

import logging
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from sril_trl.data.demos import split_episodes
from sril_trl.envs.control import ServoGains

__all__ = ["resimulate_demos"]

logger = logging.getLogger(__name__)


def resimulate_demos(
    data: TensorDictBase,
    task: str,
    *,
    obs: str = "state",
    cameras: Sequence[str] = ("top",),
    image_size: tuple[int, int] = (480, 640),
    progress: bool = False,
    gains="stock",
) -> tuple[TensorDictBase, dict]:
    """Replay every episode's ``action`` sequence on the servos ``gains``; returns (successful replays
    renumbered, report)."""
    from sril_trl.envs.experts import replay_demonstration

    kept, failed = [], []
    for ep in tqdm(split_episodes(data), desc=f"resimulate {task}", disable=not progress):
        index = int(ep["episode"][0])
        poses = ep["observation", "env_state"][0].double().numpy()
        replay, ok = replay_demonstration(
            task, ep["action"].double().numpy(), poses, obs=obs, cameras=cameras,
            image_size=image_size, episode=len(kept), gains=gains,
        )
        if ok:
            replay.pop(("next", "observation", "image"), None)
            kept.append(replay)
        else:
            failed.append(index)
            logger.info("episode %d no longer succeeds when replayed; dropped", index)
    if not kept:
        raise ValueError(f"none of the {len(failed)} downsampled episodes of {task} succeeds when replayed on "
                         f"{ServoGains.resolve(gains).name!r} servos: nothing to train on")
    report = {"kept": len(kept), "failed_episodes": failed, "episodes": len(kept) + len(failed)}
    return torch.cat(kept, 0), report
