"""Export a dataset of this library as a LeRobotDataset v3.0 folder (see :mod:`sril_trl.data.lerobot`)."""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase

from sril_trl import keys
from sril_trl.data.demos import atomic_write_json, episode_lengths
from sril_trl.data.lerobot.layout import (
    LEROBOT_FPS,
    CODEBASE_VERSION,
    CHUNKS_SIZE,
    DATA_PATH,
    VIDEO_PATH,
    EPISODES_PATH,
    TASKS_PATH,
    SIDECAR,
    JOINT_NAMES,
    TASK_TEXT,
    _IMAGE,
    _key,
    _column_of,
    _column_stats,
    _leaves,
    _is_image,
    _tmp_sibling,
    _replace_dir,
    _check_out,
    _write_parquet,
    _write_tasks,
    _VideoWriter,
)

logger = logging.getLogger(__name__)


# -------------------------------------------------------------------------------------------- export
def export_lerobot(
    data: TensorDictBase | str | os.PathLike,
    out: str | os.PathLike,
    *,
    task: str | None = None,
    meta: dict | None = None,
    extras: bool = True,
    codec: str = "h264",
    crf: int = 18,
    robot_type: str = "aloha",
    overwrite: bool = False,
) -> dict:
    """Write ``data`` (a flat step tensordict, or a dataset folder) as the LeRobotDataset v3.0 folder ``out``.

    Returns ``meta/info.json``. ``task``: the sril task (default: the dataset's ``meta.json``); its
    instruction text goes to ``meta/tasks.parquet``. ``extras=False`` writes standard LeRobot features only
    (``observation.state``, ``action``, ``observation.environment_state`` (the object poses, which state
    policies need), the cameras): no ``meta/sril_trl.json``, no extra columns; importing that back derives
    what is missing, like for any LeRobot dataset. Videos are encoded with ``codec`` (``"h264"``, or
    ``"libsvtav1"`` as LeRobot does) at quality ``crf``, keyframe every 2 frames; all episodes go to
    ``chunk-000/file-000`` (parquet and one mp4 per camera).

    The layout is LeRobot's (0.4.x): shape-[1] features are scalar columns, vector features fixed-size
    lists, ``names`` a list (the joint names) or null; ``meta/stats.json`` and the ``stats/<feature>/<stat>``
    columns of ``meta/episodes`` hold ``min``, ``max``, ``mean``, ``std``, ``count`` and the quantiles
    ``q01``, ``q10``, ``q50``, ``q90``, ``q99`` of every feature (exact: numpy's linear rule; images per
    channel in [0, 1], shape [3, 1, 1], from the frames before encoding); ``meta/tasks.parquet`` is indexed
    by the task text.
    """
    out = Path(out)
    if not isinstance(data, TensorDictBase):
        from sril_trl.data.demos import load_episodes, load_meta

        source = Path(data)
        meta = {**load_meta(source), **(meta or {})}
        data = load_episodes(source)
    meta = dict(meta or {})
    task = task or meta.get("task")
    if data.ndim != 1 or not data.shape[0]:
        raise ValueError(f"expected flat, non-empty steps (1 batch dim), got batch_size {list(data.batch_size)}")
    for key in (keys.QPOS, "action", keys.EPISODE):
        if key not in data.keys(include_nested=True):
            raise KeyError(f"the dataset lacks {key!r} (needed for observation.state / action / episode_index)")
    _check_out(out, overwrite)
    tmp = _tmp_sibling(out, "writing")
    tmp.mkdir()
    try:
        info = _export(data, tmp, task=task, meta=meta, extras=extras, codec=codec, crf=crf, robot_type=robot_type)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("wrote %s: %d episodes, %d frames", out, info["total_episodes"], info["total_frames"])
    return info


#: the columns whose 14 entries are the joints (names: JOINT_NAMES)
_JOINT_COLUMNS = ("observation.state", "action", "observation.velocity", "observation.last_action", "action_qvel")


def _feature(values: np.ndarray, column: str) -> dict:
    shape = list(values.shape[1:]) or [1]
    names = list(JOINT_NAMES) if column in _JOINT_COLUMNS and shape == [len(JOINT_NAMES)] else None
    return {"dtype": str(values.dtype), "shape": shape, "names": names}


class _Layout(NamedTuple):
    """Where each episode's frames lie in the flat step tensordict."""

    lengths: list[int]
    #: first step of each episode [episodes]
    starts: np.ndarray
    #: episode and frame (step in its episode) of each step [n]
    episode_index: np.ndarray
    frame_index: np.ndarray
    n: int

    @classmethod
    def of(cls, data: TensorDictBase) -> "_Layout":
        lengths = episode_lengths(data)
        return cls(
            lengths=lengths,
            starts=np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64),
            episode_index=np.repeat(np.arange(len(lengths)), lengths).astype(np.int64),
            frame_index=np.concatenate([np.arange(k) for k in lengths]).astype(np.int64),
            n=int(data.shape[0]),
        )

    def spans(self) -> list[tuple[int, int]]:
        """(first step, length) of each episode."""
        return list(zip(self.starts.tolist(), self.lengths))

    def per_episode(self) -> np.ndarray:
        """A zero per episode (int64): the chunk and file indices of a single-file export."""
        return np.zeros(len(self.lengths), dtype=np.int64)


def _export(data, root: Path, *, task, meta, extras, codec, crf, robot_type) -> dict:
    layout = _Layout.of(data)
    all_leaves = _leaves(data)
    images = [k for k in all_leaves if k[:2] == (keys.OBSERVATION_KEY, _IMAGE)]
    columns, sidecar_columns, final = _step_columns(data, layout, all_leaves, extras=extras)
    _write_parquet(columns, root / DATA_PATH.format(chunk_index=0, file_index=0))
    features = {name: _feature(values, name) for name, values in columns.items()}
    stats = {name: _column_stats(values) for name, values in columns.items()}
    episode_stats: dict[str, list[dict]] = {
        name: [_column_stats(values[s:s + k]) for s, k in layout.spans()] for name, values in columns.items()
    }
    task_text = TASK_TEXT.get(task, task or "")
    episodes = _episode_table(layout, task_text)
    for key in images:
        column = _column_of(key)
        episode_stats[column], stats[column], features[column] = _write_video(
            data.get(key), key, root / VIDEO_PATH.format(video_key=column, chunk_index=0, file_index=0),
            layout, codec=codec, crf=crf,
        )
        episodes.update(_video_location(column, layout))
    episodes.update(_stats_columns(episode_stats))
    episodes["meta/episodes/chunk_index"] = layout.per_episode()
    episodes["meta/episodes/file_index"] = layout.per_episode()
    _write_parquet(episodes, root / EPISODES_PATH.format(chunk_index=0, file_index=0))
    _write_tasks([task_text], root / TASKS_PATH)
    info = _info(layout, features, robot_type=robot_type, videos=bool(images))
    atomic_write_json(info, root / "meta/info.json")
    atomic_write_json(stats, root / "meta/stats.json")
    if extras:
        sidecar = {"format": "sril_trl.lerobot/1", "meta": {**meta, "task": task}, "columns": sidecar_columns,
                   "final": final}
        atomic_write_json(sidecar, root / SIDECAR)
    return info


def _step_columns(
    data: TensorDictBase, layout: _Layout, all_leaves: list[tuple], *, extras: bool
) -> tuple[dict[str, np.ndarray], dict[str, dict], dict[str, list]]:
    """The parquet's columns (standard ones, then with ``extras`` the library's other entries), and the
    sidecar's ``columns`` (each extra column's key, shape and dtype) and ``final`` (each observation's
    value after each episode's last step)."""
    columns: dict[str, np.ndarray] = {}
    for key in (keys.QPOS, "action"):
        columns[_column_of(key)] = data.get(key).numpy().astype(np.float32, copy=False)
    sidecar_columns: dict[str, dict] = {}
    final: dict[str, list] = {}
    if not extras and _key(keys.ENV_STATE) in all_leaves:  # a standard LeRobot feature (state policies need it)
        columns[_column_of(keys.ENV_STATE)] = data.get(keys.ENV_STATE).numpy()
    if extras:
        _add_extra_columns(data, layout, all_leaves, columns, sidecar_columns, final)
    columns.update(
        timestamp=(layout.frame_index / LEROBOT_FPS).astype(np.float32),
        frame_index=layout.frame_index,
        episode_index=layout.episode_index,
        index=np.arange(layout.n, dtype=np.int64),
        task_index=np.zeros(layout.n, dtype=np.int64),
    )
    return columns, sidecar_columns, final


def _add_extra_columns(
    data: TensorDictBase, layout: _Layout, all_leaves: list[tuple], columns: dict, sidecar_columns: dict, final: dict
) -> None:
    """Every entry but qpos, action and the images as a column, recorded in ``sidecar_columns``; except
    what LeRobot's own columns already say: a ``next`` observation that is the following step's one (only
    each episode's last value goes to ``final``), and an episode / step index equal to LeRobot's."""
    nxt_obs = ("next", keys.OBSERVATION_KEY)
    for key in all_leaves:
        if key in ((keys.QPOS[0], keys.QPOS[1]), ("action",)) or _is_image(key):
            continue
        value = data.get(key)
        if key[:2] == nxt_obs:  # the following step's observation: only each episode's last one is new
            root_key = key[1:]
            if root_key in all_leaves:
                obs = data.get(root_key)
                ends = torch.as_tensor(layout.starts + np.asarray(layout.lengths) - 1)
                shifted = torch.ones(layout.n, dtype=torch.bool)
                shifted[ends] = False
                if torch.equal(value[:-1][shifted[:-1]], obs[1:][shifted[:-1]]):
                    final[".".join(root_key)] = value[ends].tolist()
                    continue
        if key == (keys.EPISODE,) and np.array_equal(value.numpy(), layout.episode_index):
            continue
        if key == ("step",) and np.array_equal(value.numpy(), layout.frame_index):
            continue
        column = _column_of(key) if key not in ((keys.EPISODE,), ("step",)) else key[0]
        columns[column] = value.numpy()
        sidecar_columns[column] = {"key": list(key), "shape": list(value.shape[1:]), "dtype": str(value.dtype)}


def _episode_table(layout: _Layout, task_text: str) -> dict[str, Any]:
    """The columns of ``meta/episodes`` that do not depend on the cameras or the statistics."""
    return {
        "episode_index": np.arange(len(layout.lengths), dtype=np.int64),
        "tasks": [[task_text] for _ in layout.lengths],
        "length": np.asarray(layout.lengths, dtype=np.int64),
        "data/chunk_index": layout.per_episode(),
        "data/file_index": layout.per_episode(),
        "dataset_from_index": layout.starts,
        "dataset_to_index": layout.starts + np.asarray(layout.lengths, dtype=np.int64),
    }


def _write_video(
    value: torch.Tensor, key: tuple, path: Path, layout: _Layout, *, codec: str, crf: int
) -> tuple[list[dict], dict, dict]:
    """Encode one camera's frames [T, 3, H, W] into the mp4 ``path``: (per-episode stats, stats, feature)."""
    _, c, h, w = value.shape
    if c != 3 or value.dtype != torch.uint8:
        raise ValueError(f"{key}: expected uint8 [T, 3, H, W] images, got {value.dtype} {list(value.shape)}")
    writer = _VideoWriter(path, LEROBOT_FPS, h, w, codec, crf)
    try:
        per_episode = [writer.write(value[start:start + length]) for start, length in layout.spans()]
    finally:
        whole = writer.close()
    feature = {
        "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
        "info": {"video.height": h, "video.width": w, "video.codec": "h264" if codec == "h264" else "av1",
                 "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": LEROBOT_FPS,
                 "video.channels": 3, "has_audio": False},
    }
    return per_episode, whole, feature


def _video_location(column: str, layout: _Layout) -> dict[str, np.ndarray]:
    """The ``meta/episodes`` columns that place each episode in camera ``column``'s single mp4."""
    ends = layout.starts + np.asarray(layout.lengths)
    return {
        f"videos/{column}/chunk_index": layout.per_episode(),
        f"videos/{column}/file_index": layout.per_episode(),
        f"videos/{column}/from_timestamp": (layout.starts / LEROBOT_FPS).astype(np.float64),
        f"videos/{column}/to_timestamp": (ends / LEROBOT_FPS).astype(np.float64),
    }


def _stats_columns(episode_stats: dict[str, list[dict]]) -> dict[str, Any]:
    """LeRobot's ``flatten_dict({"stats": ...})``: a ``stats/<feature>/<stat>`` column per feature and statistic."""
    import pyarrow as pa

    return {
        f"stats/{column}/{stat}": pa.array([e[stat] for e in per_episode])
        for column, per_episode in episode_stats.items()
        for stat in per_episode[0]
    }


def _info(layout: _Layout, features: dict, *, robot_type: str, videos: bool) -> dict:
    """``meta/info.json``."""
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(layout.lengths),
        "total_frames": layout.n,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": LEROBOT_FPS,
        "splits": {"train": f"0:{len(layout.lengths)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None,
        "features": features,
    }
