"""Exclusive output locks: one writer per dataset, run directory or benchmark folder.

:func:`output_lock` creates ``<target>.lock`` (beside the target, so it also guards a folder that does not
exist yet, e.g. a recording's ``<out>.partial/``) with ``O_CREAT | O_EXCL`` and writes the owner's pid and
host into it. A second writer gets a :class:`~sril_trl.errors.LockedError` naming the lock file and the
owner's pid. A lock left by a dead process on this host (stale) is detected and taken over; a lock of
another host is never taken over (its pid cannot be checked): remove the file by hand.

Examples:
    >>> import tempfile, os
    >>> from sril_trl.data.lock import output_lock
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
import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Iterator

from sril_trl.errors import LockedError

__all__ = ["output_lock", "lock_path", "read_lock"]

logger = logging.getLogger(__name__)

LOCK_SUFFIX = ".lock"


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


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


def _stale(owner: dict | None, path: Path) -> bool:
    if owner is None:
        # unreadable: a writer between create and write, or garbage; stale once it is old
        try:
            return time.time() - path.stat().st_mtime > 10
        except FileNotFoundError:
            return True
    if owner.get("host") != socket.gethostname():
        return False
    return not _pid_alive(int(owner.get("pid", -1)))


@contextlib.contextmanager
def output_lock(target: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock of ``target`` for the ``with`` block; yields the lock file's path.

    Raises:
        LockedError: another live process holds it.
    """
    path = lock_path(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S")}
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
