"""Scripted experts, recorded datasets, resume and the ACT HDF5 layout."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from sril_trl import keys
from sril_trl.data import (
    export_act_hdf5,
    import_act_hdf5,
    load_demos,
    load_episodes,
    load_meta,
    record_demos,
    save_demos,
)
from sril_trl.data.synthetic import synthetic_dataset
from sril_trl.envs import run_expert
from sril_trl.versions import software_versions


@pytest.mark.parametrize("task,seed", [("transfer_cube", 0), ("transfer_cube", 11), ("bimanual_insertion", 0)])
def test_expert_replay_succeeds(task, seed):
    episode, success = run_expert(task, seed)
    assert success
    stage = episode["next", "stage"][:, 0]
    assert int(stage.max()) == 4
    # the episode is a TED rollout: next obs of step t is the root obs of step t+1
    assert torch.equal(episode["next", "observation", "qpos"][:-1], episode["observation", "qpos"][1:])
    # action_qvel is the backward finite difference of the targets, from the start pose
    a = episode["action"].double().numpy()
    start = episode["observation", "qpos"][0].double().numpy()
    expected = np.diff(np.concatenate([start[None], a]), axis=0) / keys.DT
    assert np.allclose(episode["action_qvel"].numpy(), expected, atol=1e-3)
    # last_action of step t is the action of step t-1
    assert torch.equal(episode["observation", "last_action"][1:], episode["action"][:-1])


def test_pixel_expert_records_images():
    episode, success = run_expert("transfer_cube", 0, obs="pixels", image_size=(24, 32))
    assert success
    assert episode["observation", "image", "top"].shape == (400, 3, 24, 32)


def test_record_reopen_and_resume(tmp_path):
    out = tmp_path / "cube"
    meta = record_demos("transfer_cube", 2, out, seed=5, progress=False)
    assert meta["episodes"] == 2 and meta["seeds"] == [5, 6] and meta["expert_success_rate"] == 1.0
    assert meta["software"] == software_versions()  # which simulator recorded them
    rb = load_demos(out, batch_size=8)
    data = rb[:]
    assert len(rb) == 800 and data["episode"].unique().tolist() == [0, 1]
    assert torch.equal(data["episode"][:400], torch.zeros(400, dtype=torch.long))
    assert rb.sample()["action"].shape == (8, 14)
    assert load_meta(out)["task"] == "transfer_cube"
    with pytest.raises(FileExistsError):
        record_demos("transfer_cube", 2, out, seed=5, progress=False)

    # an interrupted run: one episode in the partial folder; resuming records only the rest
    out2 = tmp_path / "cube2"
    with pytest.raises(RuntimeError, match="only 1/3"):
        record_demos("transfer_cube", 3, out2, seed=5, max_attempts=1, progress=False)
    assert not out2.exists()  # nothing half-written is visible as a dataset
    progress = json.loads((tmp_path / "cube2.partial" / "progress.json").read_text())
    assert progress["kept_seeds"] == [5]
    meta2 = record_demos("transfer_cube", 2, out2, seed=5, progress=False)
    assert meta2["seeds"] == [5, 6] and meta2["attempts"] == 2
    assert torch.equal(load_episodes(out2)["action"], data["action"])  # same seeds, same demos
    assert not (tmp_path / "cube2.partial").exists()


def test_resume_refuses_another_configuration(tmp_path):
    out = tmp_path / "cube"
    with pytest.raises(RuntimeError):
        record_demos("transfer_cube", 2, out, seed=0, max_attempts=1, progress=False)
    with pytest.raises(ValueError, match="another configuration"):
        record_demos("transfer_cube", 2, out, seed=1, progress=False)


def test_unfinished_dataset_is_not_loaded(tmp_path):
    path = tmp_path / "d"
    save_demos(synthetic_dataset([5]), path, {})
    meta = json.loads((path / "meta.json").read_text())
    meta["complete"] = False
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not a complete"):
        load_demos(path)
    with pytest.raises(FileNotFoundError, match="not a sril_trl demo dataset"):
        load_demos(tmp_path / "missing")


def test_act_hdf5_round_trip_is_exact(tmp_path):
    data, ok = run_expert("transfer_cube", 0, obs="pixels", image_size=(12, 16))
    assert ok
    data = torch.cat([data, data.clone().set("episode", torch.ones(400, dtype=torch.long))], 0)
    paths = export_act_hdf5(data, tmp_path)
    assert [p.name for p in paths] == ["episode_0.hdf5", "episode_1.hdf5"]
    import h5py

    with h5py.File(paths[0]) as f:  # ACT's own layout
        assert f.attrs["sim"]
        assert f["observations/qpos"].shape == (400, 14)
        assert f["observations/images/top"].shape == (400, 12, 16, 3)
        assert f["action"].shape == (400, 14)
    back = import_act_hdf5(tmp_path)
    assert set(back.keys(True, True)) == set(data.keys(True, True))
    assert (back == data).all()


def test_import_of_a_file_written_by_act(tmp_path):
    import h5py

    with h5py.File(tmp_path / "episode_3.hdf5", "w") as f:
        f.attrs["sim"] = True
        f["observations/qpos"] = np.arange(5 * 14, dtype=np.float32).reshape(5, 14)
        f["observations/qvel"] = np.zeros((5, 14), np.float32)
        f["observations/images/top"] = np.zeros((5, 4, 6, 3), np.uint8)
        f["action"] = np.ones((5, 14), np.float32)
    td = import_act_hdf5(tmp_path)
    assert td.shape == (5,) and td["episode"].tolist() == [3] * 5
    assert td["observation", "image", "top"].shape == (5, 3, 4, 6)
    assert torch.equal(td["next", "observation", "qpos"][:-1], td["observation", "qpos"][1:])
    assert td["next", "done"][:, 0].tolist() == [False] * 4 + [True]


def test_resimulated_spam_demos_observe_the_compressed_motion():
    from sril_trl.data.resimulate import resimulate_demos
    from sril_trl.transforms import SPAMDownsample

    demo, _ = run_expert("transfer_cube", 0)
    fast = SPAMDownsample(mode="episode", fm=5.0).downsample(demo)
    broken = fast.clone().set("episode", torch.ones(fast.shape[0], dtype=torch.long))
    broken["action"][:, 7:] = broken["action"][0, 7:]  # the right arm never moves: no grasp
    data, report = resimulate_demos(torch.cat([fast, broken], 0), "transfer_cube")
    assert report == {"kept": 1, "failed_episodes": [1], "episodes": 2}
    assert torch.equal(data["action"], fast["action"]) and data["episode"].unique().tolist() == [0]
    # same targets, but the joints now lag the faster motion: the observations differ from the recording
    lag_sim = (data["action"] - data["observation", "qpos"]).abs().mean()
    lag_rec = (fast["action"] - fast["observation", "qpos"]).abs().mean()
    assert lag_sim > lag_rec
    assert torch.equal(data["next", "observation", "qpos"][:-1], data["observation", "qpos"][1:])
    with pytest.raises(ValueError, match=r"^none of the 1 downsampled episodes of transfer_cube succeeds when "
                                         r"replayed on 'stock' servos: nothing to train on$"):
        resimulate_demos(broken, "transfer_cube")
