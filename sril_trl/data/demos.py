"""Demonstration datasets on disk: a TorchRL replay buffer over a memory-mapped TED tensordict.

A dataset folder holds ``storage/`` (the flat steps, :meth:`TensorDict.memmap` layout, opened in place
by a :class:`~torchrl.data.LazyMemmapStorage`) and ``meta.json`` (task, observation config, expert success
rate, episode lengths, ..., and a blake2b checksum of every storage file). Folders are written under a
temporary name and renamed when complete, so a half-written dataset is never mistaken for a good one.

Opening a dataset (:func:`load_episodes`, :func:`load_demos`) always checks every storage file against the
shape and dtype recorded for it (a truncated or missing file is an error naming it, never zeros) and maps the
files read-only and copy-on-write: nothing on disk is ever modified by a reader. :func:`verify_dataset`
(``sril verify DIR``, or ``load_demos(DIR, verify=True)``) also checks the checksums. Datasets written before
checksums were recorded still load (sizes checked only).

Examples:
    >>> import tempfile, os
    >>> from sril_trl.data import load_demos, load_meta, save_demos
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> path = os.path.join(tempfile.mkdtemp(), "demos")
    >>> _ = save_demos(synthetic_dataset([10, 12]), path, {"task": "transfer_cube"})
    >>> rb = load_demos(path, batch_size=4)
    >>> len(rb), rb.sample()["action"].shape, load_meta(path)["episode_lengths"]
    (22, torch.Size([4, 14]), [10, 12])
    >>> verify_dataset(path)["checksums"]
    'ok'
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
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
from sril_trl.errors import DataIntegrityError

__all__ = [
    "FORMAT",
    "save_demos",
    "load_demos",
    "load_meta",
    "load_episodes",
    "episode_lengths",
    "split_episodes",
    "atomic_write_json",
    "verify_dataset",
    "file_checksums",
]

logger = logging.getLogger(__name__)

FORMAT = "sril_trl.demos/1"
META_FILE = "meta.json"
STORAGE_DIR = "storage"
#: checksum of the storage files recorded in meta.json ("checksums")
CHECKSUM_ALGORITHM = "blake2b"
_CHUNK = 1 << 22
#: entries every dataset has (the TED layout with an episode index)
REQUIRED_KEYS = ("action", keys.EPISODE, ("next", "done"))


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
    for key in REQUIRED_KEYS:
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
            checksums={"algorithm": CHECKSUM_ALGORITHM, "files": file_checksums(tmp / STORAGE_DIR)},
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


def _read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise DataIntegrityError(f"{path} is missing ({what})")
    try:
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise DataIntegrityError(f"{path} is not valid JSON ({what}): {err}") from None


def load_meta(path: str | os.PathLike) -> dict:
    """The metadata of a complete dataset; a clear error for a missing or unfinished one."""
    path = Path(path)
    meta_file = path / META_FILE
    if not meta_file.exists():
        raise FileNotFoundError(f"{path} is not a sril_trl demo dataset (no {META_FILE})")
    meta = _read_json(meta_file, "the dataset's metadata")
    if not isinstance(meta, dict) or not meta.get("complete") or meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a complete {FORMAT} dataset")
    return meta


def file_checksums(folder: str | os.PathLike) -> dict[str, str]:
    """``{relative path: blake2b hex digest}`` of every file under ``folder`` (sorted)."""
    folder = Path(folder)
    out = {}
    for file in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest = hashlib.blake2b(digest_size=32)
        with open(file, "rb") as f:
            while chunk := f.read(_CHUNK):
                digest.update(chunk)
        out[file.relative_to(folder).as_posix()] = digest.hexdigest()
    return out


def _dtype(name: str, where: Path) -> torch.dtype:
    dtype = getattr(torch, str(name).rpartition(".")[2], None)
    if not isinstance(dtype, torch.dtype):
        raise DataIntegrityError(f"{where} records an unknown dtype {name!r}")
    return dtype


def _layout(folder: Path, prefix: tuple[str, ...] = ()) -> tuple[list, list]:
    """The leaves ``(key, file, shape, dtype)`` and the sub-tensordicts ``(key, batch_size)`` recorded in
    ``folder/meta.json`` (tensordict's memmap layout), recursively."""
    meta_file = folder / "meta.json"
    meta = _read_json(meta_file, "the storage layout written by TensorDict.memmap")
    if not isinstance(meta, dict) or "shape" not in meta:
        raise DataIntegrityError(f"{meta_file} is not a TensorDict memmap layout (no 'shape')")
    leaves, nodes = [], [(prefix, list(meta["shape"]))]
    for name, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if entry.get("type") == "TensorDict":
            sub_leaves, sub_nodes = _layout(folder / name, prefix + (name,))
            leaves += sub_leaves
            nodes += sub_nodes
        elif "shape" in entry and "dtype" in entry and not entry.get("is_nested"):
            leaves.append((prefix + (name,), folder / f"{name}.memmap", list(entry["shape"]),
                           _dtype(entry["dtype"], meta_file)))
        else:
            raise DataIntegrityError(f"{meta_file}: entry {name!r} of an unsupported kind {entry}")
    return leaves, nodes


def _check_sizes(leaves) -> int:
    total = 0
    for key, file, shape, dtype in leaves:
        expected = math.prod(shape) * dtype.itemsize
        if not file.is_file():
            raise DataIntegrityError(f"{file} is missing (entry {'/'.join(key)!r}, {expected} bytes expected)")
        size = file.stat().st_size
        if size != expected:
            state = "truncated" if size < expected else "longer than recorded"
            raise DataIntegrityError(
                f"{file} is {state}: {size} bytes, {expected} expected for shape {shape} {str(dtype)[6:]}; "
                "the dataset is corrupted (re-record or restore it)"
            )
        total += size
    return total


def _check_checksums(storage: Path, recorded: dict) -> int:
    if recorded.get("algorithm") != CHECKSUM_ALGORITHM:
        raise DataIntegrityError(f"{storage.parent / META_FILE}: unknown checksum algorithm {recorded.get('algorithm')!r}")
    files = recorded.get("files", {})
    actual = file_checksums(storage)
    for name, digest in files.items():
        if name not in actual:
            raise DataIntegrityError(f"{storage / name} is missing (recorded in {storage.parent / META_FILE})")
        if actual[name] != digest:
            raise DataIntegrityError(f"{storage / name} does not match its checksum in {storage.parent / META_FILE} "
                                     "(the file was modified or corrupted)")
    extra = sorted(set(actual) - set(files))
    if extra:
        raise DataIntegrityError(f"{storage / extra[0]} is not recorded in {storage.parent / META_FILE} "
                                 f"({len(extra)} unrecorded file(s))")
    return len(files)


def verify_dataset(path: str | os.PathLike, *, checksums: bool = True) -> dict:
    """Check a dataset: its metadata, every storage file's size against its recorded shape and dtype,
    the required entries, the episode count and, with ``checksums``, each file's recorded checksum.

    Returns ``{"path", "files", "bytes", "steps", "episodes", "checksums"}`` (``checksums``: ``"ok"``,
    ``"skipped"`` or ``"not recorded"`` for a dataset written before they were); raises
    :class:`~sril_trl.errors.DataIntegrityError` (or ``FileNotFoundError``/``ValueError`` for a folder that is
    not a complete dataset) naming the first bad file.
    """
    path = Path(path)
    meta = load_meta(path)
    storage = path / STORAGE_DIR
    if not storage.is_dir():
        raise DataIntegrityError(f"{storage} is missing (the dataset's steps)")
    leaves, nodes = _layout(storage)
    n_bytes = _check_sizes(leaves)
    names = {key for key, *_ in leaves}
    for key in REQUIRED_KEYS:
        key = key if isinstance(key, tuple) else (key,)
        if key not in names:
            file = storage.joinpath(*key[:-1], f"{key[-1]}.memmap")
            raise DataIntegrityError(f"{file} is missing: {storage / 'meta.json'} has no entry {'/'.join(key)!r}, "
                                     "which every dataset has")
    steps = nodes[0][1][0] if nodes[0][1] else 0
    if "total_steps" in meta and int(meta["total_steps"]) != steps:
        raise DataIntegrityError(f"{path / META_FILE} records {meta['total_steps']} steps, {storage} holds {steps}")
    status = "skipped"
    if checksums:
        if "checksums" in meta:
            _check_checksums(storage, meta["checksums"])
            status = "ok"
        else:
            status = "not recorded"
    return {"path": str(path), "files": len(leaves), "bytes": n_bytes, "steps": steps,
            "episodes": meta.get("episodes"), "checksums": status}


def _open_readonly(storage: Path, leaves, nodes) -> TensorDict:
    """The stored tensordict, each file mapped read-only and copy-on-write (writes stay in memory)."""
    root = TensorDict({}, batch_size=nodes[0][1])
    for key, batch in nodes[1:]:
        root.set(key, TensorDict({}, batch_size=batch))
    for key, file, shape, dtype in leaves:
        numel = math.prod(shape)
        tensor = torch.from_file(str(file), shared=False, size=numel, dtype=dtype) if numel else torch.empty(0, dtype=dtype)
        root.set(key, tensor.view(shape))
    return root


def load_episodes(path: str | os.PathLike, *, verify: bool = False) -> TensorDictBase:
    """The dataset's flat steps, memory-mapped read-only (read in place, not copied; never written back).

    Every storage file's size is checked against its recorded shape and dtype; ``verify=True`` also checks
    the recorded checksums (:func:`verify_dataset`).
    """
    path = Path(path)
    load_meta(path)
    storage = path / STORAGE_DIR
    if verify:
        verify_dataset(path)
    else:
        verify_dataset(path, checksums=False)
    leaves, nodes = _layout(storage)
    return _open_readonly(storage, leaves, nodes)


def load_demos(path: str | os.PathLike, *, verify: bool = False, **buffer_kwargs) -> TensorDictReplayBuffer:
    """Reopen a dataset as a :class:`~torchrl.data.TensorDictReplayBuffer` over its storage (read-only).

    ``verify``: check the recorded checksums too (see :func:`load_episodes`). Keyword arguments go to the
    replay buffer (``sampler``, ``batch_size``, ``transform``, ...).
    """
    data = load_episodes(path, verify=verify)
    storage = LazyMemmapStorage(
        data.shape[0], scratch_dir=Path(path) / STORAGE_DIR, existsok=True, auto_cleanup=False
    )
    # LazyMemmapStorage.loads copies the data into a fresh memmap; we use the stored files in place.
    storage._storage = data
    storage.initialized = True
    storage._len = data.shape[0]
    return TensorDictReplayBuffer(storage=storage, **buffer_kwargs)
