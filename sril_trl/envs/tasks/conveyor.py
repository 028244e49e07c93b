"""Conveyor Handover: the right arm catches a part off a moving conveyor, into a box the left arm placed.

A stand-in for the SRIL paper's assembly-line task, where the world keeps moving while the policy
thinks. A red 3 cm part rides a powered roller conveyor (:mod:`~sril_trl.envs.tasks.belt`, along +x
behind the arms) towards the right arm; past the conveyor's end it drops into a scrap chute, out of
reach. The left arm meanwhile carries the blue open box (:class:`~sril_trl.envs.tasks.props.OpenBox`
with a handle on the side facing it) from its side of the table to the receiving spot
:data:`RECEIVE_XY` in front of the conveyor. The right gripper waits on the conveyor, open and facing
the oncoming part (20 degrees nose down, fingers either side of the part's path); the part runs
between the fingers and is stopped by the gripper's finger bar, the rollers still pushing it there;
the gripper closes, lifts it and drops it into the box.

Randomization (all from the env's seeded RNG, and all in ``env_state``): the part's start offset
along the conveyor (it reaches the catch point after :attr:`ConveyorHandover.travel_range` metres),
a lateral offset of +-3 mm, the conveyor speed (:attr:`ConveyorHandover.speed_range`), and the box's
start (x in [-0.14, -0.08], y in [0.36, 0.44], upright, the handle towards the left arm).
``env_state`` is [15]: the part's and the box's free-joint qpos, then the conveyor speed (m/s).

Why latency decides it (``benchmarks/conveyor_latency.py``): the part reaches the catch point between
control steps 345 and 467 (6.9 to 9.3 s; 356-440 on seeds 0-19) and falls into the chute some 50 steps
later; the right arm reaches the conveyor from x = -0.22 on (within 1 cm of the catch pose), so the
part is in reach for about 6.7 s, from step 56-96 to step 392-481 on those seeds, and the expert closes
on it 10 steps after it arrives. The expert's gripper is in its catch pose from step 85 (1.7 s); a plan
twice as fast would, 13 times slowed, still arrive at step ~560. An executor that holds its last
command for d = 12 steps every k plan steps runs the plan (k + d) / k times slower: with the policy
called every step (ACT with temporal ensembling, k = 1) that is 13x, the gripper is in place at step
1118, long after the part went into the chute; with a call every 5 or 10 steps (SRIL offloading, 3.4x
and 2.2x) it is in place at step 302 or 194 and the part runs into it. Replaying the expert's joint
targets open loop with these holds (seeds 0-19): no holds, k = 10 and k = 5 succeed 20/20, k = 4 (4x)
14/20, k = 3, 2, 1 (5x, 7x, 13x) 0/20, the part lost in the chute every time.

Examples:
    >>> import numpy as np
    >>> from sril_trl.envs.tasks import TASKS
    >>> task = TASKS["conveyor_handover"]
    >>> task.columns, task.env_state_dim
    ((('Pick', 2), ('Place', 4)), 15)
    >>> state = task.sample_object_poses(np.random.default_rng(0))
    >>> bool(0.045 <= state[14] <= 0.055), round(float(state[2]), 3)  # speed; the part on the rollers
    (True, 0.115)
"""
from __future__ import annotations

import mujoco
import numpy as np

from sril_trl.envs.tasks.act_tasks import IDENTITY_QUAT, uniform_pose
from sril_trl.envs.tasks.base import ContactSet, Waypoint, axis_angle_quat, quat_mul, register_task
from sril_trl.envs.tasks.belt import RollerConveyor
from sril_trl.envs.tasks.props import OpenBox, PropBound, PropTask, add_cube, add_prop
from sril_trl.keys import DT

__all__ = ["ConveyorHandover", "BELT", "PART_HALF", "RECEIVE_XY"]

BELT = RollerConveyor()
#: half edge of the part (a 3 cm cube: the open gripper leaves 1 cm of play each side of it)
PART_HALF = 0.015
BOX = OpenBox(inner=0.04, thickness=0.003, wall_height=0.03, mass=0.03)
#: a handle on the box's -x wall (the side facing the left arm), ``(centre in the box frame, half sizes)``:
#: a 3 x 2.5 x 3 cm block standing on the table like the walls, so the left gripper holds the box with a
#: cube's grip (pinching a 6 mm wall, as ``bimanual_restore`` does, gets about 1 N a finger)
HANDLE = ((-(BOX.outer + 0.015), 0.0, -BOX.thickness + 0.015), (0.015, 0.0125, 0.015))
BOX_GEOMS = (*BOX.geom_names("blue_box"), "blue_box_handle")
#: where the left arm puts the box: in front of the conveyor, reachable by both arms (x, y)
RECEIVE_XY = np.array([0.03, 0.40])


class ConveyorBound(PropBound):
    """A :class:`PropBound` that also knows the conveyor's roller dofs."""

    def __init__(self, task, physics):
        super().__init__(task, physics)
        self.roller_dofs = task.belt.dofs(physics)


@register_task
class ConveyorHandover(PropTask):
    """Right arm catches the part off the moving conveyor and drops it into the box the left arm placed.

    Stages, computed at each instant from contacts and poses (success = stage 4 at some step;
    stage 4 holds at the expert's end state). "On the conveyor" = touching a roller or its frame.

    1. the right gripper grasps the part (both fingers touch it);
    2. grasped by the right gripper and touching neither the conveyor nor the table (picked);
    3. picked as in 2, while the box stands on the table at the receiving spot (centre within
       ``receive_tol`` of :data:`RECEIVE_XY`) and no robot geom touches it (placed by the left arm);
    4. the part is inside the box (centre within the walls, above the floor, below the wall tops, box
       upright), touches the box and not the table, no robot geom touches it, and the box stands on
       the table.

    Success does not need the box on the receiving spot, only the part in it. A part that reached the
    chute stays at stage 0 (the gripper does not fit into the chute; :mod:`~sril_trl.envs.tasks.belt`).
    """

    name = "conveyor_handover"
    paper_name = "Conveyor Handover"
    scene_xml = {
        "joint": "bimanual_viperx_transfer_cube.xml",
        "ee": "bimanual_viperx_end_effector_transfer_cube.xml",
    }
    remove_bodies = ("box",)
    object_joints = ("red_cube_joint", "blue_box_joint")
    columns = (("Pick", 2), ("Place", 4))
    max_steps = 650
    belt = BELT
    box = BOX
    #: tolerance (m) on the box centre's distance to the receiving spot
    receive_tol = 0.03
    #: conveyor speed range (m/s) and the part's start distance upstream of where it stops in the
    #: waiting gripper (m): it gets there 6.9 to 9.3 s after the reset
    speed_range = (0.045, 0.055)
    travel_range = (0.38, 0.42)
    lateral_range = (-0.003, 0.003)
    #: the right gripper's catch pose: mocap x and height over the conveyor surface, nose-down tilt;
    #: the part stops against the finger bar ``stop_offset`` downstream of the mocap point
    catch_x = 0.06
    catch_dz = PART_HALF + 0.008
    catch_tilt = -20.0
    stop_offset = 0.047

    @property
    def env_state_dim(self) -> int:
        return 7 * len(self.object_joints) + 1

    @property
    def stop_x(self) -> float:
        """x of the part's centre when it rests against the waiting gripper."""
        return self.catch_x + self.stop_offset

    def add_props(self, spec):
        add_cube(spec, "red_cube", rgba=(1, 0, 0, 1), half=PART_HALF)
        geoms = self.box.geoms("blue_box") + [("blue_box_handle", *HANDLE)]
        add_prop(spec, "blue_box", geoms, rgba=(0, 0, 1, 1), mass=self.box.mass)
        self.belt.add(spec)

    def bind(self, physics) -> ConveyorBound:
        return ConveyorBound(self, physics)

    # -- randomization and env_state -----------------------------------------------------------------
    def sample_object_poses(self, rng):
        speed = rng.uniform(*self.speed_range)
        travel = rng.uniform(*self.travel_range)
        part = np.r_[self.stop_x - travel, self.belt.y + rng.uniform(*self.lateral_range),
                     self.belt.surface_z + PART_HALF, IDENTITY_QUAT]
        box = uniform_pose(rng, (-0.14, -0.08), (0.36, 0.44), self.box.rest_z)
        return np.concatenate([part, box, [speed]])

    def read_env_state(self, bound: ConveyorBound, physics) -> np.ndarray:
        poses = physics.data.qpos[bound.object_qpos_adr]
        return np.append(poses, self.belt.speed(physics, bound.roller_dofs))

    def write_env_state(self, bound: ConveyorBound, physics, state) -> None:
        physics.data.qpos[bound.object_qpos_adr] = state[:-1]
        self.belt.set_speed(physics, bound.roller_dofs, state[-1])

    def arrival_step(self, state: np.ndarray) -> float:
        """Control step at which the part, starting from ``state``, reaches :attr:`stop_x`."""
        return (self.stop_x - state[0]) / state[14] / DT

    # -- reward --------------------------------------------------------------------------------------
    def support_geoms(self):
        # the part rides the rollers (or lies on the frame, in the chute, on the table); the box stands
        # on the table
        return ((*self.belt.roller_names, "conveyor_frame", *self.belt.chute_names, "table"), ("table",))

    def stage(self, bound: ConveyorBound, contacts: ContactSet, physics) -> int:
        part, box, table = bound.geoms("red_cube"), bound.geoms(*BOX_GEOMS), bound.geoms("table")
        data = physics.data
        box_id = bound.body("blue_box")
        box_table = contacts.touching(box, table)
        part_table = contacts.touching(part, table)
        inside = self.box.contains(
            data.xpos[box_id], data.xmat[box_id], data.xpos[bound.body("red_cube")], half=PART_HALF
        )
        if (
            inside
            and box_table
            and contacts.touching(part, box)
            and not part_table
            and self.released(bound, contacts, part)
        ):
            return 4
        if not self.grasps(bound, contacts, "right", part):
            return 0
        on_conveyor = contacts.touching(part, bound.geoms(*self.belt.roller_names, "conveyor_frame"))
        if on_conveyor or part_table:
            return 1
        placed = (
            box_table
            and np.linalg.norm(data.xpos[box_id][:2] - RECEIVE_XY) <= self.receive_tol
            and self.released(bound, contacts, box)
        )
        return 3 if placed else 2

    # -- scripted expert -----------------------------------------------------------------------------
    def expert_waypoints(self, init_left, init_right, object_poses):
        box, box_quat = object_poses[7:10], object_poses[10:14]
        up = np.array([0, 0, 0.1])
        # left arm: grasp the box's handle from above (pointing along the box's x axis, 60 degrees
        # down), carry the box to the receiving spot 5 cm over the table, put it down, let go, and
        # get out of the right arm's way
        box_mat = _rotation(box_quat)
        quat_left = quat_mul(box_quat, axis_angle_quat([0, 1, 0], 60))
        grip = box_mat @ HANDLE[0] + [0, 0, 0.015]
        handle = box + grip
        handle_there = np.r_[RECEIVE_XY, box[2]] + grip
        lift = np.array([0, 0, 0.05])
        park_left = np.array([-0.25, 0.45, 0.25])
        left = [
            Waypoint(0, init_left[:3], init_left[3:], 0),  # sleep
            Waypoint(100, handle + up, quat_left, 1),  # approach the handle
            Waypoint(140, handle, quat_left, 1),  # go down
            Waypoint(170, handle, quat_left, 0),  # close gripper
            Waypoint(200, handle + lift, quat_left, 0),  # lift the box
            Waypoint(260, handle_there + lift, quat_left, 0),  # over the receiving spot
            Waypoint(290, handle_there + [0, 0, 0.003], quat_left, 0),  # put it down
            Waypoint(305, handle_there + [0, 0, 0.003], quat_left, 1),  # release
            Waypoint(330, handle_there + up, quat_left, 1),  # retreat
            Waypoint(380, park_left, quat_left, 1),  # out of the way
            Waypoint(self.max_steps, park_left, quat_left, 1),  # stay
        ]
        # right arm: wait in the catch pose from step 85; close once the part has arrived
        quat_right = axis_angle_quat([0, 1, 0], self.catch_tilt)
        catch = np.array([self.catch_x, self.belt.y, self.belt.surface_z + self.catch_dz])
        close = int(np.ceil(self.arrival_step(object_poses))) + 10
        # where the part hangs from the gripper: it rests against the finger bar
        hold = np.array([self.stop_offset, 0, -self.catch_dz + PART_HALF])
        drop = np.r_[RECEIVE_XY, self.box.rest_z + self.box.wall_top + PART_HALF + 0.015] - hold
        right = [
            Waypoint(0, init_right[:3], init_right[3:], 0),  # sleep
            # tilt the gripper while still high: turning the wrist on the way down takes the forearm
            # roll through the wrist singularity onto the flipped branch (roll near -3.5 rad, beyond
            # the joint targets' +-pi range, so the joint replay could not follow)
            Waypoint(30, [0.25, 0.55, 0.3], quat_right, 1),
            Waypoint(55, catch + [0, 0, 0.06], quat_right, 1),  # over the catch point
            Waypoint(85, catch, quat_right, 1),  # catch pose, fingers either side of the part's path
            Waypoint(close, catch, quat_right, 1),  # wait for the part to run into the gripper
            Waypoint(close + 15, catch, quat_right, 0),  # close gripper
            Waypoint(close + 20, catch, quat_right, 0),  # hold
            Waypoint(close + 45, catch + up, quat_right, 0),  # lift off the conveyor
            Waypoint(close + 95, drop + [0, 0, 0.05], quat_right, 0),  # over the box
            Waypoint(close + 115, drop, quat_right, 0),  # lower
            Waypoint(close + 125, drop, quat_right, 1),  # drop the part
            Waypoint(close + 150, drop + up, quat_right, 1),  # retreat
            Waypoint(max(self.max_steps, close + 151), drop + up, quat_right, 1),  # stay
        ]
        return left, right


def _rotation(quat) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, float))
    return mat.reshape(3, 3)
