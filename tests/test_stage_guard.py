"""The rest guard of the stage rules (issue 28, item 11): no stage before every object has rested on its
support, so a finger on a cube still falling from its spawn height is no transfer; ACT's published
rules stay available (``published_stages=True``)."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from sril_trl.envs import TASKS, make_env
from sril_trl.envs.aloha import START_ARM_POSE, AlohaEnv, gripper_normalize
from sril_trl.envs.experts import ee_trajectory
from sril_trl.envs.tasks.base import ContactSet
from task_helpers import FakeContacts, hold_action

LEFT = "vx300s_left/10_left_gripper_finger"
#: the red cube lying on the two left fingers of the start pose, 30 cm over the table (never rested)
ON_LEFT_FINGERS = [-0.2, 0.5, 0.347, 1, 0, 0, 0]


def onto_left_fingers(env):
    """Put the red cube on the left fingers where they are now (hand-built state, no step)."""
    finger_z = env.physics.data.geom_xpos[env._bound.geoms(LEFT)[0], 2]
    env.physics.data.qpos[env._bound.object_qpos_adr] = [-0.2, 0.5, finger_z + 0.0395, 1, 0, 0, 0]
    env.physics.forward()


def hold_grippers():
    """Both arms hold the start pose, grippers as they start (the fingers do not move)."""
    g = float(gripper_normalize(START_ARM_POSE[6]))
    return torch.tensor(np.r_[START_ARM_POSE[:6], g, START_ARM_POSE[8:14], g], dtype=torch.float32)


def reset_at(env, poses):
    return env.reset(TensorDict({"object_poses": torch.tensor(poses, dtype=torch.float32)}, []))


def test_published_rule_takes_a_touch_in_the_air_for_a_transfer_the_guard_does_not():
    policy = lambda td: td.set("action", hold_grippers())  # noqa: E731
    published = AlohaEnv("transfer_cube", published_stages=True)
    td = reset_at(published, ON_LEFT_FINGERS)
    assert int(td["stage"]) == 4 and bool(td["success"])  # ACT: left finger touches, cube off the table
    out = published.rollout(10, policy=policy, tensordict=td, auto_reset=False)
    assert out.shape == (1,) and bool(out["next", "success"][0]) and bool(out["next", "terminated"][0])

    guarded = make_env("transfer_cube")  # the default
    td = reset_at(guarded, ON_LEFT_FINGERS)
    assert int(td["stage"]) == 0 and not bool(td["success"])
    out = guarded.rollout(10, policy=policy, tensordict=td, auto_reset=False)
    assert out.shape == (10,)
    assert (out["next", "stage"] == 0).all() and not out["next", "success"].any()
    assert not out["next", "done"].any()
    assert guarded._bound.armed.tolist() == [False]


def test_published_stages_env_has_the_same_specs():
    env = AlohaEnv("transfer_cube", published_stages=True, seed=0)
    check_env_specs(env, seed=0)
    assert env.published_stages and not make_env("transfer_cube").published_stages


def test_guard_on_hand_built_contacts_while_the_cube_falls_then_after_it_landed():
    env = make_env("transfer_cube", seed=0)
    env.reset()  # the cube spawns 3 cm over the table
    bound, task = env._bound, env.task
    assert bound.armed.tolist() == [False]
    left = FakeContacts(bound, [("red_box", LEFT)])
    right = FakeContacts(bound, [("red_box", "vx300s_right/10_right_gripper_finger")])
    for contacts, act in ((left, 4), (right, 2), (left, 4)):  # steps 0-2, the cube still in the air
        assert task.episode_stage(bound, contacts, env.physics) == 0
        assert task.episode_stage(bound, contacts, env.physics, published=True) == act  # transfer / lift
    assert task.episode_stage(bound, FakeContacts(bound, [("red_box", "table")]), env.physics) == 0  # lands
    assert bound.armed.tolist() == [True]
    assert task.episode_stage(bound, right, env.physics) == 2  # now a lift is a lift
    assert task.episode_stage(bound, left, env.physics) == 4
    assert task.episode_stage(bound, left, env.physics, strict=True) == 4  # kwargs reach the task's rule


def test_a_cube_lifted_after_it_landed_counts_and_each_reset_starts_over():
    env = make_env("transfer_cube", seed=0)
    td = env.reset()
    hold = lambda td: td.set("action", hold_grippers())  # noqa: E731
    out = env.rollout(8, policy=hold, tensordict=td, auto_reset=False)
    assert (out["next", "stage"] == 0).all() and env._bound.armed.tolist() == [True]  # landed by step 8
    onto_left_fingers(env)  # the cube now up on the left fingers
    assert env._stage() == 4  # after a rest, ACT's rule as published
    env.reset()
    assert env._bound.armed.tolist() == [False]
    onto_left_fingers(env)
    assert env._stage() == 0


def test_partial_reset_of_a_batched_env_restarts_only_that_env_guard():
    env = SerialEnv(2, functools.partial(make_env, "transfer_cube"))
    try:
        env.set_seed(0)
        td = env.reset()
        env.rollout(8, policy=lambda td: td.set("action", hold_action().expand(2, 14)), tensordict=td,
                    auto_reset=False)
        bounds = [sub._bound for sub in env._envs]
        assert [b.armed.tolist() for b in bounds] == [[True], [True]]
        env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, [2]))
        assert [b.armed.tolist() for b in bounds] == [[False], [True]]
    finally:
        env.close()


@pytest.mark.parametrize(
    "task, armed",
    [
        ("transfer_cube", [False]),  # ACT's cube spawns 3 cm over the table
        ("bimanual_insertion", [False, False]),  # ACT's peg and socket too
        ("bimanual_extraction", [True, True]),  # the peg inserted in the socket, the socket on the table
        ("bimanual_stack", [True, True]),
        ("transfer_restore", [True, True]),
        ("bimanual_restore", [True, True]),
        ("conveyor_handover", [True, True]),  # the part on the rollers, the box on the table
    ],
)
def test_objects_that_start_on_their_support_are_armed_from_step_0(task, armed):
    env = make_env(task)
    hold = lambda td: td.set("action", hold_action())  # noqa: E731
    for seed in (0, 1):
        env.set_seed(seed)
        td = env.reset()
        assert env._bound.armed.tolist() == armed, seed
        env.rollout(6, policy=hold, tensordict=td, auto_reset=False)
        assert env._bound.armed.all(), seed  # the falling ones have landed by step 6


@pytest.mark.parametrize("task", ["transfer_cube", "bimanual_insertion"])
def test_scripted_episode_has_the_published_stages_step_for_step(task):
    """The two tasks whose objects fall at the start: the guard changes no stage of the expert's episode
    (the other tasks are armed from step 0, where the guard is the published rule by construction)."""
    env = AlohaEnv(task, control="ee", seed=3, terminate_on_success=False)
    td = env.reset()
    actions = torch.as_tensor(ee_trajectory(task, td["observation", "env_state"].double().numpy(), env.max_steps),
                              dtype=torch.float32)
    guarded, published = [], []
    for action in actions:
        td = env.step(td.set("action", action))["next"]
        guarded.append(int(td["stage"]))
        published.append(TASKS[task].stage(env._bound, ContactSet(env.physics), env.physics))
    assert guarded == published
    assert max(guarded) == 4 and min(i for i, s in enumerate(guarded) if s) > 100  # a real episode
