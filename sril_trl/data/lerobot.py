"""LeRobotDataset folders in and out: train on the demonstrations people already have.

:func:`import_lerobot` turns a local LeRobotDataset folder (codebase ``v3.0``, or ``v2.1``) into a dataset
of this library (the layout :func:`~sril_trl.data.import_act_hdf5` produces, see
:mod:`sril_trl.data.synthetic`); :func:`export_lerobot` writes one of ours as a ``v3.0`` folder (parquet
for the numbers, mp4 for the cameras). :func:`read_lerobot` is the in-memory import.

The mapping (our key <-> LeRobot column; joints in rad, grippers normalized 0 closed .. 1 open as gym-aloha
and the LeRobot ALOHA sets use them, joint order :data:`JOINT_NAMES` as in :mod:`sril_trl.envs.aloha`):

=============================  ==================================  =========================================
ours                           LeRobot                             when missing on import
=============================  ==================================  =========================================
``observation/qpos``           ``observation.state``               required
``action``                     ``action``                          required
``observation/image/<cam>``    ``observation.images.<cam>`` (mp4)  state-only dataset
``episode``                    ``episode_index``                   required
``step``                       ``frame_index``                     required
``observation/qvel``           ``observation.velocity``            ``(qpos[t] - qpos[t-1]) * fps``, 0 first
``observation/last_action``    ``observation.last_action``         ``action[t-1]``; the first state at t = 0
``action_qvel``                ``action_qvel``                     ``(action[t] - last_action[t]) * fps``
``observation/eeft``           ``observation.eeft``                zeros (2)
``observation/env_state``      ``observation.environment_state``   zeros (the task's object-pose size)
``next/reward``                ``next.reward``                     zeros
=============================  ==================================  =========================================

``timestamp``, ``index`` and ``task_index`` are LeRobot's own; ``next/observation/...`` is the following
step's observation (the last one repeated), done flags as ACT files get them (``next/done`` and
``next/truncated`` on the last step). Every filled or derived signal is listed in ``meta.json``
(``"source": "lerobot"``, ``"derived"``, ``"missing"``, ``"fps"``).

SPAM on imported data: with ``eeft`` missing (all zeros), SPAM's min-max normalization maps each constant
dimension to 0 (range <= :data:`sril_trl.transforms.spam.CONSTANT_ATOL`), so the two gripper-torque dims
add nothing to the intention and SPAM runs on the 14 joint velocities alone (their weights still count
in the normalization of ``w``: the intention's scale is 14/16 of what it would be; pass
``weights=[1]*14 + [0, 0]`` to restore it). ``env_state`` is unknown: state policies need it, pixel
policies do not.

An export carries this library's other entries (``eeft``, done flags, stages, the final ``next``
observation, ``meta.json``) as extra columns and ``meta/sril_trl.json`` (``extras=True``), so that
``import_lerobot(export_lerobot(data))`` keeps every non-image value exactly and the images within the
codec's loss; LeRobot readers ignore them. Images are stored for the root observation only (as
:func:`~sril_trl.data.record_demos` does). A dataset recorded at another rate than 50 Hz
(:data:`sril_trl.keys.DT`) is refused unless ``resample=True``: then state and action are linearly
interpolated at 50 Hz per episode, the images (and integer or bool columns) take the nearest frame.

TorchRL's :class:`~torchrl.data.datasets.LeRobotExperienceReplay` is not used to read: it always calls
``huggingface_hub.snapshot_download`` (no local folder path) and needs ``datasets`` and ``torchcodec``;
the parquet files are read with ``pyarrow`` and the videos decoded with PyAV. What is written follows the
layout TorchRL's reader (``_LeRobotSnapshot``) parses.

Examples:
    >>> import os, tempfile
    >>> from sril_trl.data import export_lerobot, import_lerobot, load_episodes, load_meta
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> data = synthetic_dataset([6, 7])
    >>> root = tempfile.mkdtemp()
    >>> info = export_lerobot(data, os.path.join(root, "lerobot"), task="transfer_cube")
    >>> info["codebase_version"], info["total_episodes"], info["total_frames"]
    ('v3.0', 2, 13)
    >>> meta = import_lerobot(os.path.join(root, "lerobot"), os.path.join(root, "demos"))
    >>> meta["source"], meta["episode_lengths"], meta["derived"]
    ('lerobot', [6, 7], [])
    >>> (load_episodes(os.path.join(root, "demos")) == data).all()
    True
"""
from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import time
import uuid
from fractions import Fraction
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from sril_trl import keys
from sril_trl.data.demos import (
    FORMAT,
    META_FILE,
    STORAGE_DIR,
    atomic_write_json,
    episode_lengths,
)

__all__ = ["import_lerobot", "read_lerobot", "export_lerobot", "JOINT_NAMES", "KEY_MAP", "LEROBOT_FPS"]

logger = logging.getLogger(__name__)

#: the control rate of this library (Hz); other rates need ``resample=True``
LEROBOT_FPS = round(1.0 / keys.DT)
CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
SIDECAR = "meta/sril_trl.json"
IMAGE_PREFIX = "observation.images."

#: joint order of ``qpos``/``action`` (14): per arm 6 joints + gripper, left then right (gym-aloha names)
JOINT_NAMES = [
    f"{side}_{joint}"
    for side in ("left", "right")
    for joint in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
]

#: our key -> LeRobot column, for the entries with a LeRobot name (others: the key joined with ".")
KEY_MAP: dict[Any, str] = {
    keys.QPOS: "observation.state",
    "action": "action",
    keys.EPISODE: "episode_index",
    "step": "frame_index",
    keys.QVEL: "observation.velocity",
    keys.LAST_ACTION: "observation.last_action",
    keys.ACTION_QVEL: "action_qvel",
    keys.EEFT: "observation.eeft",
    keys.ENV_STATE: "observation.environment_state",
    ("next", "reward"): "next.reward",
}
_COLUMN_KEY = {column: key for key, column in KEY_MAP.items()}
#: LeRobot's own per-frame columns
_STANDARD = ("timestamp", "frame_index", "episode_index", "index", "task_index")
#: the LeRobot ALOHA task strings (gym-aloha); other tasks export their name
TASK_TEXT = {
    "transfer_cube": "Pick up the cube with the right arm and transfer it to the left arm.",
    "bimanual_insertion": "Insert the peg into the socket.",
}
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
_IMAGE = keys.IMAGE_KEY[-1]


# --------------------------------------------------------------------------------------------- helpers
def _key(k) -> tuple[str, ...]:
    return k if isinstance(k, tuple) else (k,)


def _column_of(key) -> str:
    key = _key(key)
    if len(key) == 1 and key[0] in KEY_MAP:
        return KEY_MAP[key[0]]
    if key in KEY_MAP:
        return KEY_MAP[key]
    if key[:2] == (keys.OBSERVATION_KEY, _IMAGE):
        return IMAGE_PREFIX + ".".join(key[2:])
    return ".".join(key)


def _key_of(column: str) -> tuple[str, ...]:
    if column in _COLUMN_KEY:
        return _key(_COLUMN_KEY[column])
    if column.startswith(IMAGE_PREFIX):
        return (keys.OBSERVATION_KEY, _IMAGE, column[len(IMAGE_PREFIX):])
    return tuple(column.split("."))


def _leaves(td: TensorDictBase) -> list[tuple[str, ...]]:
    return [_key(k) for k in td.keys(include_nested=True, leaves_only=True)]


def _is_image(key: tuple[str, ...]) -> bool:
    return _IMAGE in key[:-1]


def _tmp_sibling(path: Path, what: str) -> Path:
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.{what}")


def _replace_dir(tmp: Path, path: Path) -> None:
    if path.exists():
        old = _tmp_sibling(path, "old")
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)


# ----------------------------------------------------------------------------------------- parquet I/O
def _arrow_column(values: np.ndarray):
    import pyarrow as pa

    flat = pa.array(values.reshape(-1))
    if values.ndim == 1:
        return flat
    for size in reversed(values.shape[1:]):
        flat = pa.FixedSizeListArray.from_arrays(flat, size)
    return flat


def _numpy_column(column) -> np.ndarray:
    """A (chunked) arrow column of scalars or (nested, fixed or variable) lists -> an [N, ...] array."""
    import pyarrow as pa

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(arr)
    shape = []
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        flat = arr.flatten()
        shape.append(len(flat) // max(1, len(arr)))
        arr = flat
    values = arr.to_numpy(zero_copy_only=False)
    return np.ascontiguousarray(values.reshape(n, *shape))


def _write_parquet(columns: dict[str, Any], path: Path, pandas_index: str | None = None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({name: (v if isinstance(v, (pa.Array, list)) else _arrow_column(v)) for name, v in columns.items()})
    if pandas_index is not None:  # read back by pandas (LeRobot) with this column as the index
        meta = {
            "index_columns": [pandas_index], "column_indexes": [],
            "columns": [{"name": name, "field_name": name, "pandas_type": "unicode" if name == pandas_index else "int64",
                         "numpy_type": "object" if name == pandas_index else "int64", "metadata": None}
                        for name in table.column_names],
            "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0",
        }
        table = table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _read_parquets(files: Sequence[Path]):
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = [pq.read_table(f) for f in files]
    return pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]


# ------------------------------------------------------------------------------------------- video I/O
class _VideoWriter:
    """Frames [3, H, W] uint8 -> one mp4 (PyAV), with per-channel stats of the frames in [0, 1]."""

    def __init__(self, path: Path, fps: int, height: int, width: int, codec: str, crf: int):
        import av

        if height % 2 or width % 2:
            raise ValueError(f"mp4 (yuv420p) needs even image sizes, got {height}x{width}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream(codec, rate=fps)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.time_base = Fraction(1, fps)
        self.stream.options = {"crf": str(crf), "g": "2"}
        self.frames = 0
        self._sum = np.zeros(3)
        self._sq = np.zeros(3)
        self._min = np.full(3, np.inf)
        self._max = np.full(3, -np.inf)

    def write(self, frames: torch.Tensor) -> None:
        import av

        for frame in frames.numpy():
            x = frame.reshape(3, -1) / 255.0
            self._sum += x.mean(1)
            self._sq += (x ** 2).mean(1)
            self._min = np.minimum(self._min, x.min(1))
            self._max = np.maximum(self._max, x.max(1))
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame.transpose(1, 2, 0)), format="rgb24")
            video_frame.pts = self.frames
            video_frame.time_base = self.time_base
            for packet in self.stream.encode(video_frame):
                self.container.mux(packet)
            self.frames += 1

    def close(self) -> dict:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()
        n = max(1, self.frames)
        mean = self._sum / n
        std = np.sqrt(np.maximum(self._sq / n - mean ** 2, 0.0))

        def c(v):
            return [[[float(x)]] for x in v]  # LeRobot's image stats shape [3, 1, 1]

        return {"min": c(self._min), "max": c(self._max), "mean": c(mean), "std": c(std), "count": [self.frames]}


def _decode_into(path: Path, requests: list[tuple[float, int]], out: torch.Tensor, fps: float) -> None:
    """Decode ``path`` once; ``out[row]`` = the frame nearest to time ``t`` for each ``(t, row)``."""
    import av

    if not path.exists():
        raise FileNotFoundError(f"video file {path} is missing")
    requests = sorted(requests)
    tolerance = 0.5 / fps + 1e-4
    i = 0
    prev = None  # (time, av frame)

    def put(row, want, best):
        if abs(best[0] - want) > tolerance:
            raise ValueError(f"{path}: no frame at {want:.3f} s (nearest at {best[0]:.3f} s; the dataset's frames "
                             "and videos disagree)")
        if best[1] not in cache:
            cache.clear()
            rgb = best[1].to_ndarray(format="rgb24").transpose(2, 0, 1)
            cache[best[1]] = torch.from_numpy(np.ascontiguousarray(rgb))
        out[row] = cache[best[1]]

    cache: dict = {}
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        for frame in container.decode(stream):
            t = float(frame.pts * stream.time_base) if frame.pts is not None else float(frame.time)
            while i < len(requests) and requests[i][0] <= t:
                want, row = requests[i]
                best = prev if prev is not None and want - prev[0] < t - want else (t, frame)
                put(row, want, best)
                i += 1
            if i >= len(requests):
                break
            prev = (t, frame)
        while i < len(requests):  # past the last frame: the last one if close enough
            want, row = requests[i]
            if prev is None:
                raise ValueError(f"{path} holds no video frames")
            put(row, want, prev)
            i += 1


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
    instruction text goes to ``meta/tasks.parquet``. ``extras=False`` writes the plain LeRobot ALOHA
    features only (``observation.state``, ``action``, the cameras): no ``meta/sril_trl.json``, no extra
    columns; importing that back derives what is missing, like for any LeRobot dataset. Videos are encoded
    with ``codec`` (``"h264"``, or ``"libsvtav1"`` as LeRobot does) at quality ``crf``, keyframe every 2
    frames; all episodes go to ``chunk-000/file-000`` (parquet and one mp4 per camera).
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


def _feature(values: np.ndarray, column: str) -> dict:
    shape = list(values.shape[1:]) or [1]
    names = None
    if column in ("observation.state", "action", "observation.velocity", "observation.last_action", "action_qvel") \
            and shape == [len(JOINT_NAMES)]:
        names = {"motors": JOINT_NAMES}
    return {"dtype": str(values.dtype), "shape": shape, "names": names}


def _stats(values: np.ndarray) -> dict:
    x = values.reshape(len(values), -1).astype(np.float64)
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
            "std": x.std(0).tolist(), "count": [len(values)]}


def _export(data, root: Path, *, task, meta, extras, codec, crf, robot_type) -> dict:
    lengths = episode_lengths(data)
    n = int(data.shape[0])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    episode_index = np.repeat(np.arange(len(lengths)), lengths).astype(np.int64)
    frame_index = np.concatenate([np.arange(k) for k in lengths]).astype(np.int64)
    fps = LEROBOT_FPS
    columns: dict[str, np.ndarray] = {}
    for key in (keys.QPOS, "action"):
        columns[_column_of(key)] = data.get(key).numpy().astype(np.float32, copy=False)
    all_leaves = _leaves(data)
    images = [k for k in all_leaves if k[:2] == (keys.OBSERVATION_KEY, _IMAGE)]
    sidecar: dict[str, Any] = {"format": "sril_trl.lerobot/1", "meta": meta, "columns": {}, "final": {}}
    if extras:
        nxt_obs = ("next", keys.OBSERVATION_KEY)
        for key in all_leaves:
            if key in ((keys.QPOS[0], keys.QPOS[1]), ("action",)) or _is_image(key):
                continue
            value = data.get(key)
            if key[:2] == nxt_obs:  # the following step's observation: only each episode's last one is new
                root_key = key[1:]
                if root_key in all_leaves:
                    obs = data.get(root_key)
                    ends = torch.as_tensor(starts + np.asarray(lengths) - 1)
                    shifted = torch.ones(n, dtype=torch.bool)
                    shifted[ends] = False
                    if torch.equal(value[:-1][shifted[:-1]], obs[1:][shifted[:-1]]):
                        sidecar["final"][".".join(root_key)] = value[ends].tolist()
                        continue
            if key == (keys.EPISODE,) and np.array_equal(value.numpy(), episode_index):
                continue
            if key == ("step",) and np.array_equal(value.numpy(), frame_index):
                continue
            column = _column_of(key) if key not in ((keys.EPISODE,), ("step",)) else key[0]
            columns[column] = value.numpy()
            sidecar["columns"][column] = {"key": list(key), "shape": list(value.shape[1:]), "dtype": str(value.dtype)}
    columns.update(
        timestamp=(frame_index / fps).astype(np.float32),
        frame_index=frame_index,
        episode_index=episode_index,
        index=np.arange(n, dtype=np.int64),
        task_index=np.zeros(n, dtype=np.int64),
    )
    _write_parquet(columns, root / DATA_PATH.format(chunk_index=0, file_index=0))
    features = {name: _feature(values, name) for name, values in columns.items()}
    stats = {name: _stats(values) for name, values in columns.items() if values.dtype != np.bool_}

    episodes: dict[str, Any] = {
        "episode_index": np.arange(len(lengths), dtype=np.int64),
        "tasks": [[TASK_TEXT.get(task, task or "")] for _ in lengths],
        "length": np.asarray(lengths, dtype=np.int64),
        "data/chunk_index": np.zeros(len(lengths), dtype=np.int64),
        "data/file_index": np.zeros(len(lengths), dtype=np.int64),
        "dataset_from_index": starts,
        "dataset_to_index": starts + np.asarray(lengths, dtype=np.int64),
    }
    for key in images:
        column = _column_of(key)
        value = data.get(key)
        _, c, h, w = value.shape
        if c != 3 or value.dtype != torch.uint8:
            raise ValueError(f"{key}: expected uint8 [T, 3, H, W] images, got {value.dtype} {list(value.shape)}")
        writer = _VideoWriter(root / VIDEO_PATH.format(video_key=column, chunk_index=0, file_index=0),
                              fps, h, w, codec, crf)
        try:
            for start, length in zip(starts.tolist(), lengths):
                writer.write(value[start:start + length])
        finally:
            stats[column] = writer.close()
        features[column] = {
            "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w, "video.codec": "h264" if codec == "h264" else "av1",
                     "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                     "video.channels": 3, "has_audio": False},
        }
        episodes[f"videos/{column}/chunk_index"] = np.zeros(len(lengths), dtype=np.int64)
        episodes[f"videos/{column}/file_index"] = np.zeros(len(lengths), dtype=np.int64)
        episodes[f"videos/{column}/from_timestamp"] = (starts / fps).astype(np.float64)
        episodes[f"videos/{column}/to_timestamp"] = ((starts + np.asarray(lengths)) / fps).astype(np.float64)
    episodes["meta/episodes/chunk_index"] = np.zeros(len(lengths), dtype=np.int64)
    episodes["meta/episodes/file_index"] = np.zeros(len(lengths), dtype=np.int64)
    _write_parquet(episodes, root / "meta/episodes/chunk-000/file-000.parquet")
    _write_parquet({"task": [TASK_TEXT.get(task, task or "")], "task_index": np.zeros(1, dtype=np.int64)},
                   root / "meta/tasks.parquet", pandas_index="task")
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(lengths),
        "total_frames": n,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if images else None,
        "features": features,
    }
    atomic_write_json(info, root / "meta/info.json")
    atomic_write_json(stats, root / "meta/stats.json")
    if extras:
        sidecar["meta"] = {**meta, "task": task}
        atomic_write_json(sidecar, root / SIDECAR)
    return info


# -------------------------------------------------------------------------------------------- import
def _open(path: str | os.PathLike) -> tuple[Path, dict]:
    text = str(path)
    root = Path(path).expanduser()
    if not root.exists():
        if _REPO_ID.match(text) and not text.startswith((".", "/", "~")):
            raise ValueError(f"{text!r} is not a local folder; sril_trl never downloads: clone the dataset and "
                             "pass its path")
        raise FileNotFoundError(f"{root} does not exist")
    if not (root / "meta" / "info.json").is_file():
        raise ValueError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    info = json.loads((root / "meta" / "info.json").read_text())
    version = str(info.get("codebase_version", ""))
    if version not in ("v3.0", "v2.1"):
        raise ValueError(f"{root}: LeRobot codebase_version {version or '?'} is not supported (v3.0, v2.1)")
    return root, info


def _episode_rows(root: Path, info: dict) -> dict[int, dict]:
    meta = root / "meta"
    rows: list[dict] = []
    if (meta / "episodes").is_dir():
        for file in sorted((meta / "episodes").rglob("*.parquet")):
            rows.extend(_read_parquets([file]).to_pylist())
    elif (meta / "episodes.jsonl").exists():
        rows = [json.loads(line) for line in (meta / "episodes.jsonl").read_text().splitlines() if line.strip()]
    return {int(r["episode_index"]): r for r in rows}


def _video_file(root: Path, info: dict, row: dict | None, column: str, episode: int) -> tuple[Path, float]:
    """The mp4 holding ``episode`` of camera ``column`` and the episode's start time in it."""
    template = info.get("video_path")
    if not template:
        raise ValueError(f"{root}: info.json has video features but no video_path")
    if info["codebase_version"].startswith("v2"):
        chunk = episode // int(info.get("chunks_size", CHUNKS_SIZE))
        return root / template.format(episode_chunk=chunk, video_key=column, episode_index=episode), 0.0
    if row is None or f"videos/{column}/chunk_index" not in row:
        raise ValueError(f"{root}: meta/episodes has no video location of {column} for episode {episode}")
    path = root / template.format(video_key=column, chunk_index=int(row[f"videos/{column}/chunk_index"]),
                                  file_index=int(row[f"videos/{column}/file_index"]))
    return path, float(row.get(f"videos/{column}/from_timestamp") or 0.0)


def _resample_times(timestamps: np.ndarray) -> np.ndarray:
    duration = float(timestamps[-1] - timestamps[0])
    steps = int(math.floor(duration * LEROBOT_FPS + 1e-6)) + 1
    return timestamps[0] + np.arange(steps) * keys.DT


def _interp(times: np.ndarray, source_t: np.ndarray, values: np.ndarray, linear: bool) -> np.ndarray:
    if linear:
        flat = values.reshape(len(values), -1).astype(np.float64)
        outv = np.stack([np.interp(times, source_t, flat[:, j]) for j in range(flat.shape[1])], 1)
        return outv.reshape(len(times), *values.shape[1:]).astype(values.dtype)
    return values[_nearest(times, source_t)]


def _nearest(times: np.ndarray, source_t: np.ndarray) -> np.ndarray:
    idx = np.clip(np.searchsorted(source_t, times), 1, len(source_t) - 1)
    left = source_t[idx - 1]
    right = source_t[idx]
    return np.where(times - left <= right - times, idx - 1, idx)


def _plan(path, *, task, resample):
    """Everything but the pixels: (non-image step tensordict, meta, image plan)."""
    root, info = _open(path)
    features = info.get("features", {})
    for column, what in (("observation.state", "qpos, 14"), ("action", "14")):
        if column not in features:
            raise KeyError(f"{root} lacks the feature {column!r} ({what}); it has {sorted(features)}")
    sidecar = json.loads((root / SIDECAR).read_text()) if (root / SIDECAR).exists() else None
    source_meta = dict(sidecar["meta"]) if sidecar else {}
    task = task or source_meta.get("task")
    if not task:
        raise ValueError(f"{root} does not say which sril task it holds; pass task= (--task), e.g. transfer_cube")
    from sril_trl.envs import get_task

    env_state_dim = get_task(task).env_state_dim
    fps = float(info["fps"])
    if abs(fps - LEROBOT_FPS) > 1e-6 and not resample:
        raise ValueError(f"{root} is recorded at {fps:g} Hz but sril_trl runs at {LEROBOT_FPS} Hz (keys.DT = "
                         f"{keys.DT} s); pass resample=True (--resample) to resample it to {LEROBOT_FPS} Hz")
    resampling = abs(fps - LEROBOT_FPS) > 1e-6
    files = sorted((root / "data").rglob("*.parquet")) if (root / "data").is_dir() else []
    if not files:
        raise ValueError(f"{root} is not a LeRobot dataset (no data/**/*.parquet)")
    table = _read_parquets(files)
    for column in ("episode_index", "frame_index"):
        if column not in table.column_names:
            raise KeyError(f"{root} lacks the column {column!r}")
    cols = {name: _numpy_column(table.column(name)) for name in table.column_names
            if name in features or name in _STANDARD or (sidecar and name in sidecar["columns"])}
    order = np.lexsort((cols["frame_index"].reshape(-1), cols["episode_index"].reshape(-1))) \
        if "index" not in cols else np.argsort(cols["index"].reshape(-1), kind="stable")
    cols = {k: v[order] for k, v in cols.items()}
    state, action = cols["observation.state"], cols["action"]
    for column, value in (("observation.state", state), ("action", action)):
        if value.shape[1:] != (keys.ACTION_DIM,):
            raise ValueError(f"{root}: {column!r} has shape {list(value.shape[1:])}; the bimanual ViperX needs "
                             f"[{keys.ACTION_DIM}] (joint order {', '.join(JOINT_NAMES[:7])}, then right_...)")
    ep_col = cols["episode_index"].reshape(-1)
    if "timestamp" not in cols:
        cols["timestamp"] = (cols["frame_index"].reshape(-1) / fps).astype(np.float32)
    video_columns = [c for c, f in features.items() if f.get("dtype") == "video" and c.startswith(IMAGE_PREFIX)]
    image_columns = [c for c, f in features.items() if f.get("dtype") == "image"]
    if image_columns:
        raise ValueError(f"{root}: image features stored in parquet ({image_columns}) are not supported, only mp4 videos")
    rows = _episode_rows(root, info)
    extra = [c for c in cols if c not in _STANDARD and c not in ("observation.state", "action")]
    if not sidecar:  # a foreign dataset: keep only the columns we know, and numeric ones
        extra = [c for c in extra if c in _COLUMN_KEY and cols[c].dtype != np.bool_]
    dt_source = 1.0 / fps
    derived: set[str] = set()
    missing: set[str] = set()
    episodes, plans = [], []
    lengths_src = []
    start = 0
    for episode in np.unique(ep_col):
        sel = np.nonzero(ep_col == episode)[0]
        if len(sel) < 2:
            raise ValueError(f"{root}: episode {int(episode)} has {len(sel)} frame(s); at least 2 are needed")
        lengths_src.append(len(sel))
        t_src = cols["timestamp"][sel].reshape(-1).astype(np.float64)
        values = {c: cols[c][sel] for c in ("observation.state", "action", *extra)}
        times = _resample_times(t_src) if resampling else t_src
        if resampling:
            values = {c: _interp(times, t_src, v, v.dtype.kind == "f") for c, v in values.items()}
        n = len(times)
        dt = keys.DT if resampling else dt_source
        td = TensorDict({}, batch_size=[n])
        for c, v in values.items():
            key = tuple(sidecar["columns"][c]["key"]) if sidecar and c in sidecar["columns"] else _key_of(c)
            tensor = torch.from_numpy(np.ascontiguousarray(v))
            if sidecar and c in sidecar["columns"]:
                tensor = tensor.reshape(n, *sidecar["columns"][c]["shape"])
            elif key[0] == "next" and tensor.ndim == 1:
                tensor = tensor.unsqueeze(-1)
            td.set(key, tensor)
        qpos, act = td.get(keys.QPOS), td.get("action")
        if keys.EPISODE not in td.keys():
            td.set(keys.EPISODE, torch.full((n,), int(episode), dtype=torch.int64))
        if "step" not in td.keys():
            td.set("step", torch.arange(n))
        if keys.QVEL not in td.keys(include_nested=True):
            td.set(keys.QVEL, torch.cat([torch.zeros(1, keys.ACTION_DIM), torch.diff(qpos, dim=0) / dt], 0))
            derived.add("qvel")
        if keys.LAST_ACTION not in td.keys(include_nested=True):
            td.set(keys.LAST_ACTION, torch.cat([qpos[:1], act[:-1]], 0))
            derived.add("last_action")
        if keys.ACTION_QVEL not in td.keys():
            td.set(keys.ACTION_QVEL, (act - td.get(keys.LAST_ACTION)) / dt)
            derived.add("action_qvel")
        if keys.EEFT not in td.keys(include_nested=True):
            td.set(keys.EEFT, torch.zeros(n, 2))
            missing.add("eeft")
        if keys.ENV_STATE not in td.keys(include_nested=True):
            td.set(keys.ENV_STATE, torch.zeros(n, env_state_dim))
            missing.add("env_state")
        if not sidecar or not any(sidecar["columns"][c]["key"][0] == "done" for c in sidecar["columns"]):
            done = torch.zeros(n, 1, dtype=torch.bool)
            next_done = done.clone()
            next_done[-1] = True
            for key, value in (("done", done), ("terminated", done.clone()), ("truncated", done.clone()),
                               (("next", "done"), next_done), (("next", "terminated"), torch.zeros_like(next_done)),
                               (("next", "truncated"), next_done.clone())):
                if key not in td.keys(include_nested=True):
                    td.set(key, value)
        if ("next", "reward") not in td.keys(include_nested=True):
            td.set(("next", "reward"), torch.zeros(n, 1))
        obs = td.get(keys.OBSERVATION_KEY)
        for key in _leaves(obs):
            full = ("next", keys.OBSERVATION_KEY, *key)
            if full in td.keys(include_nested=True):
                continue
            final = (sidecar or {}).get("final", {}).get(".".join((keys.OBSERVATION_KEY, *key)))
            value = obs.get(key)
            last = torch.tensor(final[len(episodes)], dtype=value.dtype)[None] if final is not None else value[-1:]
            td.set(full, torch.cat([value[1:], last], 0))
        # images: for each output step, the source frame's time in its video file
        src_index = _nearest(times, t_src) if resampling else np.arange(n)
        plan = {}
        for column in video_columns:
            file, offset = _video_file(root, info, rows.get(int(episode)), column, int(episode))
            plan[column] = (file, [(offset + float(t_src[i]), start + k) for k, i in enumerate(src_index)])
        plans.append(plan)
        episodes.append(td)
        start += n
    if not episodes:
        raise ValueError(f"{root} holds no frames")
    data = torch.cat(episodes, 0)
    shapes = {}
    for column in video_columns:
        feature = features[column]
        shape = list(feature.get("shape", []))
        names = [str(x).lower() for x in (feature.get("names") or [])]
        if len(shape) != 3:
            raise ValueError(f"{root}: video feature {column} has shape {shape}, expected 3 dims")
        h, w = (shape[1], shape[2]) if names and names[0].startswith("channel") else (shape[0], shape[1])
        shapes[column] = (h, w)
    cameras = [c[len(IMAGE_PREFIX):] for c in video_columns]
    missing |= set(source_meta.get("missing", []))  # what an earlier import filled stays recorded
    derived |= set(source_meta.get("derived", [])) - missing
    derived_list = sorted(derived | missing)
    meta = dict(source_meta)
    meta.update(
        task=task,
        obs="pixels" if cameras else meta.get("obs", "state"),
        cameras=cameras if cameras else meta.get("cameras", []),
        dt=keys.DT,
        fps=LEROBOT_FPS,
        source="lerobot",
        derived=derived_list,
        missing=sorted(missing),
        lerobot={
            "path": str(root.resolve()),
            "codebase_version": info["codebase_version"],
            "fps": fps,
            "robot_type": info.get("robot_type"),
            "resampled": resampling,
            "source_episode_lengths": lengths_src,
            "tasks": sorted({t for r in rows.values() for t in (r.get("tasks") or [])}),
        },
    )
    meta.setdefault("control", "joint")
    if shapes:
        meta["image_size"] = list(next(iter(shapes.values())))
    notes = []
    if "eeft" in missing:
        notes.append("eeft (gripper torques) is absent: zeros; SPAM's min-max normalization maps the constant "
                     "dims to 0, so SPAM runs on the joint velocities alone")
    if "env_state" in missing:
        notes.append("env_state (object poses) is unknown: zeros; state policies need it, pixel policies do not")
    if derived:
        notes.append(f"derived at {LEROBOT_FPS} Hz: " + ", ".join(sorted(derived)))
    if resampling:
        notes.append(f"resampled from {fps:g} Hz to {LEROBOT_FPS} Hz (state/action linear, images nearest frame)")
    if notes:
        meta["lerobot"]["notes"] = notes
    return root, data, meta, {c: (plans, shapes[c]) for c in video_columns}


def _fill_images(data: TensorDictBase, images: dict, fps: float) -> None:
    for column, (plans, _) in images.items():
        out = data.get(_key_of(column))
        by_file: dict[Path, list] = {}
        for plan in plans:
            file, requests = plan[column]
            by_file.setdefault(file, []).extend(requests)
        for file, requests in by_file.items():
            logger.debug("decoding %s (%d frames)", file, len(requests))
            _decode_into(file, requests, out, fps)


def _with_image_slots(data: TensorDictBase, images: dict) -> TensorDict:
    template = data.clone(False)
    n = data.shape[0]
    for column, (_, (h, w)) in images.items():
        template.set(_key_of(column), torch.zeros((), dtype=torch.uint8).expand(n, 3, h, w))
    return template


def read_lerobot(path: str | os.PathLike, *, task: str | None = None, resample: bool = False) -> tuple[TensorDict, dict]:
    """A LeRobotDataset folder as ``(flat step tensordict, meta)`` in memory (see :func:`import_lerobot`).

    Examples:
        >>> from sril_trl.data.lerobot import read_lerobot
        >>> read_lerobot("lerobot/aloha_sim_transfer_cube_human", task="transfer_cube")
        Traceback (most recent call last):
        ...
        ValueError: 'lerobot/aloha_sim_transfer_cube_human' is not a local folder; sril_trl never downloads: clone the dataset and pass its path
    """
    root, data, meta, images = _plan(path, task=task, resample=resample)
    if images:
        data = _with_image_slots(data, images)
        for column in images:
            key = _key_of(column)
            data.set(key, torch.zeros(data.get(key).shape, dtype=torch.uint8))
        _fill_images(data, images, meta["lerobot"]["fps"])
    return data, meta


def import_lerobot(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    task: str | None = None,
    resample: bool = False,
    overwrite: bool = False,
) -> dict:
    """Import the local LeRobotDataset folder ``path`` (v3.0 or v2.1) as the sril dataset ``out``.

    ``task``: the sril task the demos are of (``transfer_cube``, ...; default: what an export of this
    library recorded). ``resample``: accept a dataset recorded at another rate than 50 Hz and resample it
    (else refused). Frames are decoded from the mp4s straight into the output's memory-mapped storage (a
    480x640 ALOHA set does not have to fit in RAM); the folder appears at ``out`` only when complete.
    Returns the ``meta.json`` written. ``path`` must be a local folder: a hub repo id is refused, nothing
    is ever downloaded.
    """
    out = Path(out)
    root, data, meta, images = _plan(path, task=task, resample=resample)
    _check_out(out, overwrite)
    tmp = _tmp_sibling(out, "writing")
    tmp.mkdir()
    try:
        storage = _with_image_slots(data, images).memmap_like(tmp / STORAGE_DIR, num_threads=0)
        for key in _leaves(data):
            storage.get(key).copy_(data.get(key))
        _fill_images(storage, images, meta["lerobot"]["fps"])
        lengths = episode_lengths(data)
        meta.update(format=FORMAT, episodes=len(lengths), episode_lengths=lengths, total_steps=int(data.shape[0]),
                    saved_at=time.strftime("%Y-%m-%dT%H:%M:%S"), complete=True)
        atomic_write_json(meta, tmp / META_FILE)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("imported %s -> %s: %d episodes, %d steps%s", root, out, len(lengths), data.shape[0],
                f" (derived: {', '.join(meta['derived'])})" if meta["derived"] else "")
    return meta
