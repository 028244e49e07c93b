"""Demonstration datasets on disk: a TorchRL replay buffer over a memory-mapped TED tensordict.

A dataset folder holds ``storage/`` (the flat steps, :meth:`TensorDict.memmap` layout, opened in place
by a :class:`~torchrl.data.LazyMemmapStorage`) and ``meta.json`` (task, observation config, expert success
rate, episode lengths, ..., a blake2b checksum of every storage file, and ``meta_checksum``: the blake2b of
the other fields of ``meta.json`` itself, so an edited task or checksum is caught too). Folders are written
under a temporary name (``.NAME.ID.writing``, its writer recorded in it) and renamed when complete, so a
half-written dataset is never mistaken for a good one; the files are allocated on disk before they are
mapped and written (a full disk is an error naming the dataset, never a SIGBUS), and a temporary folder
left by a killed writer is removed by the next writer of the same dataset.

Opening a dataset (:func:`load_episodes`, :func:`load_demos`) always checks ``meta.json`` against its
``meta_checksum``, every storage file against the shape and dtype recorded for it (a truncated or missing
file is an error naming it, never zeros) and, for a known task, the ``env_state`` and ``action`` sizes
against the task's; it maps the files read-only and copy-on-write: nothing on disk is ever modified by a
reader. :func:`verify_dataset` (``sril verify DIR``, or ``load_demos(DIR, verify=True)``) also checks the
storage checksums and that the task is a known one. Datasets written before the checksums were recorded still
load (sizes checked only).

Examples:
    >>> import tempfile, os
    >>> from sril_trl.data import load_demos, load_meta, save_demos
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> path = os.path.join(tempfile.mkdtemp(), "demos")
    >>> _ = save_demos(synthetic_dataset([10, 12]), path, {"task": "transfer_cube"})
    >>> rb = load_demos(path, batch_size=4)
    >>> len(rb), rb.sample()["action"].shape, load_meta(path)["episode_lengths"]
    (22, torch.Size([4, 14]), [10, 12])
    >>> verify_dataset(path)["checksums"], verify_dataset(path)["meta"]
    ('ok', 'ok')
"""
from __future__ import annotations

import logging
import math
import os
import shutil
import time
import uuid
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from sril_trl import keys
from sril_trl.files.lock import remove_orphans, write_owner
from sril_trl.files.writes import (  # atomic_write_json, write_error, write_memmap: re-exported
    _check_free_space, _nbytes, atomic_write_json, write_error, write_memmap)
from sril_trl.data.integrity import (  # the dataset's constants and checks: re-exported
    CHECKSUM_ALGORITHM,
    FORMAT,
    META_CHECKSUM,
    META_FILE,
    REQUIRED_KEYS,
    STORAGE_DIR,
    _canonical,
    _layout,
    check_task,
    dataset_fingerprint,
    file_checksums,
    load_meta,
    meta_checksum,
    verify_dataset,
)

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
    "write_memmap",
    "meta_checksum",
    "check_task",
    "dataset_fingerprint",
    "write_error",
]

logger = logging.getLogger(__name__)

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
    """Write flat TED steps and their metadata to ``path`` atomically; returns the metadata written.

    The steps go to a temporary sibling ``.NAME.ID.writing`` renamed to ``path`` when complete (temporary
    folders left by killed writers are removed first, :func:`~sril_trl.files.lock.remove_orphans`). A full
    disk is a :class:`~sril_trl.errors.WriteError` naming ``path``, the partial files removed and an existing
    dataset at ``path`` unchanged.
    """
    path = Path(path)
    if data.ndim != 1:
        raise ValueError(f"demos must be flat over steps (1 batch dim), got batch_size {list(data.batch_size)}")
    for key in REQUIRED_KEYS:
        if key not in data.keys(include_nested=True):
            raise KeyError(f"demos lack the key {key!r} (TED layout with an 'episode' index expected)")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_orphans(path, (".writing", ".old"))
    existed = path.exists()
    outcome = "the partial files were removed" + (f" and the existing {path.name} is unchanged" if existed else "")
    _check_free_space(path.parent, _nbytes(data), path, outcome)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.writing")
    tmp.mkdir()
    try:
        owner = write_owner(tmp)
        write_memmap(data, tmp / STORAGE_DIR)
        meta = dict(meta or {})
        meta.pop(META_CHECKSUM, None)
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
        meta = _canonical(meta)
        meta[META_CHECKSUM] = meta_checksum(meta)
        atomic_write_json(meta, tmp / META_FILE)
        owner.unlink()
        if existed:
            old = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.old")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        failure = write_error(err, path, outcome, "the dataset")
        if failure is not None:
            raise failure from None
        raise
    return meta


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

    ``meta.json`` is checked against its ``meta_checksum``, every storage file's size against its recorded shape
    and dtype, a known task's sizes against the data's (an unknown task name is logged as a warning);
    ``verify=True`` also checks the recorded checksums and that the task is a known one (:func:`verify_dataset`).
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
