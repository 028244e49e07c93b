"""Moved to :mod:`sril_trl.files.lock` (a leaf every layer may import); its names stay importable here."""
from sril_trl.files.lock import *  # noqa: F401,F403
from sril_trl.files.lock import __all__  # noqa: F401
