"""Props and geometry tests shared by the paper's four non-ACT tasks.

The scenes are gym-aloha's ViperX scenes with their objects replaced by props added through
:class:`mujoco.MjSpec`: cubes like ACT's ``red_box`` and an open-top box made of five thin box geoms.
Contact and inertia parameters copy ACT's objects (``condim`` 4, soft ``solref``/``solimp``, free-joint
``frictionloss`` 0.01, diagonal inertia 0.002 whatever the mass, which damps the swinging of a pinched
object), so grasps behave as in ACT's two tasks.

Examples:
    >>> from sril_trl.envs.scene import compile_physics
    >>> from sril_trl.envs.tasks.props import OpenBox, add_cube, add_open_box, base_spec
    >>> spec = base_spec("bimanual_viperx_transfer_cube.xml", remove=("box",))
    >>> _ = add_cube(spec, "red_cube", rgba=(1, 0, 0, 1))
    >>> box = OpenBox()
    >>> _ = add_open_box(spec, "blue_box", box)
    >>> physics = compile_physics(spec)
    >>> physics.model.nq  # 16 robot joints + two free joints
    30
    >>> [physics.model.id2name(i, "geom") for i in range(physics.model.ngeom)][-5:]
    ['blue_box_floor', 'blue_box_wall_-x', 'blue_box_wall_+x', 'blue_box_wall_-y', 'blue_box_wall_+y']
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import mujoco
import numpy as np

from sril_trl.envs.robot import START_ARM_POSE
from sril_trl.envs.scene import load_spec
from sril_trl.envs.tasks.base import BoundTask, Task

__all__ = [
    "CUBE_HALF",
    "OpenBox",
    "PropBound",
    "PropTask",
    "add_cube",
    "add_open_box",
    "add_prop",
    "base_spec",
    "start_mocap_poses",
]

#: half edge of the cubes (ACT's red_box)
CUBE_HALF = 0.02
# ACT's object contact parameters (gym-aloha's red_box / red_peg)
_CONTACT = dict(condim=4, solimp=[2.0, 1.0, 0.01, 0.5, 2.0], solref=[0.01, 1.0])
_FRICTION = [1.0, 0.005, 0.0001]


def base_spec(xml_name: str, remove: Sequence[str] = ()) -> mujoco.MjSpec:
    """A gym-aloha scene without the named bodies and without its keyframe (its qpos size no longer fits)."""
    spec = load_spec(xml_name)
    for name in remove:
        body = spec.body(name)
        if body is None:
            raise ValueError(f"scene {xml_name!r} has no body {name!r} to remove")
        spec.delete(body)
    for key in list(spec.keys):
        spec.delete(key)
    return spec


def add_prop(
    spec: mujoco.MjSpec,
    name: str,
    geoms: Sequence[tuple[str, Sequence[float], Sequence[float]]],
    *,
    rgba: Sequence[float],
    mass: float = 0.05,
    inertia: float = 0.002,
    friction: Sequence[float] = _FRICTION,
) -> mujoco.MjsBody:
    """A free body ``name`` (joint ``name + "_joint"``) made of box geoms ``(geom name, pos, half sizes)``."""
    body = spec.worldbody.add_body(name=name)
    body.add_joint(name=f"{name}_joint", type=mujoco.mjtJoint.mjJNT_FREE, frictionloss=0.01)
    body.explicitinertial = True
    body.mass = mass
    body.inertia = [inertia] * 3
    body.ipos = [0, 0, 0]
    for geom_name, pos, size in geoms:
        body.add_geom(
            name=geom_name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=list(pos),
            size=list(size),
            rgba=list(rgba),
            friction=list(friction),
            **_CONTACT,
        )
    return body


def add_cube(spec: mujoco.MjSpec, name: str, *, rgba: Sequence[float], half: float = CUBE_HALF):
    """A cube like ACT's red_box (mass 0.05): body ``name``, geom ``name``, joint ``name + "_joint"``."""
    return add_prop(spec, name, [(name, (0, 0, 0), (half, half, half))], rgba=rgba)


@dataclass(frozen=True)
class OpenBox:
    """An open-top box: a square floor and four walls, every plate ``thickness`` (half) thin.

    The body origin is the floor's centre; the walls stand on the table beside the floor, so the box
    rests on the table (z = 0) at body height :attr:`rest_z`. ``inner`` is the half width of the free
    interior (the 0.02 cube has ``inner - 0.02`` of play on each side). Lengths in metres.
    """

    inner: float = 0.04
    thickness: float = 0.003
    wall_height: float = 0.03
    mass: float = 0.03

    @property
    def rest_z(self) -> float:
        """Body z of the box resting on the table (z = 0)."""
        return self.thickness

    @property
    def floor_top(self) -> float:
        """Height of the floor's upper face over the body origin."""
        return self.thickness

    @property
    def wall_top(self) -> float:
        """Height of the walls' upper edge over the body origin."""
        return -self.thickness + self.wall_height

    @property
    def outer(self) -> float:
        """Half width of the box's outer footprint."""
        return self.inner + 2 * self.thickness

    def geoms(self, name: str) -> list[tuple[str, tuple, tuple]]:
        """``(geom name, pos, half sizes)`` of the five plates of a box body called ``name``."""
        t, inner, outer = self.thickness, self.inner, self.outer
        half_h = self.wall_height / 2
        zc = -t + half_h  # wall centre, the walls standing on the table next to the floor
        mid = inner + t  # wall centre line
        return [
            (f"{name}_floor", (0, 0, 0), (inner, inner, t)),
            (f"{name}_wall_-x", (-mid, 0, zc), (t, outer, half_h)),
            (f"{name}_wall_+x", (mid, 0, zc), (t, outer, half_h)),
            (f"{name}_wall_-y", (0, -mid, zc), (inner, t, half_h)),
            (f"{name}_wall_+y", (0, mid, zc), (inner, t, half_h)),
        ]

    def geom_names(self, name: str) -> tuple[str, ...]:
        """The five geom names of a box body called ``name``."""
        return tuple(g[0] for g in self.geoms(name))

    def contains(self, box_pos, box_mat, point, half: float = CUBE_HALF, tol: float = 0.005) -> bool:
        """True if a cube of half edge ``half`` centred at ``point`` lies in the box's interior.

        ``box_pos``/``box_mat`` are the box body's world position and 3x3 rotation. In the box frame the
        cube's centre must be within the walls (``inner - half``, with ``tol`` of slack for soft
        contacts and a tilted cube), no lower than resting on the floor (less ``tol``) and no higher
        than ``half / 2`` over the wall tops (most of the cube below them); and the box must be upright
        (its z axis within 30 degrees of vertical), else nothing rests "inside" it.
        """
        box_mat = np.asarray(box_mat).reshape(3, 3)
        if box_mat[2, 2] < np.cos(np.deg2rad(30)):
            return False
        local = box_mat.T @ (np.asarray(point) - np.asarray(box_pos))
        lateral = self.inner - half + tol
        return bool(
            abs(local[0]) <= lateral
            and abs(local[1]) <= lateral
            and self.floor_top + half - tol <= local[2] <= self.wall_top + half / 2
        )


def add_open_box(spec: mujoco.MjSpec, name: str, box: OpenBox, *, rgba=(0, 0, 1, 1)):
    """An open-top box prop (see :class:`OpenBox`); geoms ``name_floor`` and ``name_wall_{+-x,+-y}``."""
    return add_prop(spec, name, box.geoms(name), rgba=rgba, mass=box.mass)


def start_mocap_poses() -> tuple[np.ndarray, np.ndarray]:
    """(left, right) mocap poses [7] whose welds hold the arms at ``START_ARM_POSE``.

    gym-aloha's initial mocap poses are the grippers' start positions, not the mocap frames, so an
    end-effector expert that returns to them ends about 0.7 rad away from the start pose in some
    joints; returning to these poses brings the arms back to it. From the welds' relative poses
    (``gripper = mocap * relpose``) and the forward kinematics of the start pose.

    Examples:
        >>> left, right = start_mocap_poses()
        >>> left.round(3).tolist()[:3], right.round(3).tolist()[:3]
        ([-0.183, 0.5, 0.307], [0.183, 0.5, 0.307])
    """
    left, right = _start_mocap_poses()
    return left.copy(), right.copy()


@functools.lru_cache(maxsize=1)
def _start_mocap_poses() -> tuple[np.ndarray, np.ndarray]:
    model = load_spec("bimanual_viperx_end_effector_transfer_cube.xml").compile()
    data = mujoco.MjData(model)
    data.qpos[: len(START_ARM_POSE)] = START_ARM_POSE
    mujoco.mj_kinematics(model, data)
    poses = []
    for side in ("left", "right"):
        mocap = model.body(f"mocap_{side}").id
        eq = int(np.flatnonzero(model.eq_obj1id == mocap)[0])
        rel_pos, rel_quat = model.eq_data[eq, 3:6], model.eq_data[eq, 6:10]
        gripper = model.body(f"vx300s_{side}/gripper_link").id
        inv_rel = np.zeros(4)
        mujoco.mju_negQuat(inv_rel, rel_quat)
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, data.xquat[gripper], inv_rel)
        offset = np.zeros(3)
        mujoco.mju_rotVecQuat(offset, rel_pos, quat)
        poses.append(np.concatenate([data.xpos[gripper] - offset, quat]))
    return poses[0], poses[1]


class PropBound(BoundTask):
    """A :class:`BoundTask` that also knows every robot geom and the object bodies' ids."""

    def __init__(self, task: Task, physics):
        super().__init__(task, physics)
        model = physics.model
        names = [model.id2name(i, "geom") or "" for i in range(model.ngeom)]
        self.robot_geoms = {
            side: np.asarray([i for i, n in enumerate(names) if n.startswith(f"vx300s_{side}/")])
            for side in ("left", "right")
        }
        self.all_robot_geoms = np.concatenate([self.robot_geoms["left"], self.robot_geoms["right"]])
        self._body_ids: dict[str, int] = {}

    def body(self, name: str) -> int:
        bid = self._body_ids.get(name)
        if bid is None:
            bid = self._body_ids[name] = int(self._model.name2id(name, "body"))
        return bid

    def fingers(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """The (left, right) finger geoms of one arm."""
        return (
            self.geoms(f"vx300s_{side}/10_left_gripper_finger"),
            self.geoms(f"vx300s_{side}/10_right_gripper_finger"),
        )


class PropTask(Task):
    """A task whose scene is a gym-aloha scene with bodies removed and props added.

    Subclasses set ``remove_bodies`` and implement :meth:`add_props`.
    """

    remove_bodies: tuple[str, ...] = ()

    def build_spec(self, control: str) -> mujoco.MjSpec:
        try:
            xml = self.scene_xml[control]
        except KeyError:
            raise ValueError(f"control must be one of {sorted(self.scene_xml)}, got {control!r}") from None
        spec = base_spec(xml, remove=self.remove_bodies)
        self.add_props(spec)
        return spec

    def add_props(self, spec: mujoco.MjSpec) -> None:
        raise NotImplementedError

    def bind(self, physics) -> PropBound:
        return PropBound(self, physics)

    # -- contact and pose predicates used by the stage rules --------------------------------------
    @staticmethod
    def grasps(bound: PropBound, contacts, side: str, obj: np.ndarray) -> bool:
        """Both fingers of arm ``side`` touch ``obj`` (a pinch, not a brush)."""
        left, right = bound.fingers(side)
        return contacts.touching(obj, left) and contacts.touching(obj, right)

    @staticmethod
    def touches(bound: PropBound, contacts, side: str, obj: np.ndarray) -> bool:
        """Any finger of arm ``side`` touches ``obj``."""
        left, right = bound.fingers(side)
        return contacts.touching(obj, np.concatenate([left, right]))

    @staticmethod
    def released(bound: PropBound, contacts, *objs: np.ndarray) -> bool:
        """No robot geom (either arm, any link) touches any of ``objs``."""
        return not any(contacts.touching(o, bound.all_robot_geoms) for o in objs)
