"""Scene loading: the ALOHA bimanual ViperX 300 models shipped with gym-aloha.

Scenes are edited programmatically with :class:`mujoco.MjSpec` (dm_control's ``mjcf`` parser cannot read
gym-aloha's ``<include>``-inside-``<worldbody>`` files) and wrapped in a dm_control
:class:`~dm_control.mujoco.Physics`, whose ``step`` raises ``PhysicsError`` on divergence.

Examples:
    >>> from sril_trl.envs.scene import load_spec, compile_physics
    >>> physics = compile_physics(load_spec("bimanual_viperx_transfer_cube.xml"))
    >>> physics.model.nq, physics.model.nu
    (23, 16)
"""
from __future__ import annotations

from pathlib import Path

import mujoco
from dm_control.mujoco import Physics, wrapper

__all__ = ["assets_dir", "load_spec", "compile_physics", "WELD_TORQUESCALE"]

#: MuJoCo >= 3 weld behaviour: the mocap welds need torquescale 3.75 (eq_data[:, 10]) for ACT's
#: scripted demos to succeed (6/20 -> 20/20 on transfer cube; docs/design.md).
WELD_TORQUESCALE = 3.75


def assets_dir() -> Path:
    """The installed gym-aloha package's asset folder (scenes and meshes)."""
    from gym_aloha.constants import ASSETS_DIR

    return Path(ASSETS_DIR)


def load_spec(xml_name: str) -> mujoco.MjSpec:
    """An editable spec of one of gym-aloha's scene files."""
    path = assets_dir() / xml_name
    if not path.exists():
        raise FileNotFoundError(f"gym-aloha scene {xml_name!r} not found in {path.parent}")
    return mujoco.MjSpec.from_file(str(path))


def compile_physics(spec: mujoco.MjSpec) -> Physics:
    """Compile a spec into a dm_control Physics with the library's render and weld settings."""
    model = spec.compile()
    # No multisampling by default: about 12 ms a 480x640 frame on a CPU instead of ~90 ms with MSAA
    # and shadows (shadows are switched off per renderer, see AlohaEnv).
    model.vis.quality.offsamples = 0
    if model.neq:
        weld = model.eq_type == mujoco.mjtEq.mjEQ_WELD
        model.eq_data[weld, 10] = WELD_TORQUESCALE
    return Physics.from_model(wrapper.MjModel(model))
