"""sril_trl: Subconscious Robotic Imitation Learning as TorchRL components."""
from __future__ import annotations

import os

# Rendering is headless: EGL unless the user chose another backend.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
