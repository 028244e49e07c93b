"""Demonstration datasets on disk: a TorchRL replay buffer over a memory-mapped TED tensordict.

A dataset folder holds ``storage/`` (the flat steps, :meth:`TensorDict.memmap` layout, opened in place
by a :class:`~torchrl.data.LazyMemmapStorage`) and ``meta.json`` (task, observation config, expert success
rate, episode lengths, ...). Folders are written under a temporary name and renamed when complete, so a
half-written dataset is never mistaken for a good one.

Examples:
    >>> import tempfile, os
    >>> from sril_trl.data import load_demos, load_meta, save_demos
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> path = os.path.join(tempfile.mkdtemp(), "demos")
    >>> _ = save_demos(synthetic_dataset([10, 12]), path, {"task": "transfer_cube"})
    >>> rb = load_demos(path, batch_size=4)
    >>> len(rb), rb.sample()["action"].shape, load_meta(path)["episode_lengths"]
    (22, torch.Size([4, 14]), [10, 12])
"""
from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from sril_trl import keys

__all__ = [
    "FORMAT",
    "save_demos",
    "load_demos",
    "load_meta",
    "load_episodes",
    "episode_lengths",
    "split_episodes",
    "atomic_write_json",
]

FORMAT = "sril_trl.demos/1"
META_FILE = "meta.json"
STORAGE_DIR = "storage"


def atomic_write_json(obj: Any, path: str | os.PathLike) -> None:
    """Write JSON to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=_json_default)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_default(obj):
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


def episode_lengths(data: TensorDictBase, episode_key=keys.EPISODE) -> list[int]:
    """Lengths of the consecutive episodes of a flat step tensordict."""
    ids = data.get(episode_key).reshape(-1)
    if ids.numel() == 0:
        return []
    _, counts = torch.unique_consecutive(ids, return_counts=True)
    return counts.tolist()


def split_episodes(data: TensorDictBase, episode_key=keys.EPISODE) -> list[TensorDictBase]:
    """The episodes of a flat step tensordict, in storage order."""
    return list(data.split(episode_lengths(data, episode_key), 0))


def save_demos(
    data: TensorDictBase, path: str | os.PathLike, meta: dict | None = None, *, overwrite: bool = False
) -> dict:
    """Write flat TED steps and their metadata to ``path`` atomically; returns the metadata written."""
    path = Path(path)
    if data.ndim != 1:
        raise ValueError(f"demos must be flat over steps (1 batch dim), got batch_size {list(data.batch_size)}")
    for key in ("action", keys.EPISODE, ("next", "done")):
        if key not in data.keys(include_nested=True):
            raise KeyError(f"demos lack the key {key!r} (TED layout with an 'episode' index expected)")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.writing")
    tmp.mkdir()
    try:
        data.memmap(tmp / STORAGE_DIR, num_threads=0)
        meta = dict(meta or {})
        lengths = episode_lengths(data)
        meta.update(
            format=FORMAT,
            episodes=len(lengths),
            episode_lengths=lengths,
            total_steps=int(data.shape[0]),
            saved_at=time.strftime("%Y-%m-%dT%H:%M:%S"),
            complete=True,
        )
        atomic_write_json(meta, tmp / META_FILE)
        if path.exists():
            old = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.old")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


def load_meta(path: str | os.PathLike) -> dict:
    """The metadata of a complete dataset; a clear error for a missing or unfinished one."""
    path = Path(path)
    meta_file = path / META_FILE
    if not meta_file.exists():
        raise FileNotFoundError(f"{path} is not a sril_trl demo dataset (no {META_FILE})")
    meta = json.loads(meta_file.read_text())
    if not meta.get("complete") or meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a complete {FORMAT} dataset")
    return meta


def load_episodes(path: str | os.PathLike) -> TensorDictBase:
    """The dataset's flat steps as a memory-mapped tensordict (read in place, not copied)."""
    load_meta(path)
    return TensorDict.load_memmap(Path(path) / STORAGE_DIR)


def load_demos(path: str | os.PathLike, **buffer_kwargs) -> TensorDictReplayBuffer:
    """Reopen a dataset as a :class:`~torchrl.data.TensorDictReplayBuffer` over its memmap storage.

    Keyword arguments go to the replay buffer (``sampler``, ``batch_size``, ``transform``, ...).
    """
    data = load_episodes(path)
    storage = LazyMemmapStorage(
        data.shape[0], scratch_dir=Path(path) / STORAGE_DIR, existsok=True, auto_cleanup=False
    )
    # LazyMemmapStorage.loads copies the data into a fresh memmap; we open the stored one in place.
    storage._storage = data
    storage.initialized = True
    storage._len = data.shape[0]
    return TensorDictReplayBuffer(storage=storage, **buffer_kwargs)
