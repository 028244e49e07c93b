"""Exclusive output locks: one writer per dataset, run directory or benchmark folder.

:func:`output_lock` creates ``<target>.lock`` (beside the target, so it also guards a folder that does not
exist yet, e.g. a recording's ``<out>.partial/``) with ``O_CREAT | O_EXCL`` and writes the owner's pid and
host into it. A second writer gets a :class:`~sril_trl.errors.LockedError` naming the lock file and the
owner's pid. A lock left by a dead process on this host (stale) is detected and taken over; a lock of
another host is never taken over (its pid cannot be checked): remove the file by hand.

Temporary folders (``.<name>.<id>.writing``, renamed to ``<name>`` when complete) record their writer in a
``.writer`` file (:func:`write_owner`); :func:`remove_orphans` removes those whose writer is gone (a run killed
by a signal, or one that died of a full disk), so a later run never leaves them behind.

Examples:
    >>> import tempfile, os
    >>> from sril_trl.files.lock import output_lock
    >>> out = os.path.join(tempfile.mkdtemp(), "demos")
    >>> with output_lock(out) as lock:
    ...     with output_lock(out):
    ...         pass
    Traceback (most recent call last):
    ...
    sril_trl.errors.LockedError: ...demos.lock is held by pid ... on ... (another writer of ...demos); wait for it to finish, or remove the lock file if that process is gone
    >>> os.path.exists(out + ".lock")
    False
"""
from __future__ import annotations

import contextlib
import errno
import glob
import json
import logging
import os
import shutil
import socket
import time
from pathlib import Path
from typing import Iterator

from sril_trl.errors import LockedError

__all__ = ["output_lock", "lock_path", "read_lock", "write_owner", "remove_orphans", "pid_alive"]

logger = logging.getLogger(__name__)

LOCK_SUFFIX = ".lock"
#: the writer of a temporary folder (pid and host), inside it
OWNER_FILE = ".writer"
#: a temporary folder without a readable OWNER_FILE older than this is an orphan (seconds)
ORPHAN_AGE_S = 60.0


def lock_path(target: str | os.PathLike) -> Path:
    """The lock file of ``target``: ``<target>.lock`` beside it."""
    target = Path(target)
    return target.with_name(target.name + LOCK_SUFFIX)


def read_lock(path: str | os.PathLike) -> dict | None:
    """The owner ``{"pid", "host", "since"}`` recorded in a lock file (None: missing or unreadable)."""
    try:
        owner = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return owner if isinstance(owner, dict) else None


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (a zombie counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


def _stale(owner: dict | None, path: Path, age: float = 10.0) -> bool:
    if owner is None:
        # unreadable: a writer between create and write, or garbage; stale once it is old
        try:
            return time.time() - path.stat().st_mtime > age
        except FileNotFoundError:
            return True
    if owner.get("host") != socket.gethostname():
        return False
    try:
        return not pid_alive(int(owner.get("pid", -1)))
    except (TypeError, ValueError):
        return True


def _me() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S")}


def write_owner(folder: str | os.PathLike) -> Path:
    """Record this process as the writer of the temporary folder ``folder`` (``folder/.writer``)."""
    path = Path(folder) / OWNER_FILE
    path.write_text(json.dumps(_me()))
    return path


def remove_orphans(target: str | os.PathLike, suffixes: tuple[str, ...] = (".writing",), *,
                   unowned_age: float = ORPHAN_AGE_S) -> list[Path]:
    """Remove the temporary siblings ``.<target name>.*<suffix>`` of ``target`` whose writer is gone.

    A folder's writer is its ``.writer`` file (:func:`write_owner`): gone when its pid no longer runs on this
    host (a folder of another host is left alone). A folder without one (an older version, or a writer killed
    between creating it and recording itself) is an orphan once older than ``unowned_age`` seconds (0 for a
    caller holding the target's :func:`output_lock`: no other writer can be at work). With ``.old``
    among the suffixes, the previous version of ``target`` left by an interrupted replace is removed too when
    ``target`` exists. Returns the folders removed (each logged as a warning).
    """
    target = Path(target)
    removed = []
    if not target.parent.is_dir():
        return removed
    for suffix in suffixes:
        for folder in sorted(target.parent.glob(f".{glob.escape(target.name)}.*{suffix}")):
            if not folder.is_dir() or folder.is_symlink():
                continue
            if suffix == ".old":
                orphan = target.exists()
            else:
                owner_file = folder / OWNER_FILE
                orphan = _stale(read_lock(owner_file), owner_file if owner_file.exists() else folder, unowned_age)
            if orphan:
                logger.warning("removing %s, left by an interrupted writer of %s", folder, target)
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(folder)
    return removed


@contextlib.contextmanager
def output_lock(target: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock of ``target`` for the ``with`` block; yields the lock file's path.

    Raises:
        LockedError: another live process holds it.
    """
    path = lock_path(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    me = _me()
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = read_lock(path)
            if _stale(owner, path):
                logger.warning("taking over the stale lock %s (owner %s is gone)", path, owner)
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(path)
                continue
            who = f"pid {owner.get('pid')} on {owner.get('host')}" if owner else "another process"
            raise LockedError(
                f"{path} is held by {who} (another writer of {target}); wait for it to finish, "
                "or remove the lock file if that process is gone"
            ) from None
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    else:
        raise LockedError(f"could not take the lock {path} (it keeps reappearing)")
    try:
        yield path
    finally:
        owner = read_lock(path)
        if owner is not None and owner.get("pid") == me["pid"] and owner.get("host") == me["host"]:
            with contextlib.suppress(OSError):
                os.unlink(path)
