"""Bimanual Stack: the red cube goes to the table centre, the blue cube on top of it.

Examples:
    >>> import numpy as np
    >>> from sril_trl.envs.tasks import TASKS
    >>> task = TASKS["bimanual_stack"]
    >>> task.columns, task.object_joints
    ((('Pick', 2), ('Stack', 4)), ('red_cube_joint', 'blue_cube_joint'))
    >>> poses = task.sample_object_poses(np.random.default_rng(0))
    >>> poses.shape, bool(poses[0] > 0 > poses[7])  # red on the right arm's side, blue on the left's
    ((14,), True)
"""
from __future__ import annotations

import numpy as np

from sril_trl.envs.tasks.act_tasks import uniform_pose
from sril_trl.envs.tasks.base import ContactSet, Waypoint, axis_angle_quat, register_task
from sril_trl.envs.tasks.props import CUBE_HALF, PropBound, PropTask, add_cube

#: where the red cube goes: the table centre between the arms (x, y)
TABLE_CENTRE = np.array([0.0, 0.5])


@register_task
class BimanualStack(PropTask):
    """Right arm puts the red cube on the table centre, left arm stacks the blue cube on it.

    Stages, computed at each instant from contacts and poses (success = stage 4 at some step;
    stage 4 holds at the expert's end state):

    1. the right gripper grasps the red cube (both fingers touch it) and the left grasps the blue one;
    2. both grasped and neither cube touches the table;
    3. the red cube rests on the table centre (touches the table, centre within ``centre_tol`` of
       :data:`TABLE_CENTRE`) untouched by any robot geom, while the left gripper holds the blue cube
       off the table;
    4. the red cube rests on the table centre as in 3, and the blue cube rests on it: they touch, the
       blue cube does not touch the table, its centre is above the red one's (height difference
       >= 1.5 half edges, horizontal offset <= one half edge), and no robot geom touches either cube.
    """

    name = "bimanual_stack"
    paper_name = "Bimanual Stack"
    scene_xml = {
        "joint": "bimanual_viperx_transfer_cube.xml",
        "ee": "bimanual_viperx_end_effector_transfer_cube.xml",
    }
    remove_bodies = ("box",)
    object_joints = ("red_cube_joint", "blue_cube_joint")
    columns = (("Pick", 2), ("Stack", 4))
    max_steps = 750  # 1.8x the expert's mean first-success step (403.9), rounded up to 50
    demo_steps = 500  # the expert's demos end at its last waypoint, as before the limit was raised
    #: tolerance (m) on the red cube's distance to the table centre
    centre_tol = 0.05

    def add_props(self, spec):
        add_cube(spec, "red_cube", rgba=(1, 0, 0, 1))
        add_cube(spec, "blue_cube", rgba=(0, 0, 1, 1))

    def sample_object_poses(self, rng):
        red = uniform_pose(rng, (0.1, 0.2), (0.4, 0.6), CUBE_HALF)
        blue = uniform_pose(rng, (-0.2, -0.1), (0.4, 0.6), CUBE_HALF)
        return np.concatenate([red, blue])

    def support_geoms(self):
        # each cube rests on the table (or, placed by hand, on the other cube)
        return (("table", "blue_cube"), ("table", "red_cube"))

    def stage(self, bound: PropBound, contacts: ContactSet, physics) -> int:
        red, blue, table = bound.geoms("red_cube"), bound.geoms("blue_cube"), bound.geoms("table")
        xpos = physics.data.xpos
        red_pos, blue_pos = xpos[bound.body("red_cube")], xpos[bound.body("blue_cube")]
        red_table = contacts.touching(red, table)
        blue_table = contacts.touching(blue, table)
        red_placed = (
            red_table
            and np.linalg.norm(red_pos[:2] - TABLE_CENTRE) <= self.centre_tol
            and self.released(bound, contacts, red)
        )
        offset = blue_pos - red_pos
        blue_on_red = (
            contacts.touching(blue, red)
            and not blue_table
            and offset[2] >= 1.5 * CUBE_HALF
            and np.linalg.norm(offset[:2]) <= CUBE_HALF
        )
        if red_placed and blue_on_red and self.released(bound, contacts, blue):
            return 4
        if red_placed and self.grasps(bound, contacts, "left", blue) and not blue_table:
            return 3
        grasped = self.grasps(bound, contacts, "right", red) and self.grasps(bound, contacts, "left", blue)
        if grasped and not red_table and not blue_table:
            return 2
        return 1 if grasped else 0

    def expert_waypoints(self, init_left, init_right, object_poses):
        red, blue = object_poses[:3], object_poses[7:10]
        quat_right = axis_angle_quat([0, 1, 0], -60)
        quat_left = axis_angle_quat([0, 1, 0], 60)
        grasp = np.array([0, 0, 0.015])  # grasp point over the cube centre
        up = np.array([0, 0, 0.1])
        centre = np.array([*TABLE_CENTRE, CUBE_HALF])
        on_red = centre + [0, 0, 2 * CUBE_HALF + 0.004]  # blue centre over the red cube, 4 mm of drop
        right = [
            Waypoint(0, init_right[:3], init_right[3:], 0),  # sleep
            Waypoint(90, red + up, quat_right, 1),  # approach the red cube
            Waypoint(130, red + grasp, quat_right, 1),  # go down
            Waypoint(160, red + grasp, quat_right, 0),  # close gripper
            Waypoint(190, red + up, quat_right, 0),  # lift
            Waypoint(240, centre + up, quat_right, 0),  # over the table centre
            Waypoint(280, centre + grasp + [0, 0, 0.004], quat_right, 0),  # put down
            Waypoint(300, centre + grasp + [0, 0, 0.004], quat_right, 1),  # release
            Waypoint(340, centre + [0.12, 0, 0.15], quat_right, 1),  # retreat
            Waypoint(500, centre + [0.12, 0, 0.15], quat_right, 1),  # stay
        ]
        left = [
            Waypoint(0, init_left[:3], init_left[3:], 0),  # sleep
            Waypoint(90, blue + up, quat_left, 1),  # approach the blue cube
            Waypoint(130, blue + grasp, quat_left, 1),  # go down
            Waypoint(160, blue + grasp, quat_left, 0),  # close gripper
            Waypoint(190, blue + up, quat_left, 0),  # lift
            Waypoint(300, blue + up, quat_left, 0),  # wait for the red cube
            Waypoint(350, on_red + up, quat_left, 0),  # over the red cube
            Waypoint(390, on_red + grasp, quat_left, 0),  # put down on it
            Waypoint(410, on_red + grasp, quat_left, 1),  # release
            Waypoint(450, on_red + [-0.12, 0, 0.15], quat_left, 1),  # retreat
            Waypoint(500, on_red + [-0.12, 0, 0.15], quat_left, 1),  # stay
        ]
        return left, right
