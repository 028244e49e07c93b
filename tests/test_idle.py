"""IdleRemoval (pause removal) and ChainDownsample (idle+strideN) against hand-computed kept steps."""
import numpy as np
import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from sril_trl.data import load_meta, save_demos
from sril_trl.data.accelerate import downsample_dataset, make_accelerator
from sril_trl.data.synthetic import synthetic_dataset, synthetic_episode
from sril_trl.transforms import ChainDownsample, IdleRemoval, StrideDownsample
from sril_trl.transforms.idle import still_steps

ARM = [j for j in range(14) if j not in (6, 13)]


def paused_episode(length=30, episode=0):
    """Two pauses (steps 5..11 hold step 4's targets, 20..22 hold 19's), a short still run (26..27 hold 25's),
    and the arm still at 14..17 while the left gripper closes."""
    ep = synthetic_episode(length, episode=episode)
    a = ep["action"]
    a[5:12] = a[4]
    a[20:23] = a[19]
    a[26:28] = a[25]
    a[14:18, ARM] = a[13, ARM]
    a[14:18, 6] = a[13, 6] - 0.01 * torch.arange(1, 5)
    return ep


def test_kept_indices_hand_computed():
    ep = paused_episode()
    # still runs: 5..11 (7 steps: keep 5), 20..22 (3: keep 20), 26..27 (2 < min_steps: kept whole)
    expected = list(range(0, 6)) + list(range(12, 21)) + list(range(23, 30))
    assert IdleRemoval(min_steps=3).indices(ep).tolist() == expected
    # min_steps 4: the 3-step run stays too
    assert IdleRemoval(min_steps=4).indices(ep).tolist() == list(range(0, 6)) + list(range(12, 30))


def test_gripper_motion_is_not_a_pause():
    ep = paused_episode()
    kept = IdleRemoval(min_steps=3).indices(ep).tolist()
    assert all(t in kept for t in range(13, 18))  # the arm holds, the gripper closes
    # a gripper threshold above the gripper's per-step change (0.01) makes it a pause
    kept = IdleRemoval(min_steps=3, gripper_threshold=0.02).indices(ep).tolist()
    assert [t for t in range(13, 18) if t not in kept] == [15, 16, 17]


def test_first_and_last_steps_always_kept():
    ep = synthetic_episode(12)
    ep["action"][:] = ep["action"][0]  # nothing moves at all
    assert IdleRemoval(min_steps=2).indices(ep).tolist() == [0, 1, 11]


def test_chain_with_stride_and_replay_buffer():
    ep = paused_episode()
    idle = IdleRemoval(min_steps=3).indices(ep).numpy()
    chain = make_accelerator("idle+stride3", idle={"min_steps": 3})
    assert isinstance(chain, ChainDownsample) and chain.method == "idle+stride3"
    expected = idle[list(range(0, len(idle), 3)) + ([len(idle) - 1] if (len(idle) - 1) % 3 else [])]
    assert chain.indices(ep).tolist() == expected.tolist() == [0, 3, 12, 15, 18, 23, 26, 29]
    data = torch.cat([paused_episode(episode=0), paused_episode(episode=1)], 0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), transform=chain.fit(data))
    rb.extend(data)
    assert rb[:]["step_orig"].tolist() == expected.tolist() * 2
    assert chain.summary(data)["kept"] == 16
    assert chain.params()["stages"] == [IdleRemoval(min_steps=3).params(), StrideDownsample(3).params()]


def test_downsample_dataset_records_both_stages(tmp_path):
    data = torch.cat([paused_episode(episode=0), paused_episode(episode=1)], 0)
    save_demos(data, tmp_path / "raw", {"task": "transfer_cube"})
    summary = downsample_dataset(tmp_path / "raw", tmp_path / "fast", make_accelerator("idle+stride2"))
    record = load_meta(tmp_path / "fast")["downsample"]
    assert record["params"]["method"] == "idle+stride2"
    assert [s["method"] for s in record["params"]["stages"]] == ["idle", "stride"]
    assert record["kept"] == summary["kept"] < 60


@pytest.mark.parametrize("kwargs, message", [
    ({"threshold": 0}, "threshold must be a positive number, got 0"),
    ({"threshold": float("nan")}, "threshold must be a positive number, got nan"),
    ({"gripper_threshold": -1.0}, "gripper_threshold must be a positive number, got -1.0"),
    ({"min_steps": 2.5}, "min_steps must be an integer >= 1, got 2.5"),
    ({"min_steps": True}, "min_steps must be an integer >= 1, got True"),
])
def test_bad_parameters(kwargs, message):
    with pytest.raises(ValueError) as err:
        IdleRemoval(**kwargs)
    assert str(err.value) == message


def test_bad_compositions():
    with pytest.raises(ValueError, match=r"^unknown demo acceleration 'idle\+'; expected 'spam'"):
        make_accelerator("idle+")
    with pytest.raises(ValueError, match=r"^unknown demo acceleration 'stride0'"):
        make_accelerator("idle+stride0")
    with pytest.raises(ValueError) as err:
        ChainDownsample(IdleRemoval())
    assert str(err.value) == "ChainDownsample needs at least 2 stages, got 1"
    with pytest.raises(ValueError) as err:
        ChainDownsample(IdleRemoval(), StrideDownsample(2, fd=25.0))
    assert str(err.value) == "ChainDownsample stages must share one control frequency fd, got [25.0, 50.0]"


def test_expert_demo_has_no_pauses():
    from sril_trl.envs import run_expert

    demo, ok = run_expert("transfer_cube", seed=0)
    assert ok
    idle = IdleRemoval()
    kept = idle.indices(demo).numpy()
    still = still_steps(demo["action"], idle.threshold, idle.gripper_threshold)
    dropped = np.setdiff1d(np.arange(demo.shape[0]), kept)
    assert still[dropped].all()  # only genuinely still steps go
    assert len(kept) == demo.shape[0]  # and the scripted expert never stands still


def test_still_steps_shape_error():
    with pytest.raises(ValueError, match=r"expected joint targets \[T, 14\], got shape \[3, 7\]"):
        still_steps(np.zeros((3, 7)), 1e-5, 1e-5)


def test_synthetic_flat_data_without_pauses():
    data = synthetic_dataset([10, 7])
    assert IdleRemoval().summary(data)["kept"] == 17
