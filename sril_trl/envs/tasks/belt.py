"""A powered roller conveyor with a scrap chute at its end, as a MuJoCo prop.

The belt is a row of capsule rollers across the conveying direction (+x), each on its own hinge joint
and driven at the same angular velocity, as on a line's powered roller conveyor; friction between the
rollers and a part carries the part at the rollers' surface speed, and it can be pinched, stopped
or lifted off them like any object on a table. A MuJoCo mocap body does not drag what rests on it
(it has no velocity for friction to act on) and a sliding slab would carry its own end along with
the part, so rollers it is: they stay in place, and a part that reaches the end falls off.

Each roller's drive is a velocity servo made of passive MuJoCo terms only, so the env needs no extra
actuator (its ``ctrl`` stays the robot's 16): joint damping ``c`` and a constant applied joint force
``qfrc_applied = c * omega`` give the torque ``c (omega - qvel)``, integrated implicitly by the Euler
integrator. :meth:`RollerConveyor.set_speed` sets it (and the rollers' velocity) after a reset, which
clears ``qfrc_applied``; :meth:`RollerConveyor.speed` reads the set speed back. A 3 cm part pressing on
a roller with its weight changes that roller's speed by about 0.1%.

Past the last roller the part drops into a narrow chute (inside 4.8 x 4.5 cm, 8 cm deep, standing on
the table under the conveyor's end): the gripper does not fit around a part lying at its bottom (18
scripted grasps from above, pointing down or tilted 30 or 60 degrees, two yaws, three heights, never
got both fingers on it), so a part that was not caught before the end is out of reach for good.

Examples:
    >>> from sril_trl.envs.scene import compile_physics
    >>> from sril_trl.envs.tasks.belt import RollerConveyor
    >>> from sril_trl.envs.tasks.props import base_spec
    >>> belt = RollerConveyor()
    >>> spec = base_spec("bimanual_viperx_transfer_cube.xml", remove=("box",))
    >>> belt.add(spec)
    >>> physics = compile_physics(spec)
    >>> physics.model.nq - 16, round(belt.end_x, 3)  # one hinge per roller; where parts fall off
    (27, 0.146)
    >>> dofs = belt.dofs(physics)
    >>> belt.set_speed(physics, dofs, 0.05)
    >>> round(belt.speed(physics, dofs), 6)
    0.05
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = ["RollerConveyor"]

_FRICTION = [1.0, 0.005, 0.0001]  # ACT's objects'
_FRAME_RGBA = (0.22, 0.27, 0.33, 1)
_ROLLER_RGBA = (0.72, 0.72, 0.72, 1)
_CHUTE_RGBA = (0.85, 0.55, 0.1, 1)


@dataclass(frozen=True)
class RollerConveyor:
    """Geometry (metres) and drive of the conveyor; it runs along +x at height :attr:`surface_z`.

    ``n_rollers`` rollers of radius ``radius`` at pitch ``pitch`` (less than a 3 cm part's half
    length, so a part always rests on one or two of them), centred on ``y``, the first at ``x_first``,
    ``half_width`` long each side; a static frame under them; the chute past the last one.
    ``damping`` (N m s/rad) is each roller's servo gain.
    """

    y: float = 0.6
    surface_z: float = 0.10
    x_first: float = -0.33
    n_rollers: int = 27
    pitch: float = 0.018
    radius: float = 0.008
    half_width: float = 0.04
    damping: float = 1.0
    chute_inner: tuple[float, float] = (0.024, 0.0225)  # half sizes x, y of the chute's inside
    chute_top_gap: float = 0.02  # chute walls end this far under the rollers' top

    @property
    def x_last(self) -> float:
        """x of the last roller's axis."""
        return self.x_first + (self.n_rollers - 1) * self.pitch

    @property
    def end_x(self) -> float:
        """x of the conveyor's downstream end (the last roller's far side)."""
        return self.x_last + self.radius

    @property
    def roller_names(self) -> tuple[str, ...]:
        """Geom (and body) names of the rollers, upstream first."""
        return tuple(f"conveyor_roller_{i}" for i in range(self.n_rollers))

    @property
    def chute_names(self) -> tuple[str, ...]:
        return ("chute_wall_+x", "chute_wall_-y", "chute_wall_+y")

    def add(self, spec: mujoco.MjSpec) -> None:
        """Add the frame, the rollers (bodies ``conveyor_roller_i``, hinges ``..._joint``) and the chute."""
        world = spec.worldbody
        axis_z = self.surface_z - self.radius
        frame_top = axis_z - self.radius - 0.004
        x_lo, x_hi = self.x_first - self.radius - 0.004, self.end_x + 0.004
        world.add_geom(
            name="conveyor_frame", type=mujoco.mjtGeom.mjGEOM_BOX, rgba=list(_FRAME_RGBA),
            pos=[(x_lo + x_hi) / 2, self.y, frame_top / 2],
            size=[(x_hi - x_lo) / 2, self.half_width + 0.006, frame_top / 2],
        )
        for i, name in enumerate(self.roller_names):
            body = world.add_body(name=name, pos=[self.x_first + i * self.pitch, self.y, axis_z])
            body.explicitinertial = True
            body.mass = 0.02
            body.inertia = [1e-5] * 3
            body.add_joint(
                name=f"{name}_joint", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0],
                damping=self.damping, armature=1e-4,
            )
            body.add_geom(
                name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[self.radius, 0, 0],
                fromto=[0, -self.half_width, 0, 0, self.half_width, 0],
                rgba=list(_ROLLER_RGBA), friction=_FRICTION, condim=4,
            )
        # the chute: its -x wall is the frame's end face; three thin walls make the rest
        t = 0.003
        hx, hy = self.chute_inner
        height = self.surface_z - self.chute_top_gap
        cx = x_hi + hx
        walls = {
            "chute_wall_+x": ([cx + hx + t, self.y, height / 2], [t, hy + 2 * t, height / 2]),
            "chute_wall_-y": ([cx, self.y - hy - t, height / 2], [hx, t, height / 2]),
            "chute_wall_+y": ([cx, self.y + hy + t, height / 2], [hx, t, height / 2]),
        }
        for name, (pos, size) in walls.items():
            world.add_geom(
                name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, rgba=list(_CHUTE_RGBA)
            )

    # -- the drive -----------------------------------------------------------------------------------
    def dofs(self, physics) -> np.ndarray:
        """The rollers' dof addresses in a compiled model."""
        model = physics.model
        return np.asarray(
            [model.jnt_dofadr[model.name2id(f"{n}_joint", "joint")] for n in self.roller_names], dtype=np.int64
        )

    def set_speed(self, physics, dofs: np.ndarray, speed: float) -> None:
        """Run the rollers at surface speed ``speed`` (m/s, + = downstream) from now on."""
        omega = float(speed) / self.radius
        physics.data.qvel[dofs] = omega
        physics.data.qfrc_applied[dofs] = self.damping * omega

    def speed(self, physics, dofs: np.ndarray) -> float:
        """The surface speed the drive is set to (m/s)."""
        return float(physics.data.qfrc_applied[dofs[0]] / self.damping * self.radius)
