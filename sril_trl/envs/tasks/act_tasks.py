"""The two tasks of ACT's simulation: transfer cube and bimanual insertion.

Stages equal ACT's contact rules (and gym-aloha's), so success rates compare with published ACT/LeRobot
figures; object ranges are ACT's. The scripted experts are ACT's waypoints, with the insertion meet
offsets adapted to MuJoCo >= 3 (docs/design.md, "Environments").

Examples:
    >>> import numpy as np
    >>> from sril_trl.envs.tasks import TASKS
    >>> poses = TASKS["bimanual_insertion"].sample_object_poses(np.random.default_rng(0))
    >>> poses.shape, bool(0.1 <= poses[0] <= 0.2), bool(-0.2 <= poses[7] <= -0.1)
    ((14,), True, True)
"""
from __future__ import annotations

import numpy as np

from sril_trl.envs.robot import RIGHT_FINGERS
from sril_trl.envs.tasks.base import (
    ContactSet,
    Task,
    Waypoint,
    axis_angle_quat,
    quat_mul,
    register_task,
)

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


def uniform_pose(rng: np.random.Generator, x_range, y_range, z: float) -> np.ndarray:
    """An upright free-joint pose with position uniform in the given ranges."""
    xy = rng.uniform([x_range[0], y_range[0]], [x_range[1], y_range[1]])
    return np.concatenate([xy, [z], IDENTITY_QUAT])


@register_task
class TransferCube(Task):
    """Right arm lifts the red cube and hands it to the left arm (ACT's ``sim_transfer_cube``).

    Stages (ACT): 1 right finger touches the cube; 2 and the cube is off the table; 3 left finger
    touches; 4 left finger touches and the cube is off the table. ``strict`` adds to stage 4 that the
    right gripper has let go (ACT's rule fires at the first left touch, about step 218 of the demo).
    """

    name = "transfer_cube"
    paper_name = "Cube Transfer"
    scene_xml = {
        "joint": "bimanual_viperx_transfer_cube.xml",
        "ee": "bimanual_viperx_end_effector_transfer_cube.xml",
    }
    object_joints = ("red_box_joint",)
    columns = (("Lift", 2), ("Transfer", 4))
    max_steps = 400

    def sample_object_poses(self, rng):
        return uniform_pose(rng, (0.0, 0.2), (0.4, 0.6), 0.05)

    def stage(self, bound, contacts: ContactSet, physics, strict: bool = False) -> int:
        box = bound.geoms("red_box")
        # ACT checks one finger geom per arm
        touch_left = contacts.touching(box, bound.geoms("vx300s_left/10_left_gripper_finger"))
        touch_right = contacts.touching(box, bound.geoms("vx300s_right/10_right_gripper_finger"))
        touch_table = contacts.touching(box, bound.geoms("table"))
        stage = 0
        if touch_right:
            stage = 1
        if touch_right and not touch_table:
            stage = 2
        if touch_left:
            stage = 3
        if touch_left and not touch_table:
            stage = 4
        if strict and stage == 4 and contacts.touching(box, bound.geoms(*RIGHT_FINGERS)):
            stage = 3
        return stage

    def expert_waypoints(self, init_left, init_right, object_poses):
        box_xyz = object_poses[:3]
        pick_quat = quat_mul(init_right[3:], axis_angle_quat([0, 1, 0], -60))
        meet_left_quat = axis_angle_quat([1, 0, 0], 90)
        meet = np.array([0, 0.5, 0.25])
        left = [
            Waypoint(0, init_left[:3], init_left[3:], 0),  # sleep
            Waypoint(100, meet + [-0.1, 0, -0.02], meet_left_quat, 1),  # approach meet position
            Waypoint(260, meet + [0.02, 0, -0.02], meet_left_quat, 1),  # move to meet position
            Waypoint(310, meet + [0.02, 0, -0.02], meet_left_quat, 0),  # close gripper
            Waypoint(360, meet + [-0.1, 0, -0.02], IDENTITY_QUAT, 0),  # left
            Waypoint(400, meet + [-0.1, 0, -0.02], IDENTITY_QUAT, 0),  # stay
        ]
        right = [
            Waypoint(0, init_right[:3], init_right[3:], 0),  # sleep
            Waypoint(90, box_xyz + [0, 0, 0.08], pick_quat, 1),  # approach the cube
            Waypoint(130, box_xyz + [0, 0, -0.015], pick_quat, 1),  # go down
            Waypoint(170, box_xyz + [0, 0, -0.015], pick_quat, 0),  # close gripper
            Waypoint(200, meet + [0.05, 0, 0], pick_quat, 0),  # approach meet position
            Waypoint(220, meet, pick_quat, 0),  # move to meet position
            Waypoint(310, meet, pick_quat, 1),  # open gripper
            Waypoint(360, meet + [0.1, 0, 0], pick_quat, 1),  # move to right
            Waypoint(400, meet + [0.1, 0, 0], pick_quat, 1),  # stay
        ]
        return left, right


SOCKET_GEOMS = ("socket-1", "socket-2", "socket-3", "socket-4")


@register_task
class BimanualInsertion(Task):
    """Left arm grasps the blue socket, right arm the red peg; the peg is inserted in the air (ACT).

    Stages (ACT): 1 both grippers touch their object; 2 and neither object touches the table;
    3 the peg touches the socket with both objects off the table; 4 the peg touches the pin.
    """

    name = "bimanual_insertion"
    paper_name = "Bimanual Insertion"
    scene_xml = {
        "joint": "bimanual_viperx_insertion.xml",
        "ee": "bimanual_viperx_end_effector_insertion.xml",
    }
    object_joints = ("red_peg_joint", "blue_socket_joint")
    columns = (("Lift", 2), ("Insert", 4))
    max_steps = 400
    #: final meet offset of each gripper from the centre (ACT: 0.05; 0.045 makes the joint replays
    #: succeed on MuJoCo >= 3, where the peg otherwise stops about 1 mm short of the pin)
    meet_offset = 0.045
    #: height of the right gripper over the left at the meet point (ACT: 0.00715, with which 5/45
    #: end-effector rollouts jam the peg on the socket rim on MuJoCo >= 3; 0.01: 45/45)
    lift_right = 0.010

    def sample_object_poses(self, rng):
        peg = uniform_pose(rng, (0.1, 0.2), (0.4, 0.6), 0.05)
        socket = uniform_pose(rng, (-0.2, -0.1), (0.4, 0.6), 0.05)
        return np.concatenate([peg, socket])

    def stage(self, bound, contacts: ContactSet, physics) -> int:
        peg, socket, table = bound.geoms("red_peg"), bound.geoms(*SOCKET_GEOMS), bound.geoms("table")
        touch_left = contacts.touching(socket, bound.geoms("vx300s_left/10_left_gripper_finger"))
        touch_right = contacts.touching(peg, bound.geoms("vx300s_right/10_right_gripper_finger"))
        peg_table = contacts.touching(peg, table)
        socket_table = contacts.touching(socket, table)
        peg_socket = contacts.touching(peg, socket)
        pin = contacts.touching(peg, bound.geoms("pin"))
        stage = 0
        if touch_left and touch_right:
            stage = 1
        if touch_left and touch_right and not peg_table and not socket_table:
            stage = 2
        if peg_socket and not peg_table and not socket_table:
            stage = 3
        if pin:
            stage = 4
        return stage

    def expert_waypoints(self, init_left, init_right, object_poses):
        peg_xyz, socket_xyz = object_poses[:3], object_poses[7:10]
        quat_right = quat_mul(init_right[3:], axis_angle_quat([0, 1, 0], -60))
        quat_left = quat_mul(init_right[3:], axis_angle_quat([0, 1, 0], 60))
        meet = np.array([0, 0.5, 0.15])
        lift_right = self.lift_right
        off = self.meet_offset
        left = [
            Waypoint(0, init_left[:3], init_left[3:], 0),  # sleep
            Waypoint(120, socket_xyz + [0, 0, 0.08], quat_left, 1),  # approach the socket
            Waypoint(170, socket_xyz + [0, 0, -0.03], quat_left, 1),  # go down
            Waypoint(220, socket_xyz + [0, 0, -0.03], quat_left, 0),  # close gripper
            Waypoint(285, meet + [-0.1, 0, 0], quat_left, 0),  # approach meet position
            Waypoint(340, meet + [-off, 0, 0], quat_left, 0),  # insertion
            Waypoint(400, meet + [-off, 0, 0], quat_left, 0),  # stay
        ]
        right = [
            Waypoint(0, init_right[:3], init_right[3:], 0),  # sleep
            Waypoint(120, peg_xyz + [0, 0, 0.08], quat_right, 1),  # approach the peg
            Waypoint(170, peg_xyz + [0, 0, -0.03], quat_right, 1),  # go down
            Waypoint(220, peg_xyz + [0, 0, -0.03], quat_right, 0),  # close gripper
            Waypoint(285, meet + [0.1, 0, lift_right], quat_right, 0),  # approach meet position
            Waypoint(340, meet + [off, 0, lift_right], quat_right, 0),  # insertion
            Waypoint(400, meet + [off, 0, lift_right], quat_right, 0),  # stay
        ]
        return left, right
