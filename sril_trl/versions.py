"""The versions of the software a result depends on, recorded beside it.

The simulator's version changes contact numerics, hence the recorded demos, the checkpoints trained on them
and every episode of an evaluation; a result is only comparable with one made by the same versions.

Examples:
    >>> from sril_trl.versions import software_versions
    >>> sorted(software_versions())
    ['mujoco', 'numpy', 'python', 'sril_trl', 'tensordict', 'torch', 'torchrl']
"""
from __future__ import annotations

import platform
from importlib import metadata

__all__ = ["PACKAGES", "software_versions"]

#: the installed packages whose versions decide a recorded demo, a trained checkpoint or an evaluation
PACKAGES = ("sril_trl", "torch", "torchrl", "tensordict", "mujoco", "numpy")


def software_versions() -> dict[str, str]:
    """``{"python": ..., package: version}`` for :data:`PACKAGES` (``"not installed"`` for a missing one)."""
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions
