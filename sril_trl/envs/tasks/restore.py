"""The two restore tasks: the red cube ends inside the open-top blue box.

* ``transfer_restore``: the right arm hands the cube to the left arm, which drops it into the box;
* ``bimanual_restore``: the left arm lifts the box, the right arm puts the cube into it in the air,
  the box goes back on the table and both arms go back to their start pose.

The box (:class:`~sril_trl.envs.tasks.props.OpenBox`: 8 cm inside, 3 cm walls of 6 mm, 0.03 kg) is
made of five thin box geoms. In ``bimanual_restore`` the left gripper lifts it by pinching its front
wall; that pinch squeezes with only about 1 N per finger (the fingers close almost to their limit on a
6 mm wall, against 4 N on the 4 cm cube), enough for the empty box but not reliably for box + cube
(0.08 kg hanging 4 cm off the pinch). So the scripted expert keeps the cube in the right gripper,
inside the box, until both arms have put the box down; the stage rules do not depend on that choice.

Examples:
    >>> import numpy as np
    >>> from sril_trl.envs.tasks import TASKS
    >>> task = TASKS["transfer_restore"]
    >>> task.columns, task.object_joints
    ((('Transfer', 3), ('Restore', 4)), ('red_cube_joint', 'blue_box_joint'))
    >>> TASKS["bimanual_restore"].columns
    (('Restore', 2), ('Homing', 4))
"""
from __future__ import annotations

import mujoco
import numpy as np

from sril_trl.envs.robot import LEFT_BASE, START_ARM_POSE
from sril_trl.envs.tasks.act_tasks import IDENTITY_QUAT, uniform_pose
from sril_trl.envs.tasks.base import ContactSet, Waypoint, axis_angle_quat, quat_mul, register_task
from sril_trl.envs.tasks.props import (
    CUBE_HALF,
    OpenBox,
    PropBound,
    PropTask,
    add_cube,
    add_open_box,
    start_mocap_poses,
)

BOX = OpenBox(inner=0.04, thickness=0.003, wall_height=0.03, mass=0.03)  # the props default
BOX_GEOMS = BOX.geom_names("blue_box")


class _RestoreTask(PropTask):
    """Shared scene (red cube + blue box on the transfer-cube scene) and the "cube in box" test."""

    scene_xml = {
        "joint": "bimanual_viperx_transfer_cube.xml",
        "ee": "bimanual_viperx_end_effector_transfer_cube.xml",
    }
    remove_bodies = ("box",)
    object_joints = ("red_cube_joint", "blue_box_joint")
    box = BOX

    def add_props(self, spec):
        add_cube(spec, "red_cube", rgba=(1, 0, 0, 1))
        add_open_box(spec, "blue_box", self.box)

    def support_geoms(self):
        # the cube rests on the table (or, placed by hand, in the box), the box on the table
        return (("table", *BOX_GEOMS), ("table",))

    def cube_in_box(self, bound: PropBound, contacts: ContactSet, physics) -> bool:
        """The cube lies in the box's interior (pose test) and rests on it (touches it, not the table)."""
        data = physics.data
        box_id = bound.body("blue_box")
        inside = self.box.contains(data.xpos[box_id], data.xmat[box_id], data.xpos[bound.body("red_cube")])
        cube = bound.geoms("red_cube")
        return (
            inside
            and contacts.touching(cube, bound.geoms(*BOX_GEOMS))
            and not contacts.touching(cube, bound.geoms("table"))
        )


@register_task
class TransferRestore(_RestoreTask):
    """Right arm picks the red cube and hands it to the left arm, which drops it into the blue box.

    Stages, computed at each instant from contacts and poses (success = stage 4 at some step;
    stage 4 holds at the expert's end state). "In the air" = touching neither the table nor the box.

    1. a right finger touches the cube and the cube is in the air (the right arm lifted it);
    2. a left finger touches the cube in the air (ACT's transfer success);
    3. both left fingers touch the cube in the air and no right-arm geom touches it (held by the left
       arm alone);
    4. the cube is inside the box (centre within the walls, above the floor, below the wall tops, box
       upright), touches the box and not the table, no robot geom touches it, and the box stands on
       the table.
    """

    name = "transfer_restore"
    paper_name = "Transfer and Restore"
    columns = (("Transfer", 3), ("Restore", 4))
    max_steps = 850  # 1.8x the expert's mean first-success step (447.5), rounded up to 50
    demo_steps = 500  # the expert's demos end at its last waypoint, as before the limit was raised
    #: half range (m) of a per-episode grasp depth at the hand-over: the left fingers close this much further
    #: along +x over the cube (or less far), and the drop point moves with them so the cube still lands in the
    #: box centre; drawn from a generator seeded by the episode's object poses (0: the fixed depth)
    grasp_depth_jitter: float = 0.0

    def sample_object_poses(self, rng):
        cube = uniform_pose(rng, (0.0, 0.2), (0.4, 0.6), CUBE_HALF)  # ACT's transfer-cube range
        box = uniform_pose(rng, (-0.2, -0.1), (0.4, 0.6), self.box.rest_z)
        return np.concatenate([cube, box])

    def stage(self, bound: PropBound, contacts: ContactSet, physics) -> int:
        cube, box, table = bound.geoms("red_cube"), bound.geoms(*BOX_GEOMS), bound.geoms("table")
        if (
            self.cube_in_box(bound, contacts, physics)
            and self.released(bound, contacts, cube)
            and contacts.touching(box, table)
        ):
            return 4
        in_air = not contacts.touching(cube, table) and not contacts.touching(cube, box)
        if not in_air:
            return 0
        right_arm = contacts.touching(cube, bound.robot_geoms["right"])
        if self.grasps(bound, contacts, "left", cube) and not right_arm:
            return 3
        if self.touches(bound, contacts, "left", cube):
            return 2
        return 1 if self.touches(bound, contacts, "right", cube) else 0

    def expert_waypoints(self, init_left, init_right, object_poses):
        cube, box = object_poses[:3], object_poses[7:10]
        # the right arm: ACT's transfer-cube pick and hand-over
        pick_quat = axis_angle_quat([0, 1, 0], -60)
        meet_left_quat = axis_angle_quat([1, 0, 0], 90)
        meet = np.array([0, 0.5, 0.25])
        grasp = np.array([0, 0, 0.015])
        # the left fingers close `depth` further along +x than the fixed depth; the cube then sits `depth`
        # closer to them, so the drop point moves by `depth` too (the gripper's x axis stays the world's)
        depth = np.array([self.grasp_depth(object_poses), 0, 0])
        # the left arm drops the cube from 1.5 cm over the walls, the gripper horizontal; the cube
        # hangs about `hang` ahead of the left grasp point
        hang = np.array([-0.007, 0, 0])
        drop = np.array([box[0], box[1], self.box.rest_z + self.box.wall_top + CUBE_HALF + 0.015]) - hang + depth
        take = meet + [0.02, 0, -0.02] + depth
        left = [
            Waypoint(0, init_left[:3], init_left[3:], 0),  # sleep
            Waypoint(120, meet + [-0.1, 0, -0.02], meet_left_quat, 1),  # approach meet position
            Waypoint(270, meet + [-0.1, 0, -0.02], meet_left_quat, 1),  # wait for the cube to settle
            Waypoint(310, take, meet_left_quat, 1),  # move to meet position
            Waypoint(330, take, meet_left_quat, 0),  # close gripper
            Waypoint(350, take, meet_left_quat, 0),  # hold while the right lets go
            Waypoint(380, meet + [-0.1, 0, -0.02], meet_left_quat, 0),  # take the cube away
            Waypoint(420, drop, IDENTITY_QUAT, 0),  # over the box, turning the wrist
            Waypoint(435, drop, IDENTITY_QUAT, 0),  # settle
            Waypoint(445, drop, IDENTITY_QUAT, 1),  # drop the cube
            Waypoint(470, drop + [-0.1, 0, 0.1], IDENTITY_QUAT, 1),  # retreat
            Waypoint(500, drop + [-0.1, 0, 0.1], IDENTITY_QUAT, 1),  # stay
        ]
        right = [
            Waypoint(0, init_right[:3], init_right[3:], 0),  # sleep
            Waypoint(90, cube + [0, 0, 0.11], pick_quat, 1),  # approach the cube
            Waypoint(130, cube + grasp, pick_quat, 1),  # go down
            Waypoint(160, cube + grasp, pick_quat, 0),  # close gripper
            Waypoint(190, cube + grasp + [0, 0, 0.1], pick_quat, 0),  # lift
            Waypoint(250, meet, pick_quat, 0),  # move to meet position
            Waypoint(335, meet, pick_quat, 0),  # hold while the left gripper closes
            Waypoint(350, meet, pick_quat, 1),  # open gripper
            Waypoint(380, meet + [0.1, 0, 0.02], pick_quat, 1),  # move to the right
            Waypoint(500, meet + [0.1, 0, 0.02], pick_quat, 1),  # stay
        ]
        return left, right

    def grasp_depth(self, object_poses) -> float:
        """The episode's grasp depth offset (m), in [-grasp_depth_jitter, grasp_depth_jitter]; a function of
        its object poses, so a demo and its replays agree."""
        if not self.grasp_depth_jitter:
            return 0.0
        seed = np.frombuffer(np.asarray(object_poses, dtype=np.float64).tobytes(), dtype=np.uint32)
        return float(np.random.default_rng(seed).uniform(-1, 1)) * self.grasp_depth_jitter


@register_task
class BimanualRestore(_RestoreTask):
    """Left arm lifts the blue box, right arm puts the red cube into it in the air, box back, arms home.

    Stages, computed at each instant from contacts and poses (success = stage 4 at some step;
    stage 4 holds at the expert's end state):

    1. the left gripper grasps the box (both fingers touch it) and the right grasps the cube;
    2. the cube is inside the box (pose test of :meth:`OpenBox.contains`, not touching the table)
       while the left gripper grasps the box off the table;
    3. the box stands on the table with the cube inside and resting on it (touching the box, not the
       table), and no robot geom touches the box or the cube (released);
    4. stage 3 holds and both arms are back near their start pose (every arm joint within
       ``home_tol`` rad of ``START_ARM_POSE``).
    """

    name = "bimanual_restore"
    paper_name = "Bimanual Restore"
    columns = (("Restore", 2), ("Homing", 4))
    max_steps = 1000  # 1.8x the expert's mean first-success step (545.0), rounded up to 50
    demo_steps = 600  # the expert's demos end at its last waypoint, as before the limit was raised
    #: tolerance (rad) on each arm joint for "back at the start pose"
    home_tol = 0.1
    #: expert: how high the box is lifted, where along the front wall the left gripper pinches it and
    #: where (x offset from the box centre) the cube goes in
    lift_height = 0.08
    wall_grasp_x = -0.02
    cube_x = 0.012

    def sample_object_poses(self, rng):
        cube = uniform_pose(rng, (0.1, 0.2), (0.4, 0.6), CUBE_HALF)
        box = uniform_pose(rng, (-0.2, -0.1), (0.4, 0.6), self.box.rest_z)
        # the box faces the left arm (turned about z towards the arm's base), so the left gripper
        # pinches its front wall square-on with little forearm roll
        yaw = np.degrees(np.arctan2(box[1] - LEFT_BASE[1], box[0] - LEFT_BASE[0]))
        box[3:] = axis_angle_quat([0, 0, 1], yaw)
        return np.concatenate([cube, box])

    def homed(self, physics) -> bool:
        """Every arm joint within ``home_tol`` of the start pose (fingers excluded)."""
        qpos = physics.data.qpos
        arms = np.r_[qpos[0:6], qpos[8:14]]
        start = np.r_[START_ARM_POSE[0:6], START_ARM_POSE[8:14]]
        return bool(np.all(np.abs(arms - start) <= self.home_tol))

    def stage(self, bound: PropBound, contacts: ContactSet, physics) -> int:
        cube, box, table = bound.geoms("red_cube"), bound.geoms(*BOX_GEOMS), bound.geoms("table")
        box_table = contacts.touching(box, table)
        in_box = self.cube_in_box(bound, contacts, physics)
        if in_box and box_table and self.released(bound, contacts, cube, box):
            return 4 if self.homed(physics) else 3
        box_held = self.grasps(bound, contacts, "left", box)
        data = physics.data
        box_id = bound.body("blue_box")
        cube_pos = data.xpos[bound.body("red_cube")]
        cube_inside = self.box.contains(data.xpos[box_id], data.xmat[box_id], cube_pos)
        if cube_inside and box_held and not box_table and not contacts.touching(cube, table):
            return 2
        return 1 if box_held and self.grasps(bound, contacts, "right", cube) else 0

    def expert_waypoints(self, init_left, init_right, object_poses):
        cube, box = object_poses[:3], object_poses[7:10]
        quat_right = axis_angle_quat([0, 1, 0], -60)
        box_quat = object_poses[10:14]
        box_mat = np.zeros(9)
        mujoco.mju_quat2Mat(box_mat, box_quat)
        box_mat = box_mat.reshape(3, 3)
        # the left gripper points along the box's x axis, tilted down 60 degrees
        quat_left = quat_mul(box_quat, axis_angle_quat([0, 1, 0], 60))
        up = np.array([0, 0, 0.1])
        lift = np.array([0, 0, self.lift_height])
        # it pinches the box's front (-y) wall 1 cm under its top, left of the middle
        front_wall = -(self.box.inner + self.box.thickness)
        wall = box + box_mat @ [self.wall_grasp_x, front_wall, self.box.wall_top - 0.01]
        # the cube goes right of the box centre (clear of the left fingers), 5 mm over the floor
        cube_grasp = np.array([0, 0, 0.015])
        cube_in = box + box_mat @ [self.cube_x, 0, self.box.floor_top + CUBE_HALF + 0.005] + cube_grasp
        # Homing: the start pose's wrist angle (-0.3) is on the other side of the wrist singularity
        # (wrist angle 0) from the tilted grasps; crossing it with the forearm roll still wound up from
        # a sideways reach ends on the flipped wrist branch (roll and rotate near +-2.5 rad). So each
        # gripper first waits, tilted, straight in front of its arm's base until the roll unwinds.
        home_left, home_right = start_mocap_poses()
        tilt_left = axis_angle_quat([0, 1, 0], 60)
        pre_home_left = np.array([-0.2, 0.5, 0.2])
        pre_home_right = np.array([0.2, 0.5, 0.2])
        left = [
            Waypoint(0, init_left[:3], init_left[3:], 0),  # sleep
            Waypoint(100, wall + up, quat_left, 1),  # approach the box wall
            Waypoint(140, wall, quat_left, 1),  # go down
            Waypoint(170, wall, quat_left, 0),  # close gripper
            Waypoint(210, wall + lift, quat_left, 0),  # lift the box
            Waypoint(330, wall + lift, quat_left, 0),  # hold it while the cube goes in
            Waypoint(370, wall + [0, 0, 0.003], quat_left, 0),  # put it back, with the right arm
            Waypoint(385, wall + [0, 0, 0.003], quat_left, 1),  # release
            Waypoint(410, wall + up, quat_left, 1),  # retreat
            Waypoint(440, pre_home_left, tilt_left, 1),  # in front of the arm's base
            Waypoint(490, pre_home_left, tilt_left, 1),  # let the wrist unwind
            Waypoint(540, home_left[:3], home_left[3:], 0),  # home
            Waypoint(600, home_left[:3], home_left[3:], 0),  # stay
        ]
        right = [
            Waypoint(0, init_right[:3], init_right[3:], 0),  # sleep
            Waypoint(90, cube + up, quat_right, 1),  # approach the cube
            Waypoint(130, cube + cube_grasp, quat_right, 1),  # go down
            Waypoint(160, cube + cube_grasp, quat_right, 0),  # close gripper
            Waypoint(200, cube + cube_grasp + lift + up, quat_right, 0),  # lift
            Waypoint(250, cube_in + lift + up, quat_right, 0),  # over the held box
            Waypoint(290, cube_in + lift, quat_right, 0),  # lower the cube into the box
            Waypoint(330, cube_in + lift, quat_right, 0),  # hold it there
            Waypoint(370, cube_in + [0, 0, 0.003], quat_right, 0),  # put the box back, with the left arm
            Waypoint(385, cube_in + [0, 0, 0.003], quat_right, 1),  # release
            Waypoint(410, cube_in + up, quat_right, 1),  # retreat
            Waypoint(440, pre_home_right, quat_right, 1),  # in front of the arm's base
            Waypoint(490, pre_home_right, quat_right, 1),  # let the wrist unwind
            Waypoint(540, home_right[:3], home_right[3:], 0),  # home
            Waypoint(600, home_right[:3], home_right[3:], 0),  # stay
        ]
        return left, right
