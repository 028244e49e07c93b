"""Moved to :mod:`sril_trl.files.writes` (a leaf every layer may import); its names stay importable here."""
from sril_trl.files.writes import *  # noqa: F401,F403
from sril_trl.files.writes import __all__  # noqa: F401
