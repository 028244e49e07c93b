"""Task definitions: scene, object randomization, reward stages, table columns and scripted expert.

A task is a :class:`Task` subclass registered in :data:`TASKS` with :func:`register_task`; everything
else (``make_env``, ``run_expert``, ``sril record``, ``sril bench``) looks tasks up there.

Examples:
    >>> from sril_trl.envs.tasks import TASKS
    >>> task = TASKS["transfer_cube"]
    >>> task.columns
    (('Lift', 2), ('Transfer', 4))
    >>> task.column_rates([1, 2, 4, 4])  # max stage reached in four episodes
    {'Lift': 0.75, 'Transfer': 0.5}
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Sequence

import mujoco
import numpy as np

from sril_trl.envs.scene import load_spec

__all__ = [
    "Task",
    "TASKS",
    "register_task",
    "get_task",
    "ContactSet",
    "Waypoint",
    "interpolate_waypoints",
    "quat_mul",
    "axis_angle_quat",
    "MAX_STAGE",
    "REST_GAP",
]

MAX_STAGE = 4
#: an object starts "at rest on its support" if it is at most this far (m) from it at the reset
REST_GAP = 0.001

TASKS: dict[str, "Task"] = {}


def register_task(cls: type["Task"]) -> type["Task"]:
    """Class decorator adding one instance of the task to :data:`TASKS`."""
    task = cls()
    if task.name in TASKS:
        raise ValueError(f"task {task.name!r} registered twice")
    TASKS[task.name] = task
    return cls


def get_task(name: str) -> "Task":
    """The registered task ``name``; a clear error listing the known ids otherwise."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {sorted(TASKS)}") from None


class ContactSet:
    """The geom pairs in contact at one instant, queried by groups of geom ids (order-free)."""

    def __init__(self, physics):
        ncon = physics.data.ncon
        geoms = physics.data.ptr.contact.geom[:ncon].tolist() if ncon else []
        self._pairs = {(a, b) if a < b else (b, a) for a, b in geoms}

    def touching(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True if any geom of ``a`` touches any geom of ``b``."""
        pairs = self._pairs
        if not pairs:
            return False
        return any(((i, j) if i < j else (j, i)) in pairs for i in a.tolist() for j in b.tolist())


@dataclass(frozen=True)
class Waypoint:
    """One end-effector keyframe of a scripted arm: step, position, orientation, gripper (0..1)."""

    t: int
    xyz: Sequence[float]
    quat: Sequence[float]
    gripper: float


def interpolate_waypoints(waypoints: Sequence[Waypoint], n_steps: int) -> np.ndarray:
    """Per-step [n_steps, 8] (xyz, quat, gripper) by linear interpolation, as ACT's scripted policies."""
    ts = np.array([w.t for w in waypoints], dtype=float)
    if np.any(np.diff(ts) <= 0):
        raise ValueError(f"waypoint times must increase strictly, got {ts.tolist()}")
    values = np.array([[*w.xyz, *w.quat, w.gripper] for w in waypoints], dtype=float)
    steps = np.arange(n_steps, dtype=float)
    return np.stack([np.interp(steps, ts, values[:, j]) for j in range(values.shape[1])], axis=1)


def quat_mul(a, b) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def axis_angle_quat(axis, degrees: float) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_axisAngle2Quat(out, np.asarray(axis, float), np.deg2rad(degrees))
    return out


class Task:
    """Base class of a bimanual task. Subclasses set the class attributes and implement the hooks.

    Class attributes:
        name: task id (``make_env`` argument).
        paper_name: the name in the SRIL paper's Table I.
        scene_xml: gym-aloha scene file per control mode ("joint", "ee") the scene is built from.
        object_joints: names of the objects' free joints, in ``env_state`` order (7 qpos each).
        columns: the two Table I columns as (name, minimum stage).
        max_steps: the episode's step limit (control steps of DT = 0.02 s). The rule for the tasks of this
            library: about 1.8x the scripted expert's mean first-success step, rounded up to 50 steps
            (``ceil(1.8 * expert / 50) * 50``: transfer cube's 400 = ACT's own limit); ACT's two tasks keep
            ACT's limits (insertion 400) for comparability with the paper.
        demo_steps: the length of a scripted demonstration (default: ``max_steps``); a task whose limit was
            raised keeps its demos as long as before (the expert's last waypoint), so that its datasets and
            training data do not change with the limit.
    """

    name: ClassVar[str]
    paper_name: ClassVar[str]
    scene_xml: ClassVar[dict[str, str]]
    object_joints: ClassVar[tuple[str, ...]]
    columns: ClassVar[tuple[tuple[str, int], tuple[str, int]]]
    max_steps: ClassVar[int] = 400
    demo_steps: ClassVar[int | None] = None

    @property
    def demo_length(self) -> int:
        """Control steps of a scripted demonstration: ``demo_steps``, else ``max_steps``."""
        return int(self.demo_steps or self.max_steps)

    @property
    def env_state_dim(self) -> int:
        return 7 * len(self.object_joints)

    # -- scene ---------------------------------------------------------------------------------
    def build_spec(self, control: str) -> mujoco.MjSpec:
        """The scene for ``control`` ("joint" or "ee"). Default: gym-aloha's file as shipped."""
        return load_spec(self.scene_xml[control])

    def bind(self, physics) -> "BoundTask":
        """Resolve names to ids once per compiled model."""
        return BoundTask(self, physics)

    # -- randomization ---------------------------------------------------------------------------
    def sample_object_poses(self, rng: np.random.Generator) -> np.ndarray:
        """A reset's ``env_state`` [env_state_dim]: the objects' free-joint qpos, concatenated (a task
        with more scene state appends it, as ``conveyor_handover`` its conveyor speed)."""
        raise NotImplementedError

    # -- env_state <-> physics ---------------------------------------------------------------------
    def read_env_state(self, bound: "BoundTask", physics) -> np.ndarray:
        """The ``env_state`` observation [env_state_dim]. Default: the objects' free-joint qpos."""
        return physics.data.qpos[bound.object_qpos_adr]

    def write_env_state(self, bound: "BoundTask", physics, state: np.ndarray) -> None:
        """Set the scene to ``state`` (a reset's object poses; inverse of :meth:`read_env_state`)."""
        physics.data.qpos[bound.object_qpos_adr] = state

    # -- reward ------------------------------------------------------------------------------------
    def stage(self, bound: "BoundTask", contacts: ContactSet, physics) -> int:
        """Stage 0..4 reached at this instant (4 = success): the task's rule as published, from this
        instant's contacts and poses alone (:meth:`episode_stage` adds the rest guard)."""
        raise NotImplementedError

    def support_geoms(self) -> tuple[tuple[str, ...], ...]:
        """Per object (``object_joints`` order), the geoms it rests on at the start of an episode: the
        object is *at rest on its support* (armed) once one of its geoms has touched one of these.
        Default: the table, for every object."""
        return (("table",),) * len(self.object_joints)

    def episode_stage(
        self, bound: "BoundTask", contacts: ContactSet, physics, *, published: bool = False, **kwargs
    ) -> int:
        """The stage of this step of an episode: :meth:`stage`, counted only once every object has
        rested on its support since the reset (:meth:`BoundTask.start_episode`); 0 before.

        The objects spawn a little over their support and land within a few control steps, before a
        gripper can reach them; a rule that reads "off the table" would otherwise take a finger on a
        cube still falling from its spawn height for a lift or a transfer. ``published=True``: the
        published rule alone (:meth:`stage`). ``kwargs`` go to :meth:`stage` (``strict``).
        """
        stage = self.stage(bound, contacts, physics, **kwargs)
        if published or bound.note_rest(contacts):
            return stage
        return 0

    def column_rates(self, max_stages: Sequence[int]) -> dict[str, float]:
        """Fraction of episodes whose max stage reached each column's threshold."""
        stages = np.asarray(max_stages)
        if stages.size == 0:
            return {name: float("nan") for name, _ in self.columns}
        return {name: float(np.mean(stages >= lo)) for name, lo in self.columns}

    # -- scripted expert -------------------------------------------------------------------------
    def expert_waypoints(
        self, init_left: np.ndarray, init_right: np.ndarray, object_poses: np.ndarray
    ) -> tuple[list[Waypoint], list[Waypoint]]:
        """(left, right) end-effector waypoints from the initial mocap poses and object poses."""
        raise NotImplementedError


class BoundTask:
    """A task bound to one compiled model: geom-id groups, object qpos addresses, and the per-episode
    state of the rest guard (which objects have rested on their support; one bound task per env)."""

    def __init__(self, task: Task, physics):
        self.task = task
        model = physics.model
        self._model = model
        adr = []
        for joint in task.object_joints:
            jid = model.name2id(joint, "joint")
            start = model.jnt_qposadr[jid]
            adr.extend(range(start, start + 7))
        self.object_qpos_adr = np.asarray(adr, dtype=np.int64)
        self._geom_cache: dict[tuple[str, ...], np.ndarray] = {}
        #: per object, the geoms of its body and of what it rests on (:meth:`Task.support_geoms`)
        self.object_geoms = [
            np.flatnonzero(model.geom_bodyid == model.jnt_bodyid[model.name2id(j, "joint")]).astype(np.int64)
            for j in task.object_joints
        ]
        supports = task.support_geoms()
        if len(supports) != len(task.object_joints):
            raise ValueError(
                f"task {task.name}: support_geoms() gives {len(supports)} entries for "
                f"{len(task.object_joints)} objects"
            )
        self.support = [self.geoms(*names) for names in supports]
        #: per object, whether it has rested on its support in this episode (all True until the first
        #: :meth:`start_episode`, so stage rules checked outside an episode are the published ones)
        self.armed = np.ones(len(task.object_joints), dtype=bool)
        self._all_armed = True

    # -- per-episode state of the rest guard (Task.episode_stage) ----------------------------------------
    def start_episode(self, physics=None) -> None:
        """Start an episode's rest guard (call at every reset, after the objects are placed, before the
        first stage): an object is armed from step 0 if it starts on its support (one of its geoms within
        :data:`REST_GAP` of a support geom, with ``physics`` given), else once it touches it."""
        self.armed[:] = False
        if physics is not None:
            model, data = physics.model.ptr, physics.data.ptr
            for i, (geoms, support) in enumerate(zip(self.object_geoms, self.support)):
                self.armed[i] = any(
                    mujoco.mj_geomDistance(model, data, g, s, 2 * REST_GAP, None) <= REST_GAP
                    for g in geoms.tolist()
                    for s in support.tolist()
                )
        self._all_armed = bool(self.armed.all())

    def note_rest(self, contacts: ContactSet) -> bool:
        """Arm the objects touching their support in ``contacts``; True once every object is armed."""
        if self._all_armed:
            return True
        for i in np.flatnonzero(~self.armed).tolist():
            if contacts.touching(self.object_geoms[i], self.support[i]):
                self.armed[i] = True
        self._all_armed = bool(self.armed.all())
        return self._all_armed

    def geoms(self, *names: str) -> np.ndarray:
        """Geom ids of the named geoms (cached: stage functions run every step)."""
        ids = self._geom_cache.get(names)
        if ids is None:
            ids = np.asarray([self._model.name2id(n, "geom") for n in names], dtype=np.int64)
            self._geom_cache[names] = ids
        return ids
