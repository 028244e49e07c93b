"""GripperPhaseDownsample (a short stride around grasps and releases) against hand-computed windows."""
import json

import numpy as np
import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from sril_trl.data import load_meta, save_demos
from sril_trl.data.accelerate import downsample_dataset, make_accelerator
from sril_trl.data.synthetic import synthetic_episode
from sril_trl.transforms import GripperPhaseDownsample, StrideDownsample
from sril_trl.transforms.gripper_phase import contact_runs


def ramp(points, length):
    """A gripper target through ``(step, value)`` points, linear in between and held after the last."""
    steps, values = zip(*points)
    return np.interp(np.arange(length), steps, values)


def stack_like_episode(episode=0, seed=0):
    """Both grippers open from the start pose (steps 1-90), close together (131-160); the right one
    releases at 281-300, the left at 391-410: the stack expert's schedule (500 steps)."""
    ep = synthetic_episode(500, episode=episode, seed=seed)
    action = ep["action"].clone()
    action[:, 6] = torch.as_tensor(ramp([(0, 0), (90, 1), (130, 1), (160, 0), (390, 0), (410, 1)], 500))
    action[:, 13] = torch.as_tensor(ramp([(0, 0), (90, 1), (130, 1), (160, 0), (280, 0), (300, 1)], 500))
    ep["action"] = action
    return ep


def test_grasps_and_releases_of_the_stack_schedule():
    ep = stack_like_episode()
    assert contact_runs(ep["action"][:, 6].numpy()) == [(131, 161, "grasp"), (391, 411, "release")]
    assert contact_runs(ep["action"][:, 13].numpy()) == [(131, 161, "grasp"), (281, 301, "release")]
    precise = GripperPhaseDownsample(lead=40).labels(ep).numpy()
    # the grasp and its 40 steps before (91-160), each release and its 40 before (241-300, 351-410)
    expected = np.zeros(500, bool)
    expected[91:161] = expected[241:301] = expected[351:411] = True
    assert (precise == expected).all() and precise.sum() == 190


def test_kept_indices_walk_the_two_strides():
    ep = stack_like_episode()
    kept = GripperPhaseDownsample(2, 5).indices(ep).numpy()
    gaps = np.diff(kept)
    labels = GripperPhaseDownsample(2, 5).labels(ep).numpy()
    assert kept[0] == 0 and kept[-1] == 499
    assert (gaps[labels[kept[:-1]]][:-1] == 2).all()  # from a precise step: 2 ahead
    assert set(gaps[~labels[kept[:-1]]][:-1].tolist()) == {5}  # from a casual one: 5
    # by hand: 0..90 step 5 (19 kept), 95..159 step 2 (33), 161..236 step 5 (16), 241..299 step 2 (30),
    # 301..346 step 5 (10), 351..409 step 2 (30), 411..496 step 5 (18), and the last step: 157, fewer than
    # stride3's 168
    assert kept[:21].tolist() == [*range(0, 95, 5), 95, 97] and kept[51:53].tolist() == [159, 161]
    assert len(kept) == 157 and len(StrideDownsample(3).indices(ep)) == 168


def test_jitter_and_the_first_opening_are_not_contacts():
    g = np.ones(60)
    g[10] = 0.98  # a one-step flicker
    g[20:22] = [0.97, 0.99]  # two steps of jitter
    assert contact_runs(g, threshold=1e-3, min_motion=3) == []
    g = ramp([(0, 0), (10, 1), (30, 1), (40, 0.2), (50, 0.9)], 60)
    assert contact_runs(g) == [(31, 41, "grasp"), (41, 51, "release")]
    # reversed: it closes first (a grasp), opens at once (a release), and closes again at the end
    assert contact_runs(g[::-1].copy()) == [(10, 20, "grasp"), (20, 30, "release"), (50, 60, "grasp")]


def test_by_name_params_replay_buffer_and_dataset(tmp_path):
    accel = make_accelerator("gripper2-5")
    assert repr(accel) == "GripperPhaseDownsample(precise_speed=2, casual_speed=5, lead=40)"
    assert accel.name == "gripper2-5" and make_accelerator("gripper1-4l25").name == "gripper1-4l25"
    assert make_accelerator("gripper1-4l25").lead == 25
    params = json.loads(json.dumps(accel.params()))
    assert params == {"method": "gripper_phase", "fd": 50.0, "precise_speed": 2, "casual_speed": 5, "lead": 40,
                      "threshold": 1e-3, "min_motion": 3}
    data = torch.cat([stack_like_episode(0), stack_like_episode(1, seed=1)], 0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), transform=accel)
    rb.extend(data)
    one = accel.indices(stack_like_episode()).tolist()
    assert rb[:]["step_orig"].tolist() == one + one
    save_demos(data, tmp_path / "raw", {"task": "transfer_cube"})
    summary = downsample_dataset(tmp_path / "raw", tmp_path / "fast", accel)
    record = load_meta(tmp_path / "fast")["downsample"]
    assert record["params"]["method"] == "gripper_phase" and summary["kept"] == record["kept"] == 2 * 157


@pytest.mark.parametrize("kwargs, message", [
    ({"precise_speed": 0}, "precise_speed must be an integer >= 1, got 0"),
    ({"casual_speed": 2.5}, "casual_speed must be an integer >= 1, got 2.5"),
    ({"lead": -1}, "lead must be an integer >= 0, got -1"),
    ({"min_motion": True}, "min_motion must be an integer >= 1, got True"),
    ({"threshold": 0.0}, "threshold must be positive, got 0.0"),
])
def test_bad_parameters(kwargs, message):
    with pytest.raises(ValueError) as err:
        GripperPhaseDownsample(**kwargs)
    assert str(err.value) == message


def test_bad_names_and_single_arm_targets():
    for name in ("gripper0-4", "gripper2", "gripper2-5l", "gripper2-5q25"):
        with pytest.raises(ValueError, match=rf"^unknown demo acceleration '{name}'; expected 'spam', 'spamP'"):
            make_accelerator(name)
    ep = synthetic_episode(20)
    ep["action"] = torch.zeros(20, 7)
    with pytest.raises(ValueError, match=r"^GripperPhaseDownsample needs bimanual joint targets with grippers at "
                                         r"\[6, 13\], got shape \[20, 7\]$"):
        GripperPhaseDownsample().labels(ep)
