"""Writing files so that nothing half-written is ever taken as good data: atomic JSON, memory-mapped tensors with
their disk space allocated first, and the one-line error of a full disk.

A file written through a memory map on a full disk kills the process (SIGBUS) at the first page that cannot be
allocated; :func:`write_memmap` allocates every file before mapping it, so the same disk raises
``OSError(ENOSPC)``, which :func:`write_error` turns into one :class:`~sril_trl.errors.WriteError` line naming
the path and what became of the partial files.

Examples:
    >>> import json, tempfile
    >>> path = tempfile.mkdtemp() + "/x.json"
    >>> atomic_write_json({"a": 1}, path)
    >>> json.load(open(path))
    {'a': 1}
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from sril_trl.errors import WriteError

__all__ = ["WRITE_ERRNOS", "write_error", "atomic_write_json", "write_memmap"]

WRITE_ERRNOS = frozenset(getattr(errno, n) for n in ("ENOSPC", "EDQUOT", "EFBIG", "EROFS") if hasattr(errno, n))


def write_error(err: BaseException, path: str | os.PathLike, outcome: str, what: str = "") -> WriteError | None:
    """The one-line :class:`~sril_trl.errors.WriteError` of an ``OSError`` (full disk, quota, read-only file
    system) raised while writing ``path``; None for any other error (re-raise it as it is).

    The message is ``cannot write [WHAT ]PATH: <strerror>; OUTCOME`` (``outcome``: what became of the partial
    files, e.g. ``"the partial files were removed"``); a ``WriteError`` of an inner write is reworded so.

    Examples:
        >>> import errno
        >>> str(write_error(OSError(errno.ENOSPC, "No space left on device"), "runs/a/log.json", "nothing kept"))
        'cannot write runs/a/log.json: No space left on device; nothing kept'
        >>> write_error(ValueError("x"), "p", "") is None
        True
    """
    if not isinstance(err, OSError) or err.errno not in WRITE_ERRNOS:
        return err if isinstance(err, WriteError) else None
    out = WriteError(f"cannot write {what + ' ' if what else ''}{path}: {os.strerror(err.errno)}; {outcome}")
    out.errno, out.path = err.errno, str(path)  # (filename would change str(out))
    return out


def atomic_write_json(obj: Any, path: str | os.PathLike) -> None:
    """Write JSON to ``path`` through a temporary file and an atomic rename.

    A failed write removes the temporary file and leaves ``path`` as it was (a full disk is a
    :class:`~sril_trl.errors.WriteError` naming ``path``).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, default=_json_default)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        failure = write_error(err, path, "the partial file was removed" + (
            f" and the previous {path.name} is kept" if path.exists() else ""))
        if failure is not None:
            raise failure from None
        raise


def _json_default(obj):
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


def _nbytes(data: TensorDictBase) -> int:
    return sum(v.numel() * v.element_size() for v in data.values(include_nested=True, leaves_only=True)
               if isinstance(v, torch.Tensor))


def _check_free_space(folder: Path, need: int, path: Path, outcome: str) -> None:
    """A :class:`~sril_trl.errors.WriteError` now (before anything is written) when ``folder``'s file system
    has less than ``need`` bytes free (the allocation below catches what this check cannot: quotas, races)."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if free < need:
        err = WriteError(f"cannot write {path}: No space left on device ({need} bytes needed, {free} free on its "
                         f"file system); {outcome}")
        err.errno, err.path = errno.ENOSPC, str(path)
        raise err


def _allocate(file: Path, size: int) -> None:
    """Create ``file`` with ``size`` bytes of disk reserved: written through a memory map on a full disk, a page
    that cannot be allocated kills the process (SIGBUS); an allocation fails with ENOSPC instead."""
    file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as err:
            if err.errno not in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                raise
            os.ftruncate(fd, size)  # no allocation on this file system: the free-space check stands alone
    finally:
        os.close(fd)


def write_memmap(data: TensorDictBase, folder: str | os.PathLike) -> None:
    """``data.memmap(folder)`` (the same files, byte for byte) with every file's disk space allocated before it
    is mapped and written, so a full disk raises ``OSError(ENOSPC)`` instead of killing the process (SIGBUS).

    Examples:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> folder = tempfile.mkdtemp() + "/td"
        >>> write_memmap(TensorDict({"x": torch.arange(3.0)}, [3]), folder)
        >>> TensorDict.load_memmap(folder)["x"].tolist()
        [0.0, 1.0, 2.0]
    """
    folder = Path(folder)
    allocated = set()
    for key, value in data.items(include_nested=True, leaves_only=True):
        if isinstance(value, torch.Tensor) and value.numel():
            key = (key,) if isinstance(key, str) else key
            file = folder.joinpath(*key[:-1], f"{key[-1]}.memmap")
            _allocate(file, value.numel() * value.element_size())
            allocated.add(str(file))
    try:  # maps the allocated files as they are (same size: nothing to extend)
        storage = data.memmap_like(folder, existsok=True, num_threads=0)
    except RuntimeError as err:  # torch.from_file extending a file on a full disk
        if "No space left on device" in str(err):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(folder)) from None
        raise
    for value in storage.values(include_nested=True, leaves_only=True):
        filename = getattr(value, "filename", None)
        if filename is not None and value.numel() and str(filename) not in allocated:
            _allocate(Path(filename), value.numel() * value.element_size())
    storage.update_(data)
