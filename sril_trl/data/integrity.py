"""A dataset's integrity: its metadata and that metadata's own checksum, the storage files against their
recorded layout (shape, dtype, size) and checksums, its task's sizes, and the fingerprint of its content.

:func:`verify_dataset` runs every check (``sril verify DIR``); :func:`~sril_trl.data.demos.load_episodes` runs
all but the checksums on every open. Each failure is a :class:`~sril_trl.errors.DataIntegrityError` naming the
first bad file (see :mod:`sril_trl.data.demos` for the layout).

Examples:
    >>> import os, tempfile
    >>> from sril_trl.data import save_demos
    >>> from sril_trl.data.integrity import verify_dataset
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> path = os.path.join(tempfile.mkdtemp(), "demos")
    >>> _ = save_demos(synthetic_dataset([10, 12]), path, {"task": "transfer_cube"})
    >>> {k: verify_dataset(path)[k] for k in ("steps", "episodes", "checksums", "meta")}
    {'steps': 22, 'episodes': 2, 'checksums': 'ok', 'meta': 'ok'}
    >>> with open(os.path.join(path, "storage", "action.memmap"), "r+b") as f:
    ...     _ = f.truncate(8)
    >>> verify_dataset(path)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    sril_trl.errors.DataIntegrityError: .../storage/action.memmap is truncated: 8 bytes, 1232 expected for shape [22, 14] float32; the dataset is corrupted (re-record or restore it)
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from pathlib import Path
from typing import Any

import torch

from sril_trl import keys
from sril_trl.errors import DataIntegrityError
from sril_trl.files.writes import _json_default

__all__ = [
    "FORMAT",
    "META_FILE",
    "STORAGE_DIR",
    "CHECKSUM_ALGORITHM",
    "REQUIRED_KEYS",
    "META_CHECKSUM",
    "meta_checksum",
    "load_meta",
    "file_checksums",
    "check_task",
    "dataset_fingerprint",
    "verify_dataset",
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
#: the field of meta.json holding the checksum of its other fields
META_CHECKSUM = "meta_checksum"
def _canonical(meta: dict) -> dict:
    """``meta`` as it reads back from JSON (tuples as lists, tensors as lists, ...)."""
    return json.loads(json.dumps(meta, default=_json_default))


def meta_checksum(meta: dict) -> dict:
    """The ``meta_checksum`` entry of a dataset's metadata: the blake2b of its other fields (canonical JSON).

    Examples:
        >>> a = meta_checksum({"task": "transfer_cube", "episodes": 2})
        >>> a == meta_checksum({"episodes": 2, "task": "transfer_cube", "meta_checksum": "anything"})
        True
        >>> a == meta_checksum({"task": "bimanual_insertion", "episodes": 2})
        False
    """
    fields = {k: v for k, v in meta.items() if k != META_CHECKSUM}
    text = json.dumps(_canonical(fields), sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return {"algorithm": CHECKSUM_ALGORITHM, "digest": hashlib.blake2b(text.encode(), digest_size=32).hexdigest()}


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


def _check_meta_checksum(path: Path, meta: dict) -> str:
    recorded = meta.get(META_CHECKSUM)
    if recorded is None:
        return "not recorded"
    meta_file = path / META_FILE
    if not isinstance(recorded, dict) or recorded.get("algorithm") != CHECKSUM_ALGORITHM:
        raise DataIntegrityError(f"{meta_file}: unknown {META_CHECKSUM} {recorded!r}")
    if recorded.get("digest") != meta_checksum(meta)["digest"]:
        raise DataIntegrityError(
            f"{meta_file} does not match its {META_CHECKSUM} (the metadata, its task or its checksums, was edited "
            "after the dataset was written); restore it, or re-record the dataset")
    return "ok"


#: per-step entries whose size a task fixes: key -> (what, the size for a task)
def _task_sizes(task) -> dict:
    return {keys.ENV_STATE: ("env_state", task.env_state_dim), ("next", *keys.ENV_STATE): ("env_state", task.env_state_dim),
            keys.ACTION_KEY: ("action", keys.ACTION_DIM)}


def check_task(task: Any, shapes: dict, where: str, *, known: bool = True) -> None:
    """Check a dataset's task name and per-step sizes: ``shapes`` maps entry keys (tuples) to their shapes
    ([steps, size]); ``where`` names the dataset in the message.

    ``task`` None (synthetic data) is not checked. A name that is no registered task is an error with
    ``known`` (training, ``sril verify``), else skipped; a known task's ``env_state`` and ``action`` sizes must
    be the task's (a dataset labelled with another task's name fails here, not at evaluation).

    Examples:
        >>> check_task("transfer_cube", {("observation", "env_state"): [10, 14]}, "demos")
        Traceback (most recent call last):
        ...
        sril_trl.errors.DataIntegrityError: demos holds env_state of size 14 per step, but its task 'transfer_cube' has 7: the dataset is labelled with another task than the one it was recorded for
        >>> check_task("transfer_cub", {}, "demos")
        Traceback (most recent call last):
        ...
        sril_trl.errors.DataIntegrityError: demos names the task 'transfer_cub', which is not a known task (known: bimanual_extraction, ...)
    """
    if task is None:
        return
    from sril_trl.envs.tasks import TASKS

    if not isinstance(task, str) or task not in TASKS:
        if known:
            raise DataIntegrityError(f"{where} names the task {task!r}, which is not a known task (known: "
                                     f"{', '.join(sorted(TASKS))})")
        logger.warning("%s names the task %r, which is not a known task", where, task)
        return
    shapes = {(k,) if isinstance(k, str) else tuple(k): v for k, v in shapes.items()}
    for key, (what, size) in _task_sizes(TASKS[task]).items():
        shape = shapes.get(tuple(key))
        if shape is not None and len(shape) >= 2 and int(shape[-1]) != size:
            raise DataIntegrityError(
                f"{where} holds {what} of size {int(shape[-1])} per step, but its task {task!r} has {size}: the "
                "dataset is labelled with another task than the one it was recorded for")


def dataset_fingerprint(meta: dict) -> str | None:
    """The identity of a dataset's content: the blake2b of the recorded checksums of its data files (the
    ``*.memmap`` entries, not the layout files, whose key order may differ for the same data); None for a
    dataset that records none. Datasets with the same fingerprint hold the same bytes in the same entries; one
    re-recorded or replaced at the same path has another (training records it in the checkpoint, ``resume``
    checks it).

    Examples:
        >>> files = {"action.memmap": "ab", "meta.json": "cd"}
        >>> a = dataset_fingerprint({"checksums": {"algorithm": "blake2b", "files": files}})
        >>> a == dataset_fingerprint({"checksums": {"algorithm": "blake2b", "files": {**files, "meta.json": "ef"}}})
        True
        >>> dataset_fingerprint({}) is None
        True
    """
    recorded = meta.get("checksums")
    files = recorded.get("files") if isinstance(recorded, dict) else None
    if not isinstance(files, dict) or not files:
        return None
    data = {name: digest for name, digest in files.items() if name.endswith(".memmap")}
    text = json.dumps([recorded.get("algorithm"), sorted(data.items())], separators=(",", ":"))
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def verify_dataset(path: str | os.PathLike, *, checksums: bool = True, known_task: bool | None = None) -> dict:
    """Check a dataset: its metadata (and its ``meta_checksum``), every storage file's size against its recorded
    shape and dtype, the required entries, the episode count, the task's sizes (:func:`check_task`) and, with
    ``checksums``, each file's recorded checksum.

    ``known_task`` (default: ``checksums``): the task must be a registered one.

    Returns ``{"path", "files", "bytes", "steps", "episodes", "task", "checksums", "meta"}`` (``checksums``:
    ``"ok"``, ``"skipped"`` or ``"not recorded"`` for a dataset written before they were; ``meta``: ``"ok"``
    or ``"not recorded"``); raises :class:`~sril_trl.errors.DataIntegrityError` (or
    ``FileNotFoundError``/``ValueError`` for a folder that is not a complete dataset) naming the first bad file.
    """
    path = Path(path)
    meta = load_meta(path)
    meta_status = _check_meta_checksum(path, meta)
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
    check_task(meta.get("task"), {key: shape for key, _, shape, _ in leaves}, str(path),
               known=checksums if known_task is None else known_task)
    status = "skipped"
    if checksums:
        if "checksums" in meta:
            _check_checksums(storage, meta["checksums"])
            status = "ok"
        else:
            status = "not recorded"
    return {"path": str(path), "files": len(leaves), "bytes": n_bytes, "steps": steps,
            "episodes": meta.get("episodes"), "task": meta.get("task"), "checksums": status, "meta": meta_status}
