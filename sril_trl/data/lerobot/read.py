"""Import a local LeRobotDataset folder (v3.0 or v2.1) into this library's layout (see :mod:`sril_trl.data.lerobot`)."""
from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from pathlib import Path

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


#: a dataset's timestamps and its declared fps agree when the median frame interval is within this fraction of 1/fps
FPS_RTOL = 0.01


def _check_timestamps(root: Path, episode: int, t: np.ndarray, fps: float) -> None:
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


def _plan(path, *, task, resample, force_task=False):
    """Everything but the pixels: (non-image step tensordict, meta, image plan)."""
    root, info = _open(path)
    features = info.get("features", {})
    for column, what in (("observation.state", "qpos, 14"), ("action", "14")):
        if column not in features:
            raise KeyError(f"{root} lacks the feature {column!r} ({what}); it has {sorted(features)}")
    sidecar = json.loads((root / SIDECAR).read_text()) if (root / SIDECAR).exists() else None
    source_meta = dict(sidecar["meta"]) if sidecar else {}
    for stale in ("checksums", META_CHECKSUM):  # of the source's files and metadata: the import writes its own
        source_meta.pop(stale, None)
    rows = _episode_rows(root, info)
    texts = [*_read_task_texts(root), *(t for r in rows.values() for t in (r.get("tasks") or []))]
    texts = list(dict.fromkeys(texts))  # each once, in order
    recorded = _recorded_tasks(sidecar, texts)
    if task and recorded and task not in recorded and not force_task:
        raise ValueError(f"{root} records the task {' / '.join(sorted(recorded))}, not {task}; pass "
                         f"force_task=True (--force-task) to import it as {task} anyway")
    if not task and len(recorded) == 1:
        task = next(iter(recorded))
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
    env_column = "observation.environment_state"
    if env_column in cols and cols[env_column].shape[1:] != (env_state_dim,):
        raise ValueError(f"{root}: {env_column!r} has shape {list(cols[env_column].shape[1:])}; the object state "
                         f"of {task} is [{env_state_dim}] (is the dataset of another task?)")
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
        _check_timestamps(root, int(episode), t_src, fps)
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
            "tasks": sorted(texts),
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
    if recorded and task not in recorded:
        meta["lerobot"]["recorded_task"] = " / ".join(sorted(recorded))
        notes.append(f"imported as {task} although the dataset records {' / '.join(sorted(recorded))} (force_task)")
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
