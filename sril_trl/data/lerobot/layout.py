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
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
SIDECAR = "meta/sril_trl.json"
IMAGE_PREFIX = "observation.images."
#: LeRobot's per-feature statistics (``lerobot.datasets.compute_stats``, 0.4.x): ``q01`` .. ``q99`` are the
#: quantiles 0.01, 0.10, 0.50, 0.90, 0.99
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_KEYS = ("min", "max", "mean", "std", "count", *(f"q{round(q * 100):02d}" for q in QUANTILES))
#: the index column pandas writes for an unnamed index (LeRobot's tasks.parquet is indexed by the task text)
PANDAS_INDEX = "__index_level_0__"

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
    """[N, ...] -> an arrow column: scalars for [N] and [N, 1] (LeRobot reads every shape-[1] feature as a
    scalar column), fixed-size lists otherwise."""
    import pyarrow as pa

    flat = pa.array(values.reshape(-1))
    if values.ndim == 1 or values.shape[1:] == (1,):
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


def _write_parquet(columns: dict[str, Any], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({name: (v if isinstance(v, (pa.Array, list)) else _arrow_column(v)) for name, v in columns.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _write_tasks(texts: Sequence[str], path: Path) -> None:
    """``meta/tasks.parquet`` as LeRobot writes it (``pd.DataFrame({"task_index": ...}, index=texts).to_parquet``):
    a ``task_index`` column and the task text as the unnamed pandas index, without needing pandas."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"task_index": pa.array(np.arange(len(texts), dtype=np.int64)),
                      PANDAS_INDEX: pa.array(list(texts), type=pa.string())})
    meta = {
        "index_columns": [PANDAS_INDEX],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": None, "field_name": PANDAS_INDEX, "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0",
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()}), path)


def _read_task_texts(root: Path) -> list[str]:
    """The task texts of ``meta/tasks.parquet`` (LeRobot's index column, or an older sril export's ``task``
    column) or of v2.1's ``meta/tasks.jsonl``, in task_index order; [] if neither is there."""
    path = root / TASKS_PATH
    if path.is_file():
        table = _read_parquets([path])
        name = next((c for c in ("task", PANDAS_INDEX) if c in table.column_names), None)
        if name is None and table.schema.metadata and b"pandas" in table.schema.metadata:
            index = json.loads(table.schema.metadata[b"pandas"]).get("index_columns") or []
            name = next((c for c in index if isinstance(c, str) and c in table.column_names), None)
        if name is None:
            return []
        rows = table.to_pylist()
        rows.sort(key=lambda r: r.get("task_index", 0))
        return [str(r[name]) for r in rows]
    path = root / "meta" / "tasks.jsonl"
    if path.is_file():
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        return [str(r["task"]) for r in sorted(rows, key=lambda r: r.get("task_index", 0))]
    return []


# ---------------------------------------------------------------------------------------------- stats
def _quantiles_of_sorted(x: np.ndarray) -> list[np.ndarray]:
    """numpy's default ("linear") quantiles of ``x`` sorted along axis 0."""
    n = len(x)
    out = []
    for q in QUANTILES:
        h = (n - 1) * q
        lo = int(np.floor(h))
        hi = min(lo + 1, n - 1)
        out.append(x[lo] + (h - lo) * (x[hi] - x[lo]))
    return out


def _column_stats(values: np.ndarray) -> dict:
    """LeRobot's stats of a per-frame feature ``values`` [N, ...]: ``min``/``max`` (the column's dtype), ``mean``,
    ``std`` (population), ``q01`` .. ``q99`` (exact, numpy's linear rule) per element, each of the feature's
    shape (``[1]`` for a scalar), and ``count`` ``[N]``."""
    n = len(values)
    shape = values.shape[1:] or (1,)
    x = values.reshape(n, -1)
    f = x.astype(np.float64)
    stats = {"min": x.min(0).reshape(shape).tolist(), "max": x.max(0).reshape(shape).tolist(),
             "mean": f.mean(0).reshape(shape).tolist(), "std": f.std(0).reshape(shape).tolist(), "count": [n]}
    for key, value in zip(STAT_KEYS[5:], _quantiles_of_sorted(np.sort(f, axis=0))):
        stats[key] = value.reshape(shape).tolist()
    return stats


def _histogram_stats(hist: np.ndarray, frames: int) -> dict:
    """LeRobot's image stats (per channel, values in [0, 1], shape [3, 1, 1]) from per-channel histograms
    ``hist`` [3, 256] of uint8 pixels: exact (a uint8 histogram loses nothing)."""
    values = np.arange(256, dtype=np.float64)
    n = hist.sum(1)
    mean = (hist * values).sum(1) / n
    std = np.sqrt(np.maximum((hist * values ** 2).sum(1) / n - mean ** 2, 0.0))
    cum = np.cumsum(hist, 1)

    def order_stat(c, k):  # the k-th smallest pixel (0-based) of channel c
        return float(np.searchsorted(cum[c], k, side="right"))

    def c3(v):
        return [[[float(x) / 255.0]] for x in v]

    stats = {"min": c3([np.nonzero(h)[0][0] for h in hist]), "max": c3([np.nonzero(h)[0][-1] for h in hist]),
             "mean": c3(mean), "std": c3(std), "count": [int(frames)]}
    for key, q in zip(STAT_KEYS[5:], QUANTILES):
        row = []
        for c in range(3):
            h = (n[c] - 1) * q
            lo = int(np.floor(h))
            a, b = order_stat(c, lo), order_stat(c, min(lo + 1, n[c] - 1))
            row.append(a + (h - lo) * (b - a))
        stats[key] = c3(row)
    return stats


def _read_parquets(files: Sequence[Path]):
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = [pq.read_table(f) for f in files]
    return pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]


# ------------------------------------------------------------------------------------------- video I/O
class _VideoWriter:
    """Frames [3, H, W] uint8 -> one mp4 (PyAV), with LeRobot's per-channel stats of the frames in [0, 1]:
    :meth:`write` returns those of the frames it was given (an episode), :meth:`close` those of all."""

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
        self._hist = np.zeros((3, 256), dtype=np.int64)

    def write(self, frames: torch.Tensor) -> dict:
        import av

        hist = np.zeros((3, 256), dtype=np.int64)
        for frame in frames.numpy():
            for c in range(3):
                hist[c] += np.bincount(frame[c].reshape(-1), minlength=256)
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame.transpose(1, 2, 0)), format="rgb24")
            video_frame.pts = self.frames
            video_frame.time_base = self.time_base
            for packet in self.stream.encode(video_frame):
                self.container.mux(packet)
            self.frames += 1
        self._hist += hist
        return _histogram_stats(hist, len(frames))

    def close(self) -> dict:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()
        return _histogram_stats(self._hist, self.frames)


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
