"""A LeRobot recording's clock: its timestamps checked against its declared fps, and its resampling to the
library's 50 Hz (``keys.DT``)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sril_trl import keys
from sril_trl.data.lerobot.layout import LEROBOT_FPS

#: a dataset's timestamps and its declared fps agree when the median frame interval is within this fraction of 1/fps
FPS_RTOL = 0.01


def check_timestamps(root: Path, episode: int, t: np.ndarray, fps: float) -> None:
    """The frames of ``episode`` must go forward in time, at the rate info.json declares (median interval
    within :data:`FPS_RTOL`): a wrong ``fps`` is refused, not silently replaced by the timestamps'."""
    dt = np.diff(t)
    if not np.all(np.isfinite(t)) or (dt <= 0).any():
        bad = int(np.nonzero(~np.isfinite(t[1:]) | ~(dt > 0))[0][0]) + 1
        raise ValueError(f"{root}: episode {episode}'s timestamps do not increase (frame {bad}: {t[bad - 1]:g} s "
                         f"then {t[bad]:g} s)")
    median = float(np.median(dt))
    if abs(median * fps - 1.0) > FPS_RTOL:
        raise ValueError(f"{root}: episode {episode}'s timestamps are {median:g} s apart ({1.0 / median:.4g} Hz) but "
                         f"meta/info.json declares fps {fps:g} ({1.0 / fps:g} s); they must agree (fix the fps or "
                         "the timestamps)")


def resample_times(timestamps: np.ndarray) -> np.ndarray:
    duration = float(timestamps[-1] - timestamps[0])
    steps = int(math.floor(duration * LEROBOT_FPS + 1e-6)) + 1
    return timestamps[0] + np.arange(steps) * keys.DT


def interpolate(times: np.ndarray, source_t: np.ndarray, values: np.ndarray, linear: bool) -> np.ndarray:
    if linear:
        flat = values.reshape(len(values), -1).astype(np.float64)
        outv = np.stack([np.interp(times, source_t, flat[:, j]) for j in range(flat.shape[1])], 1)
        return outv.reshape(len(times), *values.shape[1:]).astype(values.dtype)
    return values[nearest_frames(times, source_t)]


def nearest_frames(times: np.ndarray, source_t: np.ndarray) -> np.ndarray:
    idx = np.clip(np.searchsorted(source_t, times), 1, len(source_t) - 1)
    left = source_t[idx - 1]
    right = source_t[idx]
    return np.where(times - left <= right - times, idx - 1, idx)


def needs_resampling(root: Path, fps: float, resample: bool) -> bool:
    """Whether the dataset's rate differs from the library's; refused unless ``resample``."""
    if abs(fps - LEROBOT_FPS) > 1e-6 and not resample:
        raise ValueError(f"{root} is recorded at {fps:g} Hz but sril_trl runs at {LEROBOT_FPS} Hz (keys.DT = "
                         f"{keys.DT} s); pass resample=True (--resample) to resample it to {LEROBOT_FPS} Hz")
    return abs(fps - LEROBOT_FPS) > 1e-6
