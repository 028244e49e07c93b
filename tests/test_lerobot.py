"""LeRobotDataset import/export (sril_trl.data.lerobot): round trips, hand-written v3.0/v2.1 folders, fps."""
from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from sril_trl import keys
from sril_trl.data import export_lerobot, import_lerobot, load_episodes, load_meta, read_lerobot
from sril_trl.data.synthetic import synthetic_dataset
from test_lerobot_layout import lerobot_rules_on_every_export  # noqa: F401  (autouse: LeRobot's rules on every export)

H, W = 24, 32


def smooth_images(n: int, h: int = H, w: int = W) -> torch.Tensor:
    """Smooth frames [n, 3, h, w] that change from step to step (so a misaligned frame shows)."""
    yy, xx = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    t = torch.arange(n).float()[:, None, None, None]
    c = torch.arange(3).float()[None, :, None, None]
    x = 128 + 90 * torch.sin(xx / 9 + yy / 13 + t * 0.35 + c * 0.4)
    return x.clamp(0, 255).to(torch.uint8)


def pixel_dataset(lengths=(8, 9)):
    data = synthetic_dataset(list(lengths), cameras=("top",), image_size=(H, W))
    data["observation", "image", "top"] = smooth_images(data.shape[0])
    return data


def test_round_trip_synthetic(tmp_path):
    data = pixel_dataset()
    info = export_lerobot(data, tmp_path / "lr", task="transfer_cube")
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50 and info["total_frames"] == 17
    assert info["features"]["observation.images.top"]["dtype"] == "video"
    assert info["features"]["observation.state"]["names"][0] == "left_waist"
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet", "videos/observation.images.top/chunk-000/file-000.mp4"):
        assert (tmp_path / "lr" / rel).is_file(), rel
    frames = pq.read_table(tmp_path / "lr/data/chunk-000/file-000.parquet")
    for column in ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert column in frames.column_names
    episodes = pq.read_table(tmp_path / "lr/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(0, 8), (8, 17)]
    assert episodes[1]["videos/observation.images.top/from_timestamp"] == pytest.approx(8 / 50)

    meta = import_lerobot(tmp_path / "lr", tmp_path / "demos")
    assert meta["source"] == "lerobot" and meta["derived"] == [] and meta["fps"] == 50
    assert meta["task"] == "transfer_cube" and meta["cameras"] == ["top"]
    back = load_episodes(tmp_path / "demos")
    ref = data.exclude(("next", "observation", "image"))  # images are stored for the root observation only
    assert set(back.keys(True, True)) == set(ref.keys(True, True))
    image = ("observation", "image")
    assert (back.exclude(image) == ref.exclude(image)).all()  # every non-image value exactly
    got, want = back[image + ("top",)].float(), data[image + ("top",)].float()
    mae = (got - want).abs().mean()
    assert mae < 8, mae
    assert (got[1:] - want[:-1]).abs().mean() > 2 * mae  # frames are not shifted by one


def test_torchrl_reader_parses_export(tmp_path):
    from torchrl.data.datasets.lerobot import _LeRobotSnapshot

    export_lerobot(pixel_dataset(), tmp_path / "lr", task="transfer_cube")
    snap = _LeRobotSnapshot.__new__(_LeRobotSnapshot)  # its __init__ downloads: set what it would read
    snap.root = tmp_path / "lr"
    snap.info = json.loads((snap.root / "meta/info.json").read_text())
    snap.major_version, snap.fps = 3, float(snap.info["fps"])
    snap.episodes, snap.tasks = snap._load_episodes(), snap._load_tasks()
    assert snap.tasks == {0: "Pick up the cube with the right arm and transfer it to the left arm."}
    paths, counts = snap.video_segments("observation.images.top")
    assert counts == [17] and paths[0].endswith("videos/observation.images.top/chunk-000/file-000.mp4")


def _write_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("h264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        stream.options = {"crf": "15"}
        for i, frame in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, fps)
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_minimal(root: Path, *, fps=50, lengths=(5, 6), version="v3.0", camera=True, state=True):
    """A minimal LeRobot ALOHA-style folder written by hand (what lerobot's writer produces, trimmed)."""
    rng = np.random.default_rng(0)
    n = sum(lengths)
    ep = np.repeat(np.arange(len(lengths)), lengths)
    frame = np.concatenate([np.arange(k) for k in lengths])
    t = np.arange(n, dtype=np.float32)
    qpos = (np.sin(t[:, None] * 0.1 + np.arange(14)) + 0.01 * rng.standard_normal((n, 14))).astype(np.float32)
    action = (qpos + 0.05).astype(np.float32)
    columns = {
        "action": pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), 14),
        "episode_index": pa.array(ep), "frame_index": pa.array(frame),
        "timestamp": pa.array((frame / fps).astype(np.float32)), "next.done": pa.array(frame == np.repeat(
            np.asarray(lengths) - 1, lengths)), "index": pa.array(np.arange(n)), "task_index": pa.array(np.zeros(n, np.int64)),
    }
    if state:
        columns["observation.state"] = pa.array(list(qpos), type=pa.list_(pa.float32()))  # variable-size lists too
    features = {
        "action": {"dtype": "float32", "shape": [14], "names": {"motors": ["m"] * 14}},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if state:
        features["observation.state"] = {"dtype": "float32", "shape": [14], "names": {"motors": ["m"] * 14}}
    images = smooth_images(n).permute(0, 2, 3, 1).numpy()  # HWC
    if camera:
        features["observation.images.top"] = {"dtype": "video", "shape": [H, W, 3],
                                              "names": ["height", "width", "channel"]}
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    info = {"codebase_version": version, "robot_type": "aloha", "fps": fps, "total_episodes": len(lengths),
            "total_frames": n, "chunks_size": 1000, "features": features}
    if version == "v3.0":
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        (root / "data/chunk-000").mkdir(parents=True)
        pq.write_table(pa.table(columns), root / "data/chunk-000/file-000.parquet")
        rows = {"episode_index": list(range(len(lengths))), "length": list(lengths),
                "dataset_from_index": starts.tolist(), "dataset_to_index": (starts + lengths).tolist()}
        if camera:
            rows.update({"videos/observation.images.top/chunk_index": [0] * len(lengths),
                         "videos/observation.images.top/file_index": [0] * len(lengths),
                         "videos/observation.images.top/from_timestamp": (starts / fps).tolist(),
                         "videos/observation.images.top/to_timestamp": ((starts + lengths) / fps).tolist()})
            _write_mp4(root / "videos/observation.images.top/chunk-000/file-000.mp4", images, fps)
        (root / "meta/episodes/chunk-000").mkdir(parents=True)
        pq.write_table(pa.table(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    else:  # v2.1: one parquet and one mp4 per episode, meta/episodes.jsonl
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        table = pa.table(columns)
        (root / "data/chunk-000").mkdir(parents=True)
        lines = []
        for e, (s, k) in enumerate(zip(starts, lengths)):
            pq.write_table(table.slice(int(s), int(k)), root / f"data/chunk-000/episode_{e:06d}.parquet")
            if camera:
                _write_mp4(root / f"videos/chunk-000/observation.images.top/episode_{e:06d}.mp4", images[s:s + k], fps)
            lines.append(json.dumps({"episode_index": e, "tasks": ["Transfer the cube"], "length": int(k)}))
        (root / "meta").mkdir(exist_ok=True)
        (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta").mkdir(exist_ok=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    return qpos, action, smooth_images(n)


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_import_hand_written(tmp_path, version):
    qpos, action, images = write_minimal(tmp_path / "lr", version=version)
    meta = import_lerobot(tmp_path / "lr", tmp_path / "demos", task="transfer_cube")
    assert meta["derived"] == ["action_qvel", "eeft", "env_state", "last_action", "qvel"]
    assert meta["missing"] == ["eeft", "env_state"] and meta["source"] == "lerobot" and meta["fps"] == 50
    assert meta["episode_lengths"] == [5, 6] and meta["obs"] == "pixels" and meta["image_size"] == [H, W]
    assert load_meta(tmp_path / "demos")["lerobot"]["codebase_version"] == version
    data = load_episodes(tmp_path / "demos")
    assert torch.equal(data[keys.QPOS], torch.from_numpy(qpos)) and torch.equal(data["action"], torch.from_numpy(action))
    ep0 = data[:5]
    q, a = ep0[keys.QPOS], ep0["action"]
    assert torch.allclose(ep0[keys.QVEL][1:], (q[1:] - q[:-1]) * 50, atol=1e-4) and not ep0[keys.QVEL][0].any()
    assert torch.equal(ep0[keys.LAST_ACTION][0], q[0]) and torch.equal(ep0[keys.LAST_ACTION][1:], a[:-1])
    assert torch.allclose(ep0[keys.ACTION_QVEL], (a - ep0[keys.LAST_ACTION]) / keys.DT)
    assert not data[keys.EEFT].any() and data[keys.ENV_STATE].shape == (11, 7) and not data[keys.ENV_STATE].any()
    assert data["episode"].tolist() == [0] * 5 + [1] * 6 and data["step"].tolist() == list(range(5)) + list(range(6))
    assert data["next", "done"].reshape(-1).nonzero().reshape(-1).tolist() == [4, 10]
    assert torch.equal(data["next", "observation", "qpos"][:4], q[1:])  # next = the following step
    assert (data["observation", "image", "top"].float() - images.float()).abs().mean() < 8


def test_export_plain_then_import_derives(tmp_path):
    data = synthetic_dataset([10, 12])
    export_lerobot(data, tmp_path / "lr", task="transfer_cube", extras=False)
    assert not (tmp_path / "lr/meta/sril_trl.json").exists()
    back, meta = read_lerobot(tmp_path / "lr", task="transfer_cube")
    assert meta["derived"] == ["action_qvel", "eeft", "last_action", "qvel"] and meta["missing"] == ["eeft"]
    assert torch.equal(back[keys.QPOS], data[keys.QPOS]) and torch.equal(back["action"], data["action"])
    assert torch.equal(back[keys.ENV_STATE], data[keys.ENV_STATE])  # the object poses: a standard LeRobot feature
    # the synthetic qpos reaches the target a step later: derived qvel / action_qvel are the true ones
    assert torch.allclose(back[keys.QVEL], data[keys.QVEL], atol=1e-4)
    assert torch.allclose(back[keys.ACTION_QVEL], data[keys.ACTION_QVEL], atol=1e-4)


def test_fps_mismatch_refused_then_resampled(tmp_path):
    qpos, action, images = write_minimal(tmp_path / "lr", fps=20, lengths=(5, 6))
    with pytest.raises(ValueError, match=r"is recorded at 20 Hz but sril_trl runs at 50 Hz .*pass resample=True "
                       r"\(--resample\) to resample it to 50 Hz"):
        import_lerobot(tmp_path / "lr", tmp_path / "demos", task="transfer_cube")
    assert not (tmp_path / "demos").exists()
    data, meta = read_lerobot(tmp_path / "lr", task="transfer_cube", resample=True)
    assert data.shape[0] == 11 + 13 and meta["lerobot"]["resampled"] and meta["lerobot"]["fps"] == 20
    assert data["step"][:11].tolist() == list(range(11)) and meta["fps"] == 50
    ep0 = data[:11]
    t_src, t_new = np.arange(5) / 20, np.arange(11) / 50
    want_q = np.stack([np.interp(t_new, t_src, qpos[:5, j]) for j in range(14)], 1)
    assert np.allclose(ep0[keys.QPOS].numpy(), want_q, atol=1e-5)
    assert np.allclose(ep0["action"].numpy(), want_q + 0.05, atol=1e-5)
    assert torch.allclose(ep0[keys.QVEL][1:], torch.diff(ep0[keys.QPOS], dim=0) * 50, atol=1e-3)
    nearest = np.abs(t_new[:, None] - t_src[None]).argmin(1)  # images: the nearest source frame (no ties here)
    assert nearest.tolist() == [0, 0, 1, 1, 2, 2, 2, 3, 3, 4, 4]
    got = ep0["observation", "image", "top"].float()
    assert (got - images[:5][nearest].float()).abs().mean() < 8
    assert (got - images[:5][np.minimum(nearest + 1, 4)].float()).abs().mean() > 8


def test_errors(tmp_path):
    with pytest.raises(ValueError, match=r"^'lerobot/aloha_sim_transfer_cube_human' is not a local folder; sril_trl "
                       r"never downloads: clone the dataset and pass its path$"):
        import_lerobot("lerobot/aloha_sim_transfer_cube_human", tmp_path / "demos", task="transfer_cube")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty is not a LeRobot dataset \(no meta/info.json\)$"):
        import_lerobot(tmp_path / "empty", tmp_path / "demos", task="transfer_cube")
    write_minimal(tmp_path / "nostate", state=False, camera=False)
    with pytest.raises(KeyError, match=r"nostate lacks the feature 'observation.state' \(qpos, 14\); it has "):
        import_lerobot(tmp_path / "nostate", tmp_path / "demos", task="transfer_cube")
    write_minimal(tmp_path / "lr", camera=False)
    with pytest.raises(ValueError, match=r"does not say which sril task it holds; pass task= \(--task\)"):
        import_lerobot(tmp_path / "lr", tmp_path / "demos")
    assert not (tmp_path / "demos").exists()


def test_cli(tmp_path, capsys):
    from sril_trl.cli import main

    write_minimal(tmp_path / "lr", camera=False)
    assert main(["import-lerobot", str(tmp_path / "lr"), "--task", "transfer_cube", "--out", str(tmp_path / "d")]) == 0
    assert "11 steps of transfer_cube" in capsys.readouterr().out
    assert main(["export-lerobot", str(tmp_path / "d"), "--out", str(tmp_path / "lr2")]) == 0
    assert main(["import-lerobot", str(tmp_path / "lr2"), "--out", str(tmp_path / "d2")]) == 0  # task recorded
    assert (load_episodes(tmp_path / "d2") == load_episodes(tmp_path / "d")).all()
    assert main(["import-lerobot", "a/b", "--task", "transfer_cube", "--out", str(tmp_path / "d3")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sril import-lerobot: 'a/b' is not a local folder")
