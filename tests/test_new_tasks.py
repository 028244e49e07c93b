"""The paper's four non-ACT tasks: scenes, randomization, stage rules on hand-built states, experts."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from sril_trl.envs import TASKS, make_env, run_expert
from sril_trl.envs.aloha import START_ARM_POSE, AlohaEnv
from sril_trl.envs.tasks.base import ContactSet
from sril_trl.envs.tasks.props import CUBE_HALF, OpenBox, base_spec, start_mocap_poses
from sril_trl.envs.tasks.restore import BOX
from task_helpers import FakeContacts, hold_action

NEW_TASKS = ["bimanual_extraction", "bimanual_stack", "transfer_restore", "bimanual_restore"]
LF, RF = "vx300s_left/10_left_gripper_finger", "vx300s_left/10_right_gripper_finger"
RLF, RRF = "vx300s_right/10_left_gripper_finger", "vx300s_right/10_right_gripper_finger"
IDENTITY = [1.0, 0, 0, 0]



def stage_at(env, poses, pairs, arm_offset=0.0):
    """Stage of ``env``'s task with objects at ``poses`` ([n_objects, 7]) and the given contacts."""
    data = env.physics.data
    data.qpos[:16] = START_ARM_POSE
    data.qpos[0] += arm_offset
    data.qpos[env._bound.object_qpos_adr] = np.concatenate(poses)
    env.physics.forward()
    return env.task.stage(env._bound, FakeContacts(env._bound, pairs), env.physics)


def pose(xyz, quat=IDENTITY):
    return np.r_[xyz, quat]


# -- scenes and randomization ------------------------------------------------------------------------
@pytest.mark.parametrize("task", NEW_TASKS)
def test_scene_and_seeded_poses(task):
    env = make_env(task, seed=3)
    n_obj = len(TASKS[task].object_joints)
    assert env.physics.model.nq == 16 + 7 * n_obj  # the robot plus one free joint per object
    assert AlohaEnv(task, control="ee").physics.model.nmocap == 2
    td = env.reset()
    p1 = td["observation", "env_state"]
    p2 = make_env(task, seed=3).reset()["observation", "env_state"]
    p3 = make_env(task, seed=4).reset()["observation", "env_state"]
    assert torch.equal(p1, p2) and not torch.equal(p1, p3)
    # the objects start at rest: holding the start pose, nothing moves beyond settling and no stage fires
    hold = lambda td: td.set("action", hold_action())  # noqa: E731
    out = env.rollout(30, policy=hold, tensordict=td, auto_reset=False)
    assert (out["next", "stage"] == 0).all()
    end = out["next", "observation", "env_state"][-1].reshape(n_obj, 7)
    assert (end[:, :3] - p1.reshape(n_obj, 7)[:, :3]).abs().max() < 0.005


def test_extraction_starts_inserted():
    env = make_env("bimanual_extraction", seed=0)
    td = env.reset()
    poses = td["observation", "env_state"].numpy()
    peg, socket = poses[:3], poses[7:10]
    # peg along the socket's axis, inner end 2 mm from the pin's end (0.04 + 0.06 + 0.002)
    assert peg[0] - socket[0] == pytest.approx(0.102, abs=1e-6) and peg[1] == socket[1]
    env.rollout(20, policy=lambda td: td.set("action", hold_action()), tensordict=td, auto_reset=False)
    contacts, bound = ContactSet(env.physics), env._bound
    assert contacts.touching(bound.geoms("red_peg"), bound.geoms("socket-1"))  # lying in the tube
    assert contacts.touching(bound.geoms("red_peg"), bound.geoms("table"))  # outer end on the table


def test_restore_box_faces_the_left_arm():
    for seed in range(5):
        poses = TASKS["bimanual_restore"].sample_object_poses(np.random.default_rng(seed))
        box = poses[7:]
        yaw = 2 * np.arctan2(box[6], box[3])
        assert yaw == pytest.approx(np.arctan2(box[1] - 0.5, box[0] + 0.469))
        assert -0.2 <= box[0] <= -0.1 and box[2] == pytest.approx(BOX.rest_z)


def test_open_box_geometry_and_contains():
    box = OpenBox(inner=0.04, thickness=0.003, wall_height=0.03)
    assert box.outer == pytest.approx(0.046) and box.rest_z == 0.003
    assert box.wall_top == pytest.approx(0.027)  # 3 cm walls standing on the table, origin 3 mm up
    eye = np.eye(3)
    on_floor = [0, 0, box.floor_top + CUBE_HALF]
    assert box.contains([0, 0, 0], eye, on_floor)
    assert box.contains([0, 0, 0], eye, [0.02, -0.02, on_floor[2]])  # 2 cm of play each way
    assert not box.contains([0, 0, 0], eye, [0.04, 0, on_floor[2]])  # through the wall
    assert not box.contains([0, 0, 0], eye, [0, 0, 0.06])  # above the box
    tipped = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])  # on its side
    assert not box.contains([0, 0, 0], tipped, on_floor)


def test_base_spec_rejects_an_unknown_body():
    with pytest.raises(ValueError, match="has no body 'nope' to remove"):
        base_spec("bimanual_viperx_transfer_cube.xml", remove=("nope",))


def test_start_mocap_poses_hold_the_start_pose():
    env = AlohaEnv("transfer_cube", control="ee")
    left, right = start_mocap_poses()
    action = torch.tensor(np.r_[left, 0.1, right, 0.1], dtype=torch.float32)
    env.rollout(40, policy=lambda td: td.set("action", action), tensordict=env.reset(), auto_reset=False)
    arms = np.r_[env.physics.data.qpos[0:6], env.physics.data.qpos[8:14]]
    assert np.abs(arms - np.r_[START_ARM_POSE[0:6], START_ARM_POSE[8:14]]).max() < 0.02


# -- stage rules on hand-built states -----------------------------------------------------------------
def test_extraction_stages():
    env = make_env("bimanual_extraction")
    socket = pose([-0.1, 0.5, 0.022])
    inserted = [pose([0.002, 0.5, 0.014]), socket]
    out_axial = [pose([0.13, 0.5, 0.01]), socket]  # 0.23 apart along the axis
    out_side = [pose([-0.1, 0.56, 0.01]), socket]  # lying beside the socket
    grasp = [("socket-3", LF), ("socket-4", RF), ("red_peg", RLF), ("red_peg", RRF)]
    on_table = [("red_peg", "table"), ("socket-1", "table")]
    cases = [
        (inserted, [("red_peg", "socket-1")] + on_table, 0),
        (inserted, grasp[:3] + on_table, 0),  # one right finger only: not a grasp
        (inserted, grasp + on_table + [("red_peg", "socket-1")], 1),
        (inserted, grasp + [("red_peg", "socket-1")], 2),  # both lifted, still inserted
        (out_axial, grasp, 3),
        (out_axial, grasp + [("red_peg", "pin")], 2),  # still touching: not out
        (out_axial, grasp + on_table, 3),  # put down, not released yet
        (out_axial, on_table, 4),
        (out_side, on_table, 4),
        (out_axial, on_table + [("socket-2", "vx300s_left/7_gripper")], 0),  # a gripper still on it
        (out_axial, [("red_peg", "table")], 0),  # socket still in the air
        (inserted, on_table, 0),  # released, but never extracted
        ([pose([-0.01, 0.5, 0.014]), socket], on_table, 0),  # 0.09 apart, in the tube
    ]
    for poses, pairs, expected in cases:
        assert stage_at(env, poses, pairs) == expected, (poses[0][:3], pairs)


def test_stack_stages():
    env = make_env("bimanual_stack")
    red_centre = pose([0.01, 0.49, 0.02])
    blue_on_red = pose([0.015, 0.495, 0.06])
    grasp = [("red_cube", RLF), ("red_cube", RRF), ("blue_cube", LF), ("blue_cube", RF)]
    table = [("red_cube", "table"), ("blue_cube", "table")]
    start = [pose([0.15, 0.5, 0.02]), pose([-0.15, 0.5, 0.02])]
    lifted = [pose([0.15, 0.5, 0.1]), pose([-0.15, 0.5, 0.1])]
    blue_held = [red_centre, pose([-0.1, 0.5, 0.1])]
    stacked = [red_centre, blue_on_red]
    red_down = [("red_cube", "table")]
    blue_pinch = [("blue_cube", LF), ("blue_cube", RF)]
    on_red = red_down + [("blue_cube", "red_cube")]
    cases = [
        (start, table, 0),
        (start, grasp + table, 1),
        (lifted, grasp, 2),
        (lifted, grasp[1:], 0),  # the red cube held by one finger only
        (blue_held, red_down + blue_pinch, 3),
        (blue_held, red_down + [("red_cube", RLF)] + blue_pinch, 0),  # the right still touches red
        ([pose([0.12, 0.5, 0.02]), pose([-0.1, 0.5, 0.1])], red_down + blue_pinch, 0),  # red off-centre
        (stacked, on_red, 4),
        (stacked, on_red + blue_pinch, 3),
        (stacked, on_red + blue_pinch[:1], 0),  # not released
        ([red_centre, pose([0.05, 0.49, 0.02])], table + [("blue_cube", "red_cube")], 0),  # side by side
        ([red_centre, pose([0.045, 0.49, 0.055])], on_red, 0),  # overhanging
        ([pose([0.1, 0.5, 0.02]), pose([0.1, 0.5, 0.06])], on_red, 0),  # stacked off-centre
    ]
    for poses, pairs, expected in cases:
        assert stage_at(env, poses, pairs) == expected, pairs


def box_pose(xy, yaw_quat=IDENTITY):
    return pose([*xy, BOX.rest_z], yaw_quat)


def cube_in(box_xy, dz=0.0):
    return pose([box_xy[0] + 0.01, box_xy[1], BOX.rest_z + BOX.floor_top + CUBE_HALF + dz])


BOX_ON_TABLE = [("blue_box_floor", "table"), ("blue_box_wall_-x", "table")]


def test_transfer_restore_stages():
    env = make_env("transfer_restore")
    box = box_pose([-0.15, 0.5])
    air = [pose([0, 0.5, 0.25]), box]
    cases = [
        ([pose([0.1, 0.5, 0.02]), box], [("red_cube", "table"), ("red_cube", RLF)] + BOX_ON_TABLE, 0),
        (air, [("red_cube", RLF), ("red_cube", RRF)] + BOX_ON_TABLE, 1),
        (air, [("red_cube", RLF), ("red_cube", RRF), ("red_cube", LF)] + BOX_ON_TABLE, 2),
        (air, [("red_cube", RLF), ("red_cube", LF), ("red_cube", RF)] + BOX_ON_TABLE, 2),  # right still on it
        (air, [("red_cube", LF), ("red_cube", RF)] + BOX_ON_TABLE, 3),
        (air, [("red_cube", LF)] + BOX_ON_TABLE, 2),  # one left finger: not held
        ([cube_in([-0.15, 0.5]), box], [("red_cube", "blue_box_floor")] + BOX_ON_TABLE, 4),
        ([cube_in([-0.15, 0.5]), box], [("red_cube", "blue_box_floor"), ("red_cube", RF)] + BOX_ON_TABLE, 0),
        # held over the box; then beside it, touching its wall
        ([cube_in([-0.15, 0.5], 0.05), box], [("red_cube", LF), ("red_cube", RF)] + BOX_ON_TABLE, 3),
        ([pose([-0.08, 0.5, 0.02]), box], [("red_cube", "table"), ("red_cube", "blue_box_wall_+x")], 0),
        ([cube_in([-0.15, 0.5]), box], [("red_cube", "blue_box_floor")], 0),  # the box is not on the table
    ]
    for poses, pairs, expected in cases:
        assert stage_at(env, poses, pairs) == expected, pairs


def test_bimanual_restore_stages():
    env = make_env("bimanual_restore")
    xy = [-0.15, 0.5]
    box = box_pose(xy)
    held_box = pose([xy[0], xy[1], 0.1])
    in_held = pose([xy[0] + 0.01, xy[1], 0.1 + BOX.floor_top + CUBE_HALF])
    pinch = [("blue_box_wall_-y", LF), ("blue_box_wall_-y", RF)]
    cube_grasp = [("red_cube", RLF), ("red_cube", RRF)]
    restored = [("red_cube", "blue_box_floor")] + BOX_ON_TABLE
    cases = [
        ([pose([0.15, 0.5, 0.02]), box], [("red_cube", "table")] + BOX_ON_TABLE, 0),
        ([pose([0.15, 0.5, 0.02]), box], [("red_cube", "table")] + BOX_ON_TABLE + pinch + cube_grasp, 1),
        ([pose([0.15, 0.5, 0.02]), box], [("red_cube", "table")] + BOX_ON_TABLE + pinch[:1] + cube_grasp, 0),
        ([in_held, held_box], pinch + cube_grasp + [("red_cube", "blue_box_floor")], 2),  # still held: fine
        ([in_held, held_box], pinch + [("red_cube", "blue_box_floor")], 2),
        ([pose([0.0, 0.5, 0.1]), held_box], pinch + cube_grasp, 1),  # cube beside the box
        ([in_held, held_box], [("red_cube", "blue_box_floor")], 0),  # box in the air, not held
        ([cube_in(xy), box], restored + pinch, 0),  # box not released yet
        ([cube_in(xy), box], restored, 4),  # the arms are at the start pose
    ]
    for poses, pairs, expected in cases:
        assert stage_at(env, poses, pairs) == expected, pairs
    assert stage_at(env, [cube_in(xy), box], restored, arm_offset=0.09) == 4
    assert stage_at(env, [cube_in(xy), box], restored, arm_offset=0.2) == 3  # restored, not homed


# -- scripted experts ---------------------------------------------------------------------------------
@pytest.mark.parametrize("task", NEW_TASKS)
def test_expert_replay_succeeds_and_ends_in_stage_4(task):
    for seed in (1, 7):
        episode, success = run_expert(task, seed)
        stage = episode["next", "stage"][:, 0]
        assert success, (task, seed, stage.max())
        assert episode.batch_size == (TASKS[task].demo_length,)  # as long as before the limit was raised
        assert int(stage[-1]) == 4  # the success state persists to the end of the episode


def test_episode_limits_follow_the_rule():
    """ceil(1.8 x the expert's mean first-success step / 50) x 50 for the tasks of this library (transfer cube's
    400 is the same rule); insertion keeps ACT's 400; the demos of a raised limit keep their old length."""
    import math

    expert = {"transfer_cube": 219.8, "bimanual_extraction": 306.9, "bimanual_stack": 403.9,
              "transfer_restore": 447.5, "bimanual_restore": 545.0}  # benchmarks/early_success.py
    for task, step in expert.items():
        assert TASKS[task].max_steps == math.ceil(1.8 * step / 50) * 50, task
    assert {t: TASKS[t].max_steps for t in expert} == {"transfer_cube": 400, "bimanual_extraction": 600,
                                                       "bimanual_stack": 750, "transfer_restore": 850,
                                                       "bimanual_restore": 1000}
    assert TASKS["bimanual_insertion"].max_steps == 400
    assert {t: TASKS[t].demo_length for t in expert} == {"transfer_cube": 400, "bimanual_extraction": 400,
                                                         "bimanual_stack": 500, "transfer_restore": 500,
                                                         "bimanual_restore": 600}
    from sril_trl.envs import make_env

    assert make_env("bimanual_stack", seed=0).max_steps == 750


def test_transfer_restore_grasp_depth_moves_the_take_and_the_drop_together(monkeypatch):
    task = TASKS["transfer_restore"]
    poses = task.sample_object_poses(np.random.default_rng(3))
    left0, right0 = task.expert_waypoints(*start_mocap_poses(), poses)
    assert task.grasp_depth(poses) == 0.0  # the default: the fixed depth
    monkeypatch.setattr(task, "grasp_depth_jitter", 0.02)
    depth = task.grasp_depth(poses)
    assert 0 < abs(depth) <= 0.02 and task.grasp_depth(poses.copy()) == depth  # a function of the poses
    left, right = task.expert_waypoints(*start_mocap_poses(), poses)
    moved = [i for i, (a, b) in enumerate(zip(left0, left)) if not np.allclose(a.xyz, b.xyz)]
    # the take (move in, close, hold) and the drop (over the box, settle, drop, retreat, stay) move by depth in x
    assert moved == [3, 4, 5, 7, 8, 9, 10, 11]
    for i in moved:
        np.testing.assert_allclose(np.asarray(left[i].xyz) - left0[i].xyz, [depth, 0, 0], atol=1e-12)
    assert all(np.allclose(a.xyz, b.xyz) for a, b in zip(right0, right))  # the right arm's plan is unchanged
