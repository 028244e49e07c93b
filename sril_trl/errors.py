"""Library exceptions: the errors a user can fix (bad input, a broken or busy file) versus bugs.

:class:`UserError` and its subclasses carry a complete, one-line message naming the file or the setting
at fault; ``sril`` prints such errors as one line on stderr (``--debug`` shows the traceback). They derive
from the builtin exception a caller would expect (``ValueError``, ``FileExistsError``, ...), so existing
``except ValueError`` code keeps working.

Examples:
    >>> from sril_trl.errors import DataIntegrityError, UserError
    >>> err = DataIntegrityError("demos/storage/action.memmap is truncated")
    >>> isinstance(err, UserError), isinstance(err, ValueError)
    (True, True)
"""
from __future__ import annotations

__all__ = ["UserError", "DataIntegrityError", "LockedError", "NonFiniteError", "DistributedError", "WriteError"]


class UserError(Exception):
    """An expected error with a complete message (the CLI prints it as one line)."""


class DataIntegrityError(UserError, ValueError):
    """A dataset or checkpoint on disk is missing, truncated, corrupted or not what its metadata says."""


class LockedError(UserError, FileExistsError):
    """Another live process holds the lock of an output folder."""


class NonFiniteError(UserError, ValueError):
    """NaN/inf in training data or in a training loss."""


class DistributedError(UserError, RuntimeError):
    """A multi-process run cannot start or went wrong: too many processes for this machine, a failed
    rendezvous, a rank that failed or replicas whose weights differ."""


class WriteError(UserError, OSError):
    """An output could not be written (no space left on the device, a quota, a read-only file system); the
    message names the path, and the partial files were removed."""
