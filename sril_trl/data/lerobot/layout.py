"""LeRobotDataset v3.0 layout: constants, the key mapping, parquet and mp4 I/O (see :mod:`sril_trl.data.lerobot`)."""
from __future__ import annotations

import json
import logging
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
from tensordict import TensorDictBase

from sril_trl import keys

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
