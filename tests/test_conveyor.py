"""conveyor_handover: the roller conveyor, seeded starts, stage rules on hand-built states, the expert."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from sril_trl.envs import TASKS, make_env, run_expert
from sril_trl.envs.aloha import START_ARM_POSE, AlohaEnv
from sril_trl.envs.tasks.conveyor import BOX, PART_HALF, RECEIVE_XY
from task_helpers import FakeContacts, hold_action

TASK = TASKS["conveyor_handover"]
BELT = TASK.belt
RLF, RRF = "vx300s_right/10_left_gripper_finger", "vx300s_right/10_right_gripper_finger"
LF = "vx300s_left/10_left_gripper_finger"
IDENTITY = [1.0, 0, 0, 0]



def state(part_xyz, box_xy, speed=0.05):
    return np.r_[part_xyz, IDENTITY, box_xy, BOX.rest_z, IDENTITY, speed]


# -- scene, env_state and seeded starts -------------------------------------------------------------
def test_scene_specs_and_env_state_round_trip():
    env = make_env("conveyor_handover", seed=0)
    check_env_specs(env, seed=0)
    assert env.physics.model.nq == 16 + 2 * 7 + BELT.n_rollers  # robot, part, box, one hinge a roller
    assert AlohaEnv("conveyor_handover", control="ee").physics.model.nmocap == 2
    assert TASK.env_state_dim == 15 and TASK.max_steps == 650
    poses = state([-0.25, BELT.y, BELT.surface_z + PART_HALF], [-0.1, 0.4], speed=0.0475)
    td = env.reset(TensorDict({"object_poses": torch.as_tensor(poses)}, []))
    assert torch.allclose(td["observation", "env_state"], torch.as_tensor(poses, dtype=torch.float32))
    with pytest.raises(ValueError, match=r"'object_poses' must have shape \[15\] for task conveyor_handover"):
        env.reset(TensorDict({"object_poses": torch.zeros(14)}, []))


@pytest.mark.parametrize("speed", [0.05, 0.03])
def test_conveyor_carries_the_part_at_the_set_speed(speed):
    env = make_env("conveyor_handover")
    poses = state([-0.3, BELT.y, BELT.surface_z + PART_HALF], [-0.1, 0.4], speed=speed)
    td = env.reset(TensorDict({"object_poses": torch.as_tensor(poses)}, []))
    out = env.rollout(110, policy=lambda td: td.set("action", hold_action()), tensordict=td, auto_reset=False)
    es = out["next", "observation", "env_state"].double()
    # after 10 steps (the part takes ~5 ms to pick up speed), 100 steps of 0.02 s at `speed`
    moved = es[109, :3] - es[9, :3]
    assert moved[0].item() == pytest.approx(speed * 100 * 0.02, rel=0.002)  # measured: within 0.04%
    assert moved[1:].abs().max() < 5e-4  # it neither drifts sideways nor leaves the rollers
    assert torch.allclose(es[:, 14], torch.full((110,), speed, dtype=torch.float64), atol=1e-7)
    assert (out["next", "stage"] == 0).all()


def test_seeded_starts_differ_reproduce_and_stay_in_range():
    env = make_env("conveyor_handover")
    starts = []
    for seed in range(8):
        env.set_seed(seed)
        starts.append(env.reset()["observation", "env_state"].double().numpy())
    env.set_seed(3)
    assert np.array_equal(env.reset()["observation", "env_state"].double().numpy(), starts[3])
    starts = np.stack(starts)
    assert len({round(s, 6) for s in starts[:, 14]}) == 8 and len({round(x, 6) for x in starts[:, 0]}) == 8
    speed, travel = starts[:, 14], TASK.stop_x - starts[:, 0]
    assert ((speed >= 0.045) & (speed <= 0.055)).all() and ((travel >= 0.38) & (travel <= 0.42)).all()
    assert (np.abs(starts[:, 1] - BELT.y) <= 0.003).all()
    assert np.allclose(starts[:, 2], BELT.surface_z + PART_HALF)
    box = starts[:, 7:10]
    assert ((box[:, 0] >= -0.14) & (box[:, 0] <= -0.08)).all() and ((box[:, 1] >= 0.36) & (box[:, 1] <= 0.44)).all()
    # the part reaches the waiting gripper 6.9 to 9.3 s after the reset
    arrival = [TASK.arrival_step(s) for s in starts]
    assert min(arrival) >= 0.38 / 0.055 / 0.02 and max(arrival) <= 0.42 / 0.045 / 0.02


def test_uncaught_part_falls_into_the_chute():
    env = make_env("conveyor_handover")
    poses = state([BELT.end_x - 0.05, BELT.y, BELT.surface_z + PART_HALF], [-0.1, 0.4], speed=0.05)
    td = env.reset(TensorDict({"object_poses": torch.as_tensor(poses)}, []))
    out = env.rollout(100, policy=lambda td: td.set("action", hold_action()), tensordict=td, auto_reset=False)
    x, y, z = out["next", "observation", "env_state"][-1, :3].tolist()
    hx, hy = BELT.chute_inner
    assert BELT.end_x < x < BELT.end_x + 0.004 + 2 * hx and abs(y - BELT.y) < hy  # inside the chute
    assert z < 0.03  # at its bottom, 7 cm under the chute's rim


def test_pixels_render_the_scene():
    env = make_env("conveyor_handover", obs="pixels", image_size=(24, 32), cameras=("top",), seed=0)
    image = env.reset()["observation", "image", "top"]
    assert image.shape == (3, 24, 32) and image.float().std() > 0


# -- stage rules on hand-built states ---------------------------------------------------------------
def stage_at(env, part_xyz, box_xy, pairs, box_z=BOX.rest_z):
    data = env.physics.data
    data.qpos[:16] = START_ARM_POSE
    data.qpos[env._bound.object_qpos_adr] = np.r_[part_xyz, IDENTITY, box_xy, box_z, IDENTITY]
    env.physics.forward()
    return env.task.stage(env._bound, FakeContacts(env._bound, pairs), env.physics)


def test_stages():
    env = make_env("conveyor_handover")
    on_belt = [0.1, BELT.y, BELT.surface_z + PART_HALF]
    air = [0.05, 0.5, 0.2]
    start_box, there = [-0.1, 0.4], RECEIVE_XY.tolist()
    grasp = [("red_cube", RLF), ("red_cube", RRF)]
    box_down = [("blue_box_floor", "table"), ("blue_box_handle", "table")]
    in_box = [there[0] + 0.01, there[1], BOX.rest_z + BOX.floor_top + PART_HALF]
    roller = [("red_cube", BELT.roller_names[20])]
    cases = [
        (on_belt, start_box, roller + box_down, 0),
        (on_belt, start_box, roller + grasp + box_down, 1),  # grasped on the conveyor
        (on_belt, start_box, [("red_cube", "conveyor_frame")] + grasp + box_down, 1),
        (air, start_box, grasp[:1] + box_down, 0),  # one finger: not a grasp
        (air, start_box, grasp + box_down, 2),  # picked, the box not moved yet
        ([0.05, 0.5, PART_HALF], start_box, grasp + [("red_cube", "table")] + box_down, 1),  # on the table
        (air, there, grasp + box_down, 3),  # picked, box placed
        (air, there, grasp + box_down + [("blue_box_handle", LF)], 2),  # the left arm still holds it
        (air, there, grasp, 2),  # box not on the table
        (air, [there[0] + 0.04, there[1]], grasp + box_down, 2),  # box 4 cm off the receiving spot
        (in_box, there, [("red_cube", "blue_box_floor")] + box_down, 4),
        (in_box, start_box, [("red_cube", "blue_box_floor")] + box_down, 0),  # pose says: not in the box
        ([start_box[0] + 0.01, start_box[1], in_box[2]], start_box, [("red_cube", "blue_box_floor")] + box_down, 4),
        (in_box, there, [("red_cube", "blue_box_floor"), ("red_cube", RRF)] + box_down, 0),  # not released
        (in_box, there, [("red_cube", "blue_box_floor")] + grasp + box_down, 3),  # held in the box
        (in_box, there, [("red_cube", "blue_box_floor")], 0),  # box not on the table
        ([there[0] + 0.07, there[1], PART_HALF], there, [("red_cube", "table")] + box_down, 0),  # beside it
        ([BELT.end_x + 0.03, BELT.y, PART_HALF], there, [("red_cube", "chute_wall_+x"), ("red_cube", "table")], 0),
    ]
    for part, box_xy, pairs, expected in cases:
        assert stage_at(env, part, box_xy, pairs) == expected, (part, box_xy, pairs)


# -- the scripted expert ----------------------------------------------------------------------------
def test_expert_catches_the_part_and_places_it():
    for seed in (1, 7):
        episode, success = run_expert("conveyor_handover", seed)
        stage = episode["next", "stage"][:, 0]
        assert success, (seed, stage.max())
        assert episode.batch_size == (TASK.max_steps,) and int(stage[-1]) == 4
        poses = episode["observation", "env_state"][0].double().numpy()
        # the gripper closes 10 steps after the part's computed arrival: the first grasp comes then
        close = int(np.ceil(TASK.arrival_step(poses))) + 10
        first_grasp = int(torch.nonzero(stage >= 1)[0])
        assert close <= first_grasp <= close + 20


def test_part_in_the_chute_cannot_be_grasped():
    from sril_trl.envs.aloha import INIT_MOCAP_LEFT, INIT_MOCAP_RIGHT
    from sril_trl.envs.tasks.base import ContactSet, Waypoint, axis_angle_quat, interpolate_waypoints

    env = AlohaEnv("conveyor_handover", control="ee", terminate_on_success=False)
    centre = np.array([BELT.end_x + 0.004 + BELT.chute_inner[0], BELT.y, PART_HALF])
    td = env.reset(TensorDict({"object_poses": torch.as_tensor(state(centre, [-0.1, 0.4]))}, []))
    down = axis_angle_quat([0, 1, 0], -90)  # pointing straight down: the best chance to reach in
    target = centre + [0, 0, 0.02]
    right = [Waypoint(0, INIT_MOCAP_RIGHT[:3], INIT_MOCAP_RIGHT[3:], 0), Waypoint(30, [0.25, 0.55, 0.3], down, 1),
             Waypoint(60, target + [0, 0, 0.12], down, 1), Waypoint(100, target, down, 1),
             Waypoint(130, target, down, 0), Waypoint(160, target + [0, 0, 0.1], down, 0)]
    left = [Waypoint(0, INIT_MOCAP_LEFT[:3], INIT_MOCAP_LEFT[3:], 0),
            Waypoint(160, INIT_MOCAP_LEFT[:3], INIT_MOCAP_LEFT[3:], 0)]
    actions = np.concatenate([interpolate_waypoints(left, 160), interpolate_waypoints(right, 160)], axis=1)
    bound = env._bound
    part, walls = bound.geoms("red_cube"), bound.geoms(*BELT.chute_names)
    fingers = np.concatenate(bound.fingers("right"))
    on_walls = on_part = 0
    for action in actions:
        td["action"] = torch.as_tensor(action, dtype=torch.float32)
        td = env.step(td)["next"]
        contacts = ContactSet(env.physics)
        on_walls += contacts.touching(fingers, walls)
        on_part += contacts.touching(fingers, part)
    assert on_walls > 10 and on_part == 0  # the fingers come down on the chute's rim, never to the part
    assert td["observation", "env_state"][2].item() == pytest.approx(PART_HALF, abs=0.002)  # still at the bottom
