"""The ViperX envs: specs, seeding, stages, rendering switch, faults and input errors."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from sril_trl import keys
from sril_trl.envs import TASKS, make_env
from sril_trl.envs.aloha import START_ARM_POSE
from sril_trl.envs.tasks.base import interpolate_waypoints, Waypoint

ACT_TASKS = ["transfer_cube", "bimanual_insertion"]
SMALL = (24, 32)


def hold_action():
    return torch.tensor(np.r_[START_ARM_POSE[:6], 1.0, START_ARM_POSE[8:14], 1.0], dtype=torch.float32)


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_specs(task, obs):
    env = make_env(task, obs=obs, image_size=SMALL, cameras=("top", "angle"), seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["observation", "env_state"].shape == (TASKS[task].env_state_dim,)
    if obs == "pixels":
        assert td["observation", "image", "top"].shape == (3, *SMALL)
        assert td["observation", "image", "top"].dtype == torch.uint8
        assert td["observation", "image", "angle"].float().std() > 0  # a real picture, not blank
    else:
        assert "image" not in td["observation"].keys()


def test_parallel_env_batches_two_seeded_envs():
    # spawn, not fork: a forked worker inherits the renderers earlier tests made and aborts collecting them
    env = ParallelEnv(2, functools.partial(make_env, "transfer_cube"), mp_start_method="spawn")
    try:
        env.set_seed(3)
        td = env.reset()
        assert td["observation", "qpos"].shape == (2, 14)
        # two workers got different seeds, hence different cube poses
        assert not torch.equal(td["observation", "env_state"][0], td["observation", "env_state"][1])
        out = env.rollout(3)
        assert out.batch_size == (2, 3)
    finally:
        env.close()


def test_same_seed_same_poses_and_rollout():
    def run(seed):
        env = make_env("bimanual_insertion", seed=seed)
        td = env.reset()
        poses = td["observation", "env_state"].clone()
        torch.manual_seed(0)
        return poses, env.rollout(20, break_when_any_done=False)

    p1, r1 = run(7)
    p2, r2 = run(7)
    p3, _ = run(8)
    assert torch.equal(p1, p2) and not torch.equal(p1, p3)
    assert torch.equal(r1["next", "observation", "qpos"], r2["next", "observation", "qpos"])
    # ACT's ranges: peg x in [0.1, 0.2], y in [0.4, 0.6], resting at z = 0.05
    assert 0.1 <= p1[0] <= 0.2 and 0.4 <= p1[1] <= 0.6 and p1[2] == pytest.approx(0.05)
    assert -0.2 <= p1[7] <= -0.1


def test_env_reset_with_given_object_poses():
    env = make_env("transfer_cube")
    poses = torch.tensor([0.1, 0.45, 0.05, 1, 0, 0, 0.0])
    td = env.reset(TensorDict({"object_poses": poses}, []))
    assert torch.allclose(td["observation", "env_state"], poses)
    with pytest.raises(ValueError, match="'object_poses' must have shape \\[7\\]"):
        env.reset(TensorDict({"object_poses": torch.zeros(3)}, []))


class FakeContacts:
    """Contacts given by geom-name pairs, for checking stage rules without physics."""

    def __init__(self, bound, pairs):
        self._pairs = {frozenset((bound.geoms(a)[0], bound.geoms(b)[0])) for a, b in pairs}

    def touching(self, a, b):
        return any(frozenset((int(i), int(j))) in self._pairs for i in a for j in b)


LEFT = "vx300s_left/10_left_gripper_finger"
RIGHT = "vx300s_right/10_right_gripper_finger"


@pytest.mark.parametrize("right", [False, True])
@pytest.mark.parametrize("left", [False, True])
@pytest.mark.parametrize("table", [False, True])
def test_transfer_cube_stages_follow_act_rules(left, right, table):
    env = make_env("transfer_cube")
    bound = env._bound
    pairs = [("red_box", LEFT)] * left + [("red_box", RIGHT)] * right + [("red_box", "table")] * table
    # ACT's get_reward, written out
    expected = 0
    if right:
        expected = 1
    if right and not table:
        expected = 2
    if left:
        expected = 3
    if left and not table:
        expected = 4
    assert TASKS["transfer_cube"].stage(bound, FakeContacts(bound, pairs), env.physics) == expected


def test_insertion_stages_follow_act_rules():
    env = make_env("bimanual_insertion")
    bound, task = env._bound, TASKS["bimanual_insertion"]
    grasp = [("socket-1", LEFT), ("red_peg", RIGHT)]
    cases = [
        ([], 0),
        (grasp + [("red_peg", "table"), ("socket-2", "table")], 1),
        (grasp, 2),  # both lifted
        (grasp + [("red_peg", "socket-3")], 3),
        ([("red_peg", "socket-3"), ("red_peg", "table")], 0),  # touching socket, but peg on the table
        (grasp + [("red_peg", "pin")], 4),
    ]
    for pairs, expected in cases:
        assert task.stage(bound, FakeContacts(bound, pairs), env.physics) == expected, pairs


def test_cube_on_table_is_stage_zero_and_lifted_cube_without_gripper_too():
    env = make_env("transfer_cube", seed=0)
    td = env.reset()
    out = env.rollout(15, policy=lambda td: td.set("action", hold_action()))  # the cube settles
    assert (out["next", "stage"] == 0).all() and not out["next", "success"].any()
    # cube resting on the table: the physics reports the box-table contact
    from sril_trl.envs.tasks.base import ContactSet

    contacts = ContactSet(env.physics)
    assert contacts.touching(env._bound.geoms("red_box"), env._bound.geoms("table"))
    # cube lifted in the air without a gripper: no contact at all, stage 0
    env.physics.data.qpos[env._bound.object_qpos_adr[:3]] = [0.1, 0.5, 0.3]
    env.physics.forward()
    contacts = ContactSet(env.physics)
    assert not contacts.touching(env._bound.geoms("red_box"), env._bound.geoms("table"))
    assert env._stage() == 0


def test_skip_render_keeps_last_frame_and_reports_it():
    env = make_env("transfer_cube", obs="pixels", image_size=SMALL, seed=0)
    td = env.reset()
    assert bool(td["rendered"])
    first = td["observation", "image", "top"].clone()
    td["action"] = hold_action()
    td[keys.SKIP_RENDER] = torch.ones(1, dtype=torch.bool)
    out = env.step(td)["next"]
    assert not bool(out["rendered"])
    assert torch.equal(out["observation", "image", "top"], first)
    assert not bool(out[keys.SKIP_RENDER])  # the switch holds for one step only
    out["action"] = hold_action()
    out = env.step(out)["next"]
    assert bool(out["rendered"])


def test_state_mode_never_renders():
    env = make_env("transfer_cube", seed=0)
    out = env.rollout(3)
    assert not out["next", "rendered"].any()


def test_physics_fault_ends_the_episode_as_a_failure():
    env = make_env("transfer_cube", seed=0)
    td = env.reset()
    env.physics.data.qvel[:] = float("nan")
    td["action"] = hold_action()
    out = env.step(td)["next"]
    assert bool(out["fault"]) and bool(out["done"]) and bool(out["terminated"])
    assert not bool(out["success"])
    assert not bool(env.reset()["fault"])  # the next episode is clean


def test_truncation_at_max_steps():
    env = make_env("transfer_cube", seed=0, max_steps=5)
    out = env.rollout(50, policy=lambda td: td.set("action", hold_action()))
    assert out.shape == (5,)
    assert bool(out["next", "truncated"][-1]) and not out["next", "truncated"][:-1].any()


def test_clear_errors():
    with pytest.raises(ValueError, match="unknown task 'stack_cups'"):
        make_env("stack_cups")
    with pytest.raises(ValueError, match="obs must be"):
        make_env("transfer_cube", obs="rgbd")
    with pytest.raises(ValueError, match="unknown camera 'nope'"):
        make_env("transfer_cube", obs="pixels", cameras=("nope",), image_size=SMALL)
    env = make_env("transfer_cube", seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match=r"'action' must have shape \[14\], got \[7\]"):
        env.step(td.set("action", torch.zeros(7)))
    bad = hold_action()
    bad[3] = float("nan")
    with pytest.raises(ValueError, match="'action' has non-finite values"):
        env.step(td.set("action", bad))


def test_waypoint_interpolation_is_linear():
    wps = [Waypoint(0, [0, 0, 0], [1, 0, 0, 0], 0), Waypoint(10, [1, 2, 3], [0, 1, 0, 0], 1)]
    traj = interpolate_waypoints(wps, 11)
    assert np.allclose(traj[5], [0.5, 1, 1.5, 0.5, 0.5, 0, 0, 0.5])
    with pytest.raises(ValueError, match="must increase"):
        interpolate_waypoints([wps[1], wps[0]], 5)
