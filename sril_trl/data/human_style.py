"""Human-style demonstrations: the scripted expert's motion, slowed, paused and hesitant, replayed and recorded.

A person teleoperating the robot moves slower than the scripted expert, stops now and then (to look, to line
up a grasp) and does not move at a steady pace. :func:`humanize_targets` turns the expert's joint targets
(:func:`~sril_trl.envs.experts.ee_rollout`) into such a trajectory, all drawn from one seeded generator:

- **slower**: the targets are resampled in time (linear interpolation, grippers too) at a mean pace of
  ``1 / slowdown`` source steps per control step: ``round((T - 1) * slowdown) + 1`` steps before the pauses;
- **hesitant**: that pace varies smoothly (``hesitation``: the relative amplitude of a smooth random speed
  profile with ~1 s correlation), and the arm joints (not the grippers) get a smooth random offset of about
  ``noise`` rad, a function of the progress along the path so that a pause holds it too;
- **pausing**: ``pauses`` times (a count, or a (low, high) range drawn per demo) the target is held exactly for
  a duration drawn in ``pause_s`` seconds, at phase boundaries first (the steps where a gripper starts to
  close or open, where an operator lines up), then at random moments.

:func:`record_human_style_demos` plays those targets in the joint-space simulator on the chosen servos
(:func:`~sril_trl.envs.experts.replay_demonstration`, the replay that records a demo), records what it
observes (``obs="pixels"``: the ``top`` camera at 120x160 by default) and keeps the demos that reach stage 4;
a failed one is discarded and the next seed tried, as :func:`~sril_trl.data.record_demos` does. Finished
episodes wait in ``<out>.partial/`` so an interrupted recording resumes; ``meta.json`` records how the demos
were made under ``"human_style"`` (the settings, and per demo the seed, length, pauses and the expert's length).
From the shell: ``sril record --task T --out D --style human --obs pixels --image-size 120x160 [--slowdown X]
[--pauses LO,HI]``; ``sril downsample --method idle+stride3`` then removes the pauses
(:class:`~sril_trl.transforms.idle.IdleRemoval`) and keeps every third remaining step.

Examples:
    >>> import numpy as np
    >>> from sril_trl.data.human_style import humanize_targets
    >>> expert = np.linspace(0, 1, 100)[:, None].repeat(14, 1)
    >>> slow, info = humanize_targets(expert, np.random.default_rng(0), slowdown=2.0, pauses=1, pause_s=(0.5, 0.5))
    >>> len(slow) > 180, info["pauses"][0]["steps"], np.allclose(slow[-1], expert[-1], atol=0.02)
    (True, 25, True)
"""
from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Sequence

import numpy as np

from sril_trl import keys
from sril_trl.transforms.idle import GRIPPER_DIMS

__all__ = ["humanize_targets", "record_human_style_demos", "DEFAULT_PAUSES", "DEFAULT_PAUSE_S"]

logger = logging.getLogger(__name__)

DEFAULT_PAUSES = (1, 3)
DEFAULT_PAUSE_S = (0.3, 1.0)
_CORRELATION_S = 1.0  # time scale of the hesitation (speed and offset) profiles


def _smooth(rng: np.random.Generator, n: int, dims: int, width: float) -> np.ndarray:
    """``[n, dims]`` smooth random signals with unit std (white noise through a gaussian of ``width`` steps)."""
    width = max(width, 1.0)
    half = int(3 * width)
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / width) ** 2)
    white = rng.standard_normal((n + 2 * half, dims))
    out = np.stack([np.convolve(white[:, j], kernel, mode="valid") for j in range(dims)], 1)[:n]
    return out / max(out.std(), 1e-12)


def _pause_moments(traj: np.ndarray, count: int, rng: np.random.Generator) -> list[float]:
    """``count`` source steps to pause at: gripper onsets (phase boundaries) first, then random ones."""
    grip = np.abs(np.diff(traj[:, list(GRIPPER_DIMS)], axis=0)).max(1) > 1e-6
    onsets = [t for t in range(1, len(grip)) if grip[t] and not grip[t - 1]]
    chosen = list(rng.permutation(onsets)[:count]) if onsets else []
    T = len(traj)
    while len(chosen) < count:
        chosen.append(int(rng.uniform(0.1, 0.9) * (T - 1)))
    return sorted(float(c) for c in chosen)


def _check_range(name: str, value, *, integer: bool) -> tuple:
    lo, hi = (value, value) if np.isscalar(value) else tuple(value)
    if integer and not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (lo, hi)):
        raise ValueError(f"{name} must be an integer or a (low, high) pair of integers, got {value!r}")
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
        raise ValueError(f"{name} must be a number or a (low, high) pair with 0 <= low <= high, got {value!r}")
    return lo, hi


def humanize_targets(
    joint_traj: np.ndarray,
    rng: np.random.Generator,
    *,
    slowdown: float = 1.5,
    pauses: int | tuple[int, int] = DEFAULT_PAUSES,
    pause_s: float | tuple[float, float] = DEFAULT_PAUSE_S,
    hesitation: float = 0.3,
    noise: float = 0.003,
    dt: float = keys.DT,
) -> tuple[np.ndarray, dict]:
    """The human-style version of the joint targets ``joint_traj`` [T, 14] (see the module doc); returns
    (targets [T', 14], info: the pace, the pauses with their output steps and source moments)."""
    traj = np.asarray(joint_traj, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != keys.ACTION_DIM or len(traj) < 2:
        raise ValueError(f"expected joint targets [T >= 2, {keys.ACTION_DIM}], got shape {list(traj.shape)}")
    if not (np.isfinite(slowdown) and slowdown >= 1):
        raise ValueError(f"slowdown must be a number >= 1, got {slowdown!r}")
    if not (0 <= hesitation < 1):
        raise ValueError(f"hesitation must be in [0, 1), got {hesitation!r}")
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a number >= 0 (rad), got {noise!r}")
    low, high = _check_range("pauses", pauses, integer=True)
    pause_lo, pause_hi = _check_range("pause_s", pause_s, integer=False)
    T = len(traj)
    width = _CORRELATION_S / dt
    # the pace: source steps per control step, mean 1 / slowdown, varying smoothly by +-hesitation
    # (scaled so that the path takes exactly round((T - 1) * slowdown) steps)
    n = max(int(round((T - 1) * slowdown)), 1)
    pace = 1 + hesitation * np.clip(_smooth(rng, n, 1, width)[:, 0], -1, 1)
    u = np.concatenate([[0.0], np.cumsum(pace * (T - 1) / pace.sum())])
    u[-1] = T - 1.0
    moments = _pause_moments(traj, int(rng.integers(low, high + 1)), rng)
    held = []
    for moment in reversed(moments):  # from the end, so the earlier insertion points stay valid
        at = int(np.searchsorted(u, moment))
        frames = int(round(rng.uniform(pause_lo, pause_hi) / dt))
        u = np.concatenate([u[:at + 1], np.full(frames, u[at]), u[at + 1:]])
        held.append({"source_step": float(u[at]), "steps": frames})
    held.reverse()
    src = np.arange(T)
    out = np.stack([np.interp(u, src, traj[:, j]) for j in range(traj.shape[1])], 1)
    arm = [j for j in range(traj.shape[1]) if j not in GRIPPER_DIMS]
    if noise > 0:  # an offset along the path (a function of u: held during pauses), none at the start
        offset = noise * _smooth(rng, T, len(arm), width / slowdown) * np.minimum(src / width, 1.0)[:, None]
        out[:, arm] += np.stack([np.interp(u, src, offset[:, j]) for j in range(len(arm))], 1)
    for pause in held:  # the output step whose target each pause holds
        pause["start"] = int(np.flatnonzero(u == pause["source_step"])[0])
    info = {"slowdown": float(slowdown), "length": len(out), "expert_length": T,
            "pauses": held, "pause_steps": int(sum(p["steps"] for p in held))}
    return out, info


def _human_demo(task, seed, *, episode, style, obs, cameras, image_size, gains):
    """One human-style demo from seed ``seed``: (episode TED, success, info)."""
    from sril_trl.envs.experts import ee_rollout, replay_demonstration

    joint_traj, poses, _ = ee_rollout(task, seed)
    rng = np.random.default_rng([seed, 0x48554D])  # the human's draws, apart from the scene's
    targets, info = humanize_targets(joint_traj, rng, **style)
    demo, success = replay_demonstration(task, targets, poses, obs=obs, cameras=cameras, image_size=image_size,
                                         episode=episode, gains=gains)
    return demo, success, {"seed": seed, **info}


def record_human_style_demos(
    task: str,
    episodes: int,
    out: str | os.PathLike,
    *,
    slowdown: float = 1.5,
    pauses: int | tuple[int, int] = DEFAULT_PAUSES,
    pause_s: float | tuple[float, float] = DEFAULT_PAUSE_S,
    hesitation: float = 0.3,
    noise: float = 0.003,
    seed: int = 0,
    obs: str = "pixels",
    cameras: Sequence[str] = ("top",),
    image_size: tuple[int, int] = (120, 160),
    gains="stock",
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Record ``episodes`` successful human-style demos of ``task`` into the dataset ``out`` (module doc);
    returns its metadata. Attempt ``j`` uses seed ``seed + j`` (the scene and the human's draws).

    Examples:
        >>> import os, tempfile
        >>> out = os.path.join(tempfile.mkdtemp(), "human")
        >>> meta = record_human_style_demos("transfer_cube", 1, out, obs="state", progress=False)
        >>> meta["style"], meta["episode_lengths"][0] > 1.5 * 400
        ('human', True)
    """
    from sril_trl.envs import ServoGains, get_task
    from sril_trl.files.lock import output_lock

    gains = ServoGains.resolve(gains)
    get_task(task)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    humanize_targets(np.zeros((2, keys.ACTION_DIM)), np.random.default_rng(0), slowdown=slowdown, pauses=pauses,
                     pause_s=pause_s, hesitation=hesitation, noise=noise)  # bad settings: fail now
    style = dict(slowdown=float(slowdown), pauses=pauses if np.isscalar(pauses) else list(pauses),
                 pause_s=pause_s if np.isscalar(pause_s) else list(pause_s), hesitation=float(hesitation),
                 noise=float(noise))
    config = {"task": task, "obs": obs, "cameras": list(cameras) if obs == "pixels" else [],
              "image_size": list(image_size), "seed": seed, "max_steps": None, "dt": keys.DT, "control": "joint",
              "gains": gains.to_dict(), "style": "human", "human_style": style}
    out = Path(out)
    with output_lock(out):
        if out.exists() and not overwrite:
            raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
        return _record(task, episodes, out, config, max_attempts or 2 * episodes + 10, progress)


def _record(task: str, episodes: int, out: Path, config: dict, max_attempts: int, progress: bool) -> dict:
    from tqdm.auto import tqdm

    from sril_trl.data.demos import atomic_write_json, save_demos
    from sril_trl.data.record import load_partial_episodes, write_partial_episode

    partial = out.with_name(out.name + ".partial")
    progress_file = partial / "progress.json"
    state = {"config": config, "attempts": 0, "demos": [], "failed_seeds": []}
    if progress_file.exists():
        saved = json.loads(progress_file.read_text())
        if saved["config"] != config:
            raise ValueError(f"{partial} holds an interrupted recording with other settings; remove it or record "
                             "with the same options")
        state = saved
    partial.mkdir(parents=True, exist_ok=True)
    style = {k: tuple(v) if isinstance(v, list) else v for k, v in config["human_style"].items()}
    bar = tqdm(total=episodes, initial=len(state["demos"]), desc=f"record human-style {task}", disable=not progress)
    while len(state["demos"]) < episodes:
        if state["attempts"] >= max_attempts:
            raise RuntimeError(f"only {len(state['demos'])}/{episodes} successful human-style demos of {task} after "
                               f"{state['attempts']} attempts (lower noise/hesitation?)")
        index, episode_seed = len(state["demos"]), config["seed"] + state["attempts"]
        demo, ok, info = _human_demo(task, episode_seed, episode=index, style=style, obs=config["obs"],
                                     cameras=config["cameras"] or ("top",), image_size=tuple(config["image_size"]),
                                     gains=config["gains"])
        state["attempts"] += 1
        if ok:
            write_partial_episode(demo, partial, index)
            state["demos"].append(info)
            bar.update(1)
        else:
            state["failed_seeds"].append(episode_seed)
            logger.info("%s seed %d: the human-style replay failed, discarded", task, episode_seed)
        atomic_write_json(state, progress_file)
    bar.close()
    data = load_partial_episodes(partial, episodes)
    demos = state["demos"][:episodes]
    meta = dict(config)
    meta["human_style"] = {**config["human_style"], "demos": demos,
                           "mean_length": float(np.mean([d["length"] for d in demos])),
                           "mean_expert_length": float(np.mean([d["expert_length"] for d in demos]))}
    meta.update(expert_success_rate=len(demos) / state["attempts"], attempts=state["attempts"],
                seeds=[d["seed"] for d in demos], failed_seeds=state["failed_seeds"])
    meta = save_demos(data, out, meta, overwrite=True)
    shutil.rmtree(partial, ignore_errors=True)
    logger.info("%s: %d human-style demos, mean %.0f steps (expert %.0f), %d/%d replays succeeded", out, episodes,
                meta["human_style"]["mean_length"], meta["human_style"]["mean_expert_length"], episodes,
                state["attempts"])
    return meta
