"""Import a local LeRobotDataset folder (v3.0 or v2.1) into this library's layout (see :mod:`sril_trl.data.lerobot`)."""
from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from sril_trl import keys
from sril_trl.data.demos import (
    CHECKSUM_ALGORITHM,
    FORMAT,
    META_CHECKSUM,
    META_FILE,
    STORAGE_DIR,
    atomic_write_json,
    episode_lengths,
    file_checksums,
    meta_checksum,
)
from sril_trl.data.lerobot.layout import (
    LEROBOT_FPS,
    CHUNKS_SIZE,
    SIDECAR,
    IMAGE_PREFIX,
    JOINT_NAMES,
    TASK_TEXT,
    _COLUMN_KEY,
    _STANDARD,
    _REPO_ID,
    _key_of,
    _leaves,
    _tmp_sibling,
    _replace_dir,
    _check_out,
    _numpy_column,
    _read_parquets,
    _read_task_texts,
    _decode_into,
)
from sril_trl.data.lerobot.signals import (
    add_next_observation,
    columns_to_steps,
    derive_signals,
    fill_absent_signals,
    import_notes,
)
from sril_trl.data.lerobot.timing import check_timestamps, interpolate, needs_resampling, nearest_frames, resample_times

logger = logging.getLogger(__name__)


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
    raw = info.get("fps")
    try:
        fps = float(raw) if not isinstance(raw, bool) else math.nan
    except (TypeError, ValueError):
        fps = math.nan
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"{root / 'meta' / 'info.json'}: fps must be a positive, finite number of frames per "
                         f"second, got {json.dumps(raw)}")
    return root, info


def _recorded_tasks(sidecar: dict | None, texts: list[str]) -> set[str]:
    """The sril task(s) a dataset says it holds: an export's ``meta/sril_trl.json``, else the known tasks
    whose LeRobot instruction text (:data:`~sril_trl.data.lerobot.layout.TASK_TEXT`) or name (what an export
    of a task without one writes) the dataset's tasks are."""
    if sidecar and (sidecar.get("meta") or {}).get("task"):
        return {str(sidecar["meta"]["task"])}
    from sril_trl.envs import get_task

    by_text = {text: name for name, text in TASK_TEXT.items()}
    out = set()
    for text in texts:
        if text in by_text:
            out.add(by_text[text])
            continue
        try:
            out.add(get_task(text).name)
        except ValueError:
            pass
    return out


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


def _plan(path, *, task, resample, force_task=False):
    """Everything but the pixels: (root, non-image step tensordict, meta, image plan)."""
    root, info = _open(path)
    features = info.get("features", {})
    _check_required_features(root, features)
    sidecar = json.loads((root / SIDECAR).read_text()) if (root / SIDECAR).exists() else None
    source_meta = _source_meta(sidecar)
    rows = _episode_rows(root, info)
    texts = _task_texts(root, rows)
    recorded = _recorded_tasks(sidecar, texts)
    task = _resolve_task(root, task, recorded, force_task)
    from sril_trl.envs import get_task

    env_state_dim = get_task(task).env_state_dim
    fps = float(info["fps"])
    resampling = needs_resampling(root, fps, resample)
    cols = _read_columns(root, features, sidecar)
    _check_columns(root, cols, features, task, env_state_dim)
    if "timestamp" not in cols:
        cols["timestamp"] = (cols["frame_index"].reshape(-1) / fps).astype(np.float32)
    video_columns = [c for c, f in features.items() if f.get("dtype") == "video" and c.startswith(IMAGE_PREFIX)]
    extra = _extra_columns(cols, sidecar)
    episodes = _read_episodes(root, info, rows, cols, extra, video_columns, sidecar, fps=fps,
                              resampling=resampling, env_state_dim=env_state_dim)
    data = torch.cat(episodes.steps, 0)
    shapes = _video_shapes(root, features, video_columns)
    meta = _import_meta(root, info, source_meta, episodes, task=task, recorded=recorded, texts=texts,
                        cameras=[c[len(IMAGE_PREFIX):] for c in video_columns], shapes=shapes, fps=fps,
                        resampling=resampling)
    return root, data, meta, {c: (episodes.image_requests, shapes[c]) for c in video_columns}


def _check_required_features(root: Path, features: dict) -> None:
    for column, what in (("observation.state", "qpos, 14"), ("action", "14")):
        if column not in features:
            raise KeyError(f"{root} lacks the feature {column!r} ({what}); it has {sorted(features)}")


def _source_meta(sidecar: dict | None) -> dict:
    """The ``meta.json`` an export carried (in its sidecar), less what describes the source's own files."""
    source_meta = dict(sidecar["meta"]) if sidecar else {}
    for stale in ("checksums", META_CHECKSUM):  # of the source's files and metadata: the import writes its own
        source_meta.pop(stale, None)
    return source_meta


def _task_texts(root: Path, rows: dict[int, dict]) -> list[str]:
    """The dataset's task texts (``meta/tasks``, then the episodes'), each once, in order."""
    texts = [*_read_task_texts(root), *(t for r in rows.values() for t in (r.get("tasks") or []))]
    return list(dict.fromkeys(texts))


def _resolve_task(root: Path, task: str | None, recorded: set[str], force_task: bool) -> str:
    """The sril task to import as: ``task``, which must be the recorded one unless ``force_task``; else the
    recorded one."""
    if task and recorded and task not in recorded and not force_task:
        raise ValueError(f"{root} records the task {' / '.join(sorted(recorded))}, not {task}; pass "
                         f"force_task=True (--force-task) to import it as {task} anyway")
    if not task and len(recorded) == 1:
        task = next(iter(recorded))
    if not task:
        raise ValueError(f"{root} does not say which sril task it holds; pass task= (--task), e.g. transfer_cube")
    return task


def _read_columns(root: Path, features: dict, sidecar: dict | None) -> dict[str, np.ndarray]:
    """The parquet columns to import (the features, LeRobot's own, an export's extras), in step order."""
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
    return {k: v[order] for k, v in cols.items()}


def _check_columns(root: Path, cols: dict[str, np.ndarray], features: dict, task: str, env_state_dim: int) -> None:
    """Refuse what the bimanual ViperX env cannot use: state or action not [14], images stored in parquet,
    object state of another size than the task's."""
    state, action = cols["observation.state"], cols["action"]
    for column, value in (("observation.state", state), ("action", action)):
        if value.shape[1:] != (keys.ACTION_DIM,):
            raise ValueError(f"{root}: {column!r} has shape {list(value.shape[1:])}; the bimanual ViperX needs "
                             f"[{keys.ACTION_DIM}] (joint order {', '.join(JOINT_NAMES[:7])}, then right_...)")
    image_columns = [c for c, f in features.items() if f.get("dtype") == "image"]
    if image_columns:
        raise ValueError(f"{root}: image features stored in parquet ({image_columns}) are not supported, only mp4 videos")
    env_column = "observation.environment_state"
    if env_column in cols and cols[env_column].shape[1:] != (env_state_dim,):
        raise ValueError(f"{root}: {env_column!r} has shape {list(cols[env_column].shape[1:])}; the object state "
                         f"of {task} is [{env_state_dim}] (is the dataset of another task?)")


def _extra_columns(cols: dict[str, np.ndarray], sidecar: dict | None) -> list[str]:
    """The columns imported besides state and action: an export's all, a foreign dataset's known numeric ones."""
    extra = [c for c in cols if c not in _STANDARD and c not in ("observation.state", "action")]
    if not sidecar:  # a foreign dataset: keep only the columns we know, and numeric ones
        extra = [c for c in extra if c in _COLUMN_KEY and cols[c].dtype != np.bool_]
    return extra


class _Episodes(NamedTuple):
    """The episodes read by :func:`_read_episodes`."""

    #: each episode's steps, images left out
    steps: list[TensorDict]
    #: each episode's image plan: camera column -> (mp4 file, [(time in the file, output step)])
    image_requests: list[dict]
    #: each episode's frame count in the source (before resampling)
    source_lengths: list[int]
    #: the signals derived from others, and those filled with zeros
    derived: set[str]
    missing: set[str]


def _read_episodes(root: Path, info: dict, rows: dict[int, dict], cols: dict[str, np.ndarray], extra: list[str],
                   video_columns: list[str], sidecar: dict | None, *, fps: float, resampling: bool,
                   env_state_dim: int) -> _Episodes:
    """Each episode of ``cols`` as steps of this library (resampled to its rate if ``resampling``), with
    what is missing derived or filled, and where its video frames are."""
    ep_col = cols["episode_index"].reshape(-1)
    out = _Episodes(steps=[], image_requests=[], source_lengths=[], derived=set(), missing=set())
    start = 0
    for episode in np.unique(ep_col):
        sel = np.nonzero(ep_col == episode)[0]
        if len(sel) < 2:
            raise ValueError(f"{root}: episode {int(episode)} has {len(sel)} frame(s); at least 2 are needed")
        out.source_lengths.append(len(sel))
        t_src = cols["timestamp"][sel].reshape(-1).astype(np.float64)
        check_timestamps(root, int(episode), t_src, fps)
        values = {c: cols[c][sel] for c in ("observation.state", "action", *extra)}
        times = resample_times(t_src) if resampling else t_src
        if resampling:
            values = {c: interpolate(times, t_src, v, v.dtype.kind == "f") for c, v in values.items()}
        n = len(times)
        td = columns_to_steps(values, n, sidecar)
        derive_signals(td, int(episode), keys.DT if resampling else 1.0 / fps, out.derived)
        fill_absent_signals(td, env_state_dim, sidecar, out.missing)
        add_next_observation(td, sidecar, len(out.steps))
        # images: for each output step, the source frame's time in its video file
        src_index = nearest_frames(times, t_src) if resampling else np.arange(n)
        plan = {}
        for column in video_columns:
            file, offset = _video_file(root, info, rows.get(int(episode)), column, int(episode))
            plan[column] = (file, [(offset + float(t_src[i]), start + k) for k, i in enumerate(src_index)])
        out.image_requests.append(plan)
        out.steps.append(td)
        start += n
    if not out.steps:
        raise ValueError(f"{root} holds no frames")
    return out


def _video_shapes(root: Path, features: dict, video_columns: list[str]) -> dict[str, tuple[int, int]]:
    """(H, W) of each camera, from its feature's shape (HWC, or CHW when its names say so)."""
    shapes = {}
    for column in video_columns:
        feature = features[column]
        shape = list(feature.get("shape", []))
        names = [str(x).lower() for x in (feature.get("names") or [])]
        if len(shape) != 3:
            raise ValueError(f"{root}: video feature {column} has shape {shape}, expected 3 dims")
        h, w = (shape[1], shape[2]) if names and names[0].startswith("channel") else (shape[0], shape[1])
        shapes[column] = (h, w)
    return shapes


def _import_meta(root: Path, info: dict, source_meta: dict, episodes: _Episodes, *, task: str, recorded: set[str],
                 texts: list[str], cameras: list[str], shapes: dict, fps: float, resampling: bool) -> dict:
    """The imported dataset's ``meta.json``: an export's own meta, updated with what this import did."""
    missing = episodes.missing | set(source_meta.get("missing", []))  # what an earlier import filled stays recorded
    derived = episodes.derived | (set(source_meta.get("derived", [])) - missing)
    meta = dict(source_meta)
    meta.update(
        task=task,
        obs="pixels" if cameras else meta.get("obs", "state"),
        cameras=cameras if cameras else meta.get("cameras", []),
        dt=keys.DT,
        fps=LEROBOT_FPS,
        source="lerobot",
        derived=sorted(derived | missing),
        missing=sorted(missing),
        lerobot={
            "path": str(root.resolve()),
            "codebase_version": info["codebase_version"],
            "fps": fps,
            "robot_type": info.get("robot_type"),
            "resampled": resampling,
            "source_episode_lengths": episodes.source_lengths,
            "tasks": sorted(texts),
        },
    )
    meta.setdefault("control", "joint")
    if shapes:
        meta["image_size"] = list(next(iter(shapes.values())))
    if recorded and task not in recorded:
        meta["lerobot"]["recorded_task"] = " / ".join(sorted(recorded))
    notes = import_notes(missing, derived, task=task, recorded=recorded, fps=fps, resampling=resampling)
    if notes:
        meta["lerobot"]["notes"] = notes
    return meta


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


def read_lerobot(
    path: str | os.PathLike, *, task: str | None = None, resample: bool = False, force_task: bool = False
) -> tuple[TensorDict, dict]:
    """A LeRobotDataset folder as ``(flat step tensordict, meta)`` in memory (see :func:`import_lerobot`).

    Examples:
        >>> from sril_trl.data.lerobot import read_lerobot
        >>> read_lerobot("lerobot/aloha_sim_transfer_cube_human", task="transfer_cube")
        Traceback (most recent call last):
        ...
        ValueError: 'lerobot/aloha_sim_transfer_cube_human' is not a local folder; sril_trl never downloads: clone the dataset and pass its path
    """
    root, data, meta, images = _plan(path, task=task, resample=resample, force_task=force_task)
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
    force_task: bool = False,
    overwrite: bool = False,
) -> dict:
    """Import the local LeRobotDataset folder ``path`` (v3.0 or v2.1) as the sril dataset ``out``.

    ``task``: the sril task the demos are of (``transfer_cube``, ...; default: what the dataset records: an
    export's ``meta/sril_trl.json``, or a task whose LeRobot instruction text it carries). A ``task`` that
    contradicts the recorded one is refused unless ``force_task=True``. ``resample``: accept a dataset
    recorded at another rate than 50 Hz and resample it (else refused). ``info.json``'s ``fps`` must be
    positive and finite and every episode's timestamps must agree with it (median interval within 1%), with
    or without ``resample``. The written ``meta.json`` records fresh checksums of the storage files (``sril
    verify`` checks them). Frames are decoded from the mp4s straight into the output's memory-mapped storage
    (a 480x640 ALOHA set does not have to fit in RAM); the folder appears at ``out`` only when complete.
    Returns the ``meta.json`` written. ``path`` must be a local folder: a hub repo id is refused, nothing
    is ever downloaded.
    """
    out = Path(out)
    root, data, meta, images = _plan(path, task=task, resample=resample, force_task=force_task)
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
                    saved_at=time.strftime("%Y-%m-%dT%H:%M:%S"),
                    checksums={"algorithm": CHECKSUM_ALGORITHM, "files": file_checksums(tmp / STORAGE_DIR)},
                    complete=True)
        meta[META_CHECKSUM] = meta_checksum(meta)
        atomic_write_json(meta, tmp / META_FILE)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("imported %s -> %s: %d episodes, %d steps%s", root, out, len(lengths), data.shape[0],
                f" (derived: {', '.join(meta['derived'])})" if meta["derived"] else "")
    return meta
