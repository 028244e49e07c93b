"""Safe file writes shared by every layer: atomic JSON and memory-mapped writes with one-line full-disk errors
(:mod:`~sril_trl.files.writes`), and the one-writer folder lock with stale-owner take-over
(:mod:`~sril_trl.files.lock`). Leaf modules: they import nothing from sril_trl but :mod:`sril_trl.errors`."""
from sril_trl.files.lock import output_lock  # noqa: F401
from sril_trl.files.writes import atomic_write_json, write_error  # noqa: F401

__all__ = ["output_lock", "atomic_write_json", "write_error"]
