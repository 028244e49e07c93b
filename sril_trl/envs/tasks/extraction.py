"""Bimanual Extraction: the peg starts inserted in the socket; the arms pull it out and put both down.

The scene is ACT's insertion scene (the same red peg and blue socket with its pin); only the initial
poses differ: the socket rests on the table and the peg lies in it, its inner end 2 mm from the pin,
its outer end resting on the table.

Examples:
    >>> import numpy as np
    >>> from sril_trl.envs.tasks import TASKS
    >>> task = TASKS["bimanual_extraction"]
    >>> poses = task.sample_object_poses(np.random.default_rng(0))
    >>> peg, socket = poses[:3], poses[7:10]
    >>> bool(np.isclose(peg[0] - socket[0], 0.102)), bool(peg[1] == socket[1])  # inserted along x
    (True, True)
"""
from __future__ import annotations

import numpy as np

from sril_trl.envs.tasks.act_tasks import SOCKET_GEOMS, uniform_pose
from sril_trl.envs.tasks.base import ContactSet, Waypoint, axis_angle_quat, register_task
from sril_trl.envs.tasks.props import PropBound, PropTask

PEG_HALF_LENGTH = 0.06
SOCKET_HALF_LENGTH = 0.06
PIN_HALF_LENGTH = 0.04
PEG_HALF_WIDTH = 0.01
SOCKET_INNER_HALF = 0.018
#: body z of the socket resting on its bottom wall, and of the peg lying on the socket's bottom wall
SOCKET_REST_Z = 0.022
PEG_IN_SOCKET_Z = 0.014


@register_task
class BimanualExtraction(PropTask):
    """Left arm holds the blue socket, right arm the red peg; they pull the peg out and put both down.

    Stages, computed at each instant from contacts and poses (success = stage 4 at some step;
    stage 4 holds at the expert's end state):

    1. the left gripper grasps the socket (both fingers touch a socket wall) and the right grasps the peg;
    2. both grasped and neither object touches the table;
    3. the peg is out of the socket -- no peg-socket (or pin) contact, and in the socket's frame the
       peg's centre is more than ``axial_clear`` along the tube's axis (0.125 m = both half lengths
       + 5 mm) or more than ``lateral_clear`` across it (0.03 m = half the tube's inner width + the
       peg's half width + 2 mm), so no part of the peg can be in the tube -- while both are still
       grasped;
    4. the peg is out of the socket as in 3, both objects touch the table and no robot geom touches
       either of them (released).
    """

    name = "bimanual_extraction"
    paper_name = "Bimanual Extraction"
    scene_xml = {
        "joint": "bimanual_viperx_insertion.xml",
        "ee": "bimanual_viperx_end_effector_insertion.xml",
    }
    object_joints = ("red_peg_joint", "blue_socket_joint")
    columns = (("Grasp", 1), ("Extract", 3))
    max_steps = 600  # 1.8x the expert's mean first-success step (306.9), rounded up to 50
    demo_steps = 400  # the expert's demos end at its last waypoint, as before the limit was raised
    #: peg-centre offsets (m, socket frame) beyond which the peg is out of the tube: along its axis
    #: both half lengths + 5 mm; across it the tube's inner half width + the peg's half width + 2 mm
    axial_clear = PEG_HALF_LENGTH + SOCKET_HALF_LENGTH + 0.005
    lateral_clear = SOCKET_INNER_HALF + PEG_HALF_WIDTH + 0.002
    #: gap (m) between the peg's inner end and the pin at the start
    pin_gap = 0.002

    def add_props(self, spec):
        pass  # the insertion scene's peg and socket, as shipped

    def sample_object_poses(self, rng):
        socket = uniform_pose(rng, (-0.15, -0.05), (0.4, 0.6), SOCKET_REST_Z)
        peg = socket.copy()
        peg[0] += PIN_HALF_LENGTH + PEG_HALF_LENGTH + self.pin_gap
        peg[2] = PEG_IN_SOCKET_Z
        return np.concatenate([peg, socket])

    def support_geoms(self):
        # the peg starts lying in the socket (its outer end on the table), the socket on the table
        return (("table", *SOCKET_GEOMS, "pin"), ("table",))

    def peg_out(self, bound: PropBound, physics) -> bool:
        """The peg's centre is clear of the socket's tube (pose test only)."""
        data = physics.data
        socket = bound.body("socket")
        local = data.xmat[socket].reshape(3, 3).T @ (data.xpos[bound.body("peg")] - data.xpos[socket])
        return bool(abs(local[0]) > self.axial_clear or np.abs(local[1:]).max() > self.lateral_clear)

    def stage(self, bound: PropBound, contacts: ContactSet, physics) -> int:
        peg, socket, table = bound.geoms("red_peg"), bound.geoms(*SOCKET_GEOMS, "pin"), bound.geoms("table")
        out = self.peg_out(bound, physics) and not contacts.touching(peg, socket)
        peg_table, socket_table = contacts.touching(peg, table), contacts.touching(socket, table)
        if out and peg_table and socket_table and self.released(bound, contacts, peg, socket):
            return 4
        grasped = self.grasps(bound, contacts, "left", socket) and self.grasps(bound, contacts, "right", peg)
        if out and grasped:
            return 3
        if grasped and not peg_table and not socket_table:
            return 2
        return 1 if grasped else 0

    def expert_waypoints(self, init_left, init_right, object_poses):
        peg, socket = object_poses[:3].copy(), object_poses[7:10].copy()
        quat_right = axis_angle_quat([0, 1, 0], -60)
        quat_left = axis_angle_quat([0, 1, 0], 60)
        # grasp points: the socket a little left of its centre, the peg on its outer part
        left_grasp = np.array([socket[0] - 0.02, socket[1], 0.02])
        right_grasp = np.array([peg[0] + 0.03, peg[1], 0.02])
        up, lift = np.array([0, 0, 0.08]), np.array([0, 0, 0.06])
        pull = np.array([0.06, 0, 0])  # each arm; the centres end 0.22 m apart
        down = np.array([0, 0, 0.003])  # put down 3 mm over the grasp height
        left = [
            Waypoint(0, init_left[:3], init_left[3:], 0),  # sleep
            Waypoint(100, left_grasp + up, quat_left, 1),  # approach the socket
            Waypoint(140, left_grasp, quat_left, 1),  # go down
            Waypoint(170, left_grasp, quat_left, 0),  # close gripper
            Waypoint(200, left_grasp + lift, quat_left, 0),  # lift
            Waypoint(250, left_grasp + lift - pull, quat_left, 0),  # pull the socket off the peg
            Waypoint(290, left_grasp - pull + down, quat_left, 0),  # put down
            Waypoint(310, left_grasp - pull + down, quat_left, 1),  # release
            Waypoint(350, left_grasp - pull + up, quat_left, 1),  # retreat
            Waypoint(400, left_grasp - pull + up, quat_left, 1),  # stay
        ]
        right = [
            Waypoint(0, init_right[:3], init_right[3:], 0),  # sleep
            Waypoint(100, right_grasp + up, quat_right, 1),  # approach the peg
            Waypoint(140, right_grasp, quat_right, 1),  # go down
            Waypoint(170, right_grasp, quat_right, 0),  # close gripper
            Waypoint(200, right_grasp + lift, quat_right, 0),  # lift
            Waypoint(250, right_grasp + lift + pull, quat_right, 0),  # pull the peg out
            Waypoint(290, right_grasp + pull + down, quat_right, 0),  # put down
            Waypoint(310, right_grasp + pull + down, quat_right, 1),  # release
            Waypoint(350, right_grasp + pull + up, quat_right, 1),  # retreat
            Waypoint(400, right_grasp + pull + up, quat_right, 1),  # stay
        ]
        return left, right
