"""LeRobot's reading rules, as read from its source (lerobot 0.4.4, ``src/lerobot/datasets/``), checked on every
export the LeRobot tests make; plus the layout details of issue 28 (scalars, quantiles, per-episode stats,
tasks index, the object state in ``--plain`` exports, older exports still importing).

:func:`check_lerobot_rules` encodes what ``LeRobotDataset(repo_id, root=...)`` and its tools need of a folder;
the fixture :func:`lerobot_rules_on_every_export` runs it on each folder ``export_lerobot`` writes (before the
rename, so a failure names the rule). ``benchmarks/lerobot_client_check.py`` opens exports with the real
``LeRobotDataset`` where ``lerobot`` is installed.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from sril_trl import keys
from sril_trl.data import export_lerobot, import_lerobot, load_episodes, read_lerobot, save_demos, verify_dataset
from sril_trl.data.synthetic import synthetic_dataset

# ------------------------------------------------------------------------------------------ the rules
#: utils.py DEFAULT_FEATURES: LeRobot's own per-frame columns
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
#: utils.py create_empty_dataset_info: the keys of meta/info.json
INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features"}
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DEFAULT_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
#: compute_stats.py get_feature_stats + DEFAULT_QUANTILES [0.01, 0.10, 0.50, 0.90, 0.99] (keys f"q{int(q*100):02d}")
STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
#: video_utils.py get_video_info: the keys of a video feature's "info"
VIDEO_INFO_KEYS = {"video.height", "video.width", "video.codec", "video.pix_fmt", "video.is_depth_map", "video.fps",
                   "video.channels", "has_audio"}
#: lerobot_dataset.py save_episode / _save_episode_data / _save_episode_metadata: columns of meta/episodes
EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                   "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index")
VIDEO_EPISODE_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
TOLERANCE_S = 1e-4  # LeRobotDataset(tolerance_s=1e-4): timestamps vs frames and video times


def _arrow_type(dtype: str, shape: list[int]) -> pa.DataType:
    """utils.py get_hf_features_from_features: shape (1,) -> datasets.Value (a scalar column), (n,) ->
    datasets.Sequence(length=n) (a fixed-size list); a parquet column of another type fails the cast
    ("Couldn't cast array of type fixed_size_list<element: int64>[1] to int64")."""
    scalar = pa.from_numpy_dtype(np.dtype(dtype))
    if shape == [1]:
        return scalar
    assert len(shape) == 1, f"only 1-D features are written, got {shape}"
    return pa.list_(scalar, shape[0])


def _stat_shape(feature: dict, stat: str) -> tuple:
    """compute_stats.py: count (1,); images/videos (3, 1, 1) (_validate_stat_value); else the feature's shape
    (keepdims for 1-D data gives (1,) for a scalar)."""
    if stat == "count":
        return (1,)
    if feature["dtype"] in ("video", "image"):
        return (3, 1, 1)
    return tuple(feature["shape"])


def _check_stats(stats: dict, feature: dict, where: str) -> None:
    assert set(stats) == STAT_KEYS, f"{where}: stats keys {sorted(stats)}, LeRobot writes {sorted(STAT_KEYS)}"
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in stats.items()}
    for k, v in arrays.items():
        assert v.shape == _stat_shape(feature, k), f"{where}/{k}: shape {v.shape}, expected {_stat_shape(feature, k)}"
        assert np.isfinite(v).all(), f"{where}/{k}: not finite"
    order = [arrays[k] for k in ("min", "q01", "q10", "q50", "q90", "q99", "max")]
    for lo, hi, name in zip(order, order[1:], ("q01", "q10", "q50", "q90", "q99", "max")):
        assert (lo <= hi + 1e-9).all(), f"{where}: {name} below the quantile before it"
    assert ((arrays["min"] - 1e-9 <= arrays["mean"]) & (arrays["mean"] <= arrays["max"] + 1e-9)).all(), where
    assert (arrays["std"] >= 0).all(), where
    if feature["dtype"] == "video":
        assert ((arrays["min"] >= 0) & (arrays["max"] <= 1)).all(), f"{where}: image stats are in [0, 1]"


def check_lerobot_rules(root: Path) -> None:
    """Assert that the folder ``root`` is what LeRobot 0.4.x reads (each rule names its source)."""
    root = Path(root)
    # utils.py load_info / check_version_compatibility / create_empty_dataset_info
    info = json.loads((root / "meta/info.json").read_text())
    assert set(info) == INFO_KEYS, f"info.json keys {sorted(set(info) ^ INFO_KEYS)} differ from LeRobot's"
    assert info["codebase_version"] == "v3.0"
    assert isinstance(info["fps"], int) and info["fps"] > 0, info["fps"]
    assert info["data_path"] == DEFAULT_DATA_PATH
    features = info["features"]
    videos = [k for k, f in features.items() if f["dtype"] == "video"]
    assert info["video_path"] == (DEFAULT_VIDEO_PATH if videos else None)
    assert info["splits"] == {"train": f"0:{info['total_episodes']}"}
    # features: DEFAULT_FEATURES, _validate_feature_names, get_hf_features_from_features, dataset_to_policy_features
    for name, default in DEFAULT_FEATURES.items():
        assert features.get(name) == default, f"{name}: {features.get(name)}, LeRobot's is {default}"
    for name, f in features.items():
        assert "/" not in name, f"feature names must not contain '/': {name}"
        assert set(f) >= {"dtype", "shape", "names"}, f"{name}: {sorted(f)}"
        assert isinstance(f["shape"], list) and all(isinstance(d, int) and d > 0 for d in f["shape"]), name
        if f["dtype"] == "video":
            assert len(f["shape"]) == 3 and f["shape"][2] == 3, f"{name}: video shape {f['shape']} is (h, w, c)"
            assert f["names"] == ["height", "width", "channels"], f"{name}: {f['names']}"
            assert set(f["info"]) == VIDEO_INFO_KEYS, f"{name}: video info {sorted(f['info'])}"
            assert [f["info"]["video.height"], f["info"]["video.width"]] == f["shape"][:2], name
        else:
            np.dtype(f["dtype"])  # is_valid_numpy_dtype_string
            assert f["names"] is None or (isinstance(f["names"], list) and len(f["names"]) == f["shape"][0]), \
                f"{name}: names must be a list of shape[0] names (or null), got {f['names']!r}"
    # data parquet: the columns are exactly the non-video features, of the arrow type datasets casts them to
    data_files = sorted((root / "data").glob("*/*.parquet"))  # utils.py load_nested_dataset
    assert data_files, "no data/*/*.parquet"
    frames = pa.concat_tables([pq.read_table(f) for f in data_files])
    columns = {k for k, f in features.items() if f["dtype"] != "video"}
    assert set(frames.column_names) == columns, f"data columns {sorted(set(frames.column_names) ^ columns)} differ " \
        "from the non-video features"
    for name in columns:
        want = _arrow_type(features[name]["dtype"], features[name]["shape"])
        got = frames.schema.field(name).type
        assert got == want, f"{name}: parquet type {got}, LeRobot casts the feature to {want}"
    n = frames.num_rows
    assert n == info["total_frames"]
    index = frames.column("index").to_numpy()
    assert np.array_equal(index, np.arange(n)), "index must be 0..total_frames-1 in order"
    # meta/episodes (lerobot_dataset.py save_episode): locations, spans, per-episode stats
    episode_files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    episodes = pa.concat_tables([pq.read_table(f) for f in episode_files])
    assert episodes.num_rows == info["total_episodes"]
    names = episodes.column_names
    for col in EPISODE_COLUMNS + tuple(f"videos/{v}/{c}" for v in videos for c in VIDEO_EPISODE_COLUMNS):
        assert col in names, f"meta/episodes lacks {col}"
    assert episodes.schema.field("tasks").type in (pa.list_(pa.string()), pa.list_(pa.large_string()))
    for feature in features:  # flatten_dict({"stats": episode_stats}): stats/<feature>/<stat>
        for stat in STAT_KEYS:
            assert f"stats/{feature}/{stat}" in names, f"meta/episodes lacks stats/{feature}/{stat}"
    ep_col, fi_col, ts_col = (frames.column(c).to_numpy() for c in ("episode_index", "frame_index", "timestamp"))
    task_index = frames.column("task_index").to_numpy()
    for row in episodes.to_pylist():
        e, start, stop = row["episode_index"], row["dataset_from_index"], row["dataset_to_index"]
        assert stop - start == row["length"] > 0, f"episode {e}: span {start}..{stop}, length {row['length']}"
        assert (root / DEFAULT_DATA_PATH.format(chunk_index=row["data/chunk_index"],
                                                file_index=row["data/file_index"])).is_file(), e
        assert (ep_col[start:stop] == e).all(), f"episode {e}'s rows are not {start}..{stop}"
        assert np.array_equal(fi_col[start:stop], np.arange(row["length"])), f"episode {e}: frame_index"
        assert np.allclose(ts_col[start:stop], fi_col[start:stop] / info["fps"], atol=TOLERANCE_S), \
            f"episode {e}: timestamps"
        for feature, f in features.items():
            _check_stats({s: row[f"stats/{feature}/{s}"] for s in STAT_KEYS}, f, f"episode {e} stats/{feature}")
            assert row[f"stats/{feature}/count"] == [row["length"]], f"episode {e} stats/{feature}/count"
        for v in videos:
            span = row[f"videos/{v}/to_timestamp"] - row[f"videos/{v}/from_timestamp"]
            assert abs(span - row["length"] / info["fps"]) < TOLERANCE_S, f"episode {e} {v}: video span {span}"
    assert sorted(episodes.column("episode_index").to_pylist()) == list(range(info["total_episodes"]))
    # meta/stats.json (utils.py load_stats / cast_stats_to_numpy, compute_stats.py aggregate_stats)
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(features), f"stats.json features {sorted(set(stats) ^ set(features))}"
    for feature, f in features.items():
        _check_stats(stats[feature], f, f"stats.json {feature}")
        assert stats[feature]["count"] == [n], f"stats.json {feature}/count"
    # meta/tasks.parquet (utils.py load_tasks = pd.read_parquet, indexed by the task text;
    # LeRobotDataset.__getitem__: item["task"] = tasks.iloc[task_index].name)
    tasks = pq.read_table(root / "meta/tasks.parquet")
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    (index_column,) = pandas_meta["index_columns"]
    assert set(tasks.column_names) == {"task_index", index_column}, tasks.column_names
    texts = dict(zip(tasks.column("task_index").to_pylist(), tasks.column(index_column).to_pylist()))
    assert sorted(texts) == list(range(info["total_tasks"])) and set(task_index.tolist()) <= set(texts)
    assert {t for ts in episodes.column("tasks").to_pylist() for t in ts} == set(texts.values())
    # videos (video_path.format(video_key=..., chunk_index=..., file_index=...)): present and holding the frames
    for v in videos:
        files = {(r[f"videos/{v}/chunk_index"], r[f"videos/{v}/file_index"]) for r in episodes.to_pylist()}
        for chunk, file in files:
            path = root / DEFAULT_VIDEO_PATH.format(video_key=v, chunk_index=chunk, file_index=file)
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                count = sum(1 for _ in container.decode(stream))
                assert (stream.height, stream.width) == tuple(features[v]["shape"][:2]), path
            last = max(r[f"videos/{v}/to_timestamp"] for r in episodes.to_pylist()
                       if (r[f"videos/{v}/chunk_index"], r[f"videos/{v}/file_index"]) == (chunk, file))
            assert count >= round(last * info["fps"]), f"{path}: {count} frames, {last} s needed"


@pytest.fixture(autouse=True)
def lerobot_rules_on_every_export(monkeypatch):
    """Every folder ``export_lerobot`` writes in a test is checked against :func:`check_lerobot_rules`."""
    from sril_trl.data.lerobot import export as export_module

    original = export_module._export
    checked = []

    def checked_export(data, root, **kwargs):
        info = original(data, root, **kwargs)
        check_lerobot_rules(root)
        checked.append(root)
        return info

    monkeypatch.setattr(export_module, "_export", checked_export)
    return checked


# ------------------------------------------------------------------------------------------ the tests
H, W = 24, 32


def pixel_data(lengths=(8, 9)):
    data = synthetic_dataset(list(lengths), cameras=("top",), image_size=(H, W), seed=1)
    return data


def test_export_layout_matches_lerobot(tmp_path, lerobot_rules_on_every_export):
    data = pixel_data()
    info = export_lerobot(data, tmp_path / "lr", task="transfer_cube")
    assert len(lerobot_rules_on_every_export) == 1  # the rules ran on it
    frames = pq.read_table(tmp_path / "lr/data/chunk-000/file-000.parquet")
    for column in ("next.reward", "next.stage", "next.done", "next.success", "done", "timestamp"):
        assert info["features"][column]["shape"] == [1]
        assert not pa.types.is_fixed_size_list(frames.schema.field(column).type), column
    assert frames.schema.field("next.stage").type == pa.int64() and frames.schema.field("next.done").type == pa.bool_()
    assert info["features"]["observation.state"]["names"][:2] == ["left_waist", "left_shoulder"]
    assert info["features"]["observation.environment_state"]["names"] is None
    # quantiles: exact (numpy's linear rule), globally and per episode; images per channel in [0, 1]
    stats = json.loads((tmp_path / "lr/meta/stats.json").read_text())
    action = data["action"].double().numpy()
    for key, q in (("q01", 0.01), ("q10", 0.10), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)):
        assert np.allclose(stats["action"][key], np.quantile(action, q, axis=0), rtol=0, atol=1e-12)
    assert stats["next.stage"]["min"] == [0] and stats["next.stage"]["max"] == [4]
    assert stats["next.done"]["max"] == [True] and stats["next.done"]["count"] == [17]
    pixels = data["observation", "image", "top"].permute(1, 0, 2, 3).reshape(3, -1).double().numpy() / 255
    assert np.allclose(np.asarray(stats["observation.images.top"]["q90"]).reshape(3), np.quantile(pixels, 0.9, axis=1))
    assert np.allclose(np.asarray(stats["observation.images.top"]["std"]).reshape(3), pixels.std(1))
    episodes = pq.read_table(tmp_path / "lr/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert np.allclose(episodes[1]["stats/action/q50"], np.quantile(action[8:], 0.5, axis=0), rtol=0, atol=1e-12)
    assert episodes[1]["stats/observation.images.top/count"] == [9] and episodes[0]["stats/index/max"] == [7]
    # tasks.parquet as pandas writes LeRobot's (the text is the unnamed index)
    tasks = pq.read_table(tmp_path / "lr/meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "__index_level_0__"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert tasks.column("__index_level_0__").to_pylist() == [
        "Pick up the cube with the right arm and transfer it to the left arm."]
    # and the round trip stays exact
    import_lerobot(tmp_path / "lr", tmp_path / "demos")
    back = load_episodes(tmp_path / "demos")
    image = ("observation", "image")
    assert (back.exclude(image) == data.exclude(image, ("next", "observation", "image"))).all()


def test_plain_export_keeps_the_object_state(tmp_path):
    data = synthetic_dataset([6, 7])
    info = export_lerobot(data, tmp_path / "lr", task="transfer_cube", extras=False)
    assert sorted(info["features"]) == ["action", "episode_index", "frame_index", "index",
                                        "observation.environment_state", "observation.state", "task_index", "timestamp"]
    frames = pq.read_table(tmp_path / "lr/data/chunk-000/file-000.parquet")
    got = np.stack(frames.column("observation.environment_state").to_numpy(zero_copy_only=False))
    assert np.array_equal(got, data[keys.ENV_STATE].numpy())
    back, meta = read_lerobot(tmp_path / "lr")  # the task: its LeRobot instruction text
    assert meta["task"] == "transfer_cube" and "env_state" not in meta["missing"]
    assert torch.equal(back[keys.ENV_STATE], data[keys.ENV_STATE])
    assert torch.equal(back["next", "observation", "env_state"][:5], data[keys.ENV_STATE][1:6])


def test_rules_catch_lists_of_one(tmp_path):
    """The rule LeRobot broke on: a shape-[1] feature written as a one-element list."""
    export_lerobot(synthetic_dataset([6, 7]), tmp_path / "lr", task="transfer_cube")
    path = tmp_path / "lr/data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    i = table.column_names.index("next.stage")
    old = pa.FixedSizeListArray.from_arrays(table.column(i).combine_chunks(), 1)
    pq.write_table(table.set_column(i, "next.stage", old), path)
    with pytest.raises(AssertionError, match=r"next.stage: parquet type fixed_size_list<element: int64>\[1\], LeRobot "
                       r"casts the feature to int64"):
        check_lerobot_rules(tmp_path / "lr")


def _to_old_layout(root: Path) -> None:
    """Rewrite an export as an older sril export wrote it: one-element lists, names as dicts, no quantiles or
    per-episode stats, ``task`` as a tasks.parquet column."""
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    info = json.loads((root / "meta/info.json").read_text())
    standard = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    for i, name in enumerate(table.column_names):
        if info["features"][name]["shape"] == [1] and name not in standard:
            table = table.set_column(i, name, pa.FixedSizeListArray.from_arrays(table.column(i).combine_chunks(), 1))
        if isinstance(info["features"][name]["names"], list):
            info["features"][name]["names"] = {"motors": info["features"][name]["names"]}
    pq.write_table(table, path)
    (root / "meta/info.json").write_text(json.dumps(info))
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    episodes = pq.read_table(path)
    pq.write_table(episodes.select([c for c in episodes.column_names if not c.startswith("stats/")]), path)
    pq.write_table(pa.table({"task": ["Pick up the cube with the right arm and transfer it to the left arm."],
                             "task_index": [0]}), root / "meta/tasks.parquet")


def test_older_sril_export_still_imports(tmp_path):
    data = synthetic_dataset([6, 7])
    export_lerobot(data, tmp_path / "lr", task="transfer_cube")
    _to_old_layout(tmp_path / "lr")
    back, meta = read_lerobot(tmp_path / "lr")
    assert meta["task"] == "transfer_cube" and meta["derived"] == []
    assert set(back.keys(True, True)) == set(data.keys(True, True)) and (back == data).all()


def test_imports_verify(tmp_path, capsys):
    """Fresh checksums on every import: default, --plain and --resample imports pass ``sril verify``."""
    from sril_trl.cli import main

    save_demos(synthetic_dataset([6, 7]), tmp_path / "src", {"task": "transfer_cube"})  # with its checksums
    export_lerobot(tmp_path / "src", tmp_path / "lr")
    export_lerobot(tmp_path / "src", tmp_path / "plain", extras=False)
    import_lerobot(tmp_path / "lr", tmp_path / "d")
    import_lerobot(tmp_path / "plain", tmp_path / "p", task="transfer_cube")
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    info["fps"] = 25  # a 25 Hz set (its timestamps say so too)
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info))
    path = tmp_path / "lr/data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    i = table.column_names.index("timestamp")
    table = table.set_column(i, "timestamp", pa.array(table.column("frame_index").to_numpy().astype(np.float32) / 25))
    pq.write_table(table, path)
    meta = import_lerobot(tmp_path / "lr", tmp_path / "r", resample=True)
    assert meta["lerobot"]["resampled"] and meta["episode_lengths"] == [11, 13]
    for name in ("d", "p", "r"):
        assert verify_dataset(tmp_path / name)["checksums"] == "ok", name
        assert set(json.loads((tmp_path / name / "meta.json").read_text())["checksums"]["files"]) == {
            p.relative_to(tmp_path / name / "storage").as_posix()
            for p in (tmp_path / name / "storage").rglob("*") if p.is_file()}
    assert main(["verify", str(tmp_path / "d"), str(tmp_path / "p"), str(tmp_path / "r")]) == 0
    assert capsys.readouterr().out.count("checksums ok") == 3


def test_task_override_refused(tmp_path, capsys):
    from sril_trl.cli import main

    data = synthetic_dataset([6, 7], env_state_dim=14)
    export_lerobot(data, tmp_path / "lr", task="bimanual_insertion")
    message = (f"{tmp_path / 'lr'} records the task bimanual_insertion, not bimanual_stack; pass force_task=True "
               "(--force-task) to import it as bimanual_stack anyway")
    with pytest.raises(ValueError) as err:
        import_lerobot(tmp_path / "lr", tmp_path / "d", task="bimanual_stack")
    assert str(err.value) == message
    assert not (tmp_path / "d").exists()
    assert main(["import-lerobot", str(tmp_path / "lr"), "--task", "bimanual_stack", "--out", str(tmp_path / "d")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"sril import-lerobot: {message}"]
    assert main(["import-lerobot", str(tmp_path / "lr"), "--task", "bimanual_stack", "--force-task",
                 "--out", str(tmp_path / "d")]) == 0
    meta = json.loads((tmp_path / "d/meta.json").read_text())
    assert meta["task"] == "bimanual_stack" and meta["lerobot"]["recorded_task"] == "bimanual_insertion"
    import_lerobot(tmp_path / "lr", tmp_path / "same", task="bimanual_insertion")  # agreeing: fine
    export_lerobot(data, tmp_path / "plain14", task="bimanual_stack", extras=False)
    assert read_lerobot(tmp_path / "plain14")[1]["task"] == "bimanual_stack"  # its name as the task text
    # a plain export records the task by its instruction text; the object state must fit the task
    export_lerobot(synthetic_dataset([6, 7]), tmp_path / "plain", task="transfer_cube", extras=False)
    with pytest.raises(ValueError, match=r"records the task transfer_cube, not bimanual_insertion; pass force_task"):
        read_lerobot(tmp_path / "plain", task="bimanual_insertion")
    with pytest.raises(ValueError, match=r"'observation.environment_state' has shape \[7\]; the object state of "
                       r"bimanual_insertion is \[14\] \(is the dataset of another task\?\)$"):
        read_lerobot(tmp_path / "plain", task="bimanual_insertion", force_task=True)


@pytest.mark.parametrize("fps", [0, -50, float("nan"), float("inf"), "fast", None])
def test_bad_fps_refused(tmp_path, fps):
    export_lerobot(synthetic_dataset([6, 7]), tmp_path / "lr", task="transfer_cube", extras=False)
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    info["fps"] = fps
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info))
    shown = json.dumps(fps)
    for resample in (False, True):
        with pytest.raises(ValueError) as err:
            import_lerobot(tmp_path / "lr", tmp_path / "d", resample=resample)
        assert str(err.value) == (f"{tmp_path / 'lr/meta/info.json'}: fps must be a positive, finite number of frames "
                                  f"per second, got {shown}")
    assert not (tmp_path / "d").exists()


def test_timestamps_must_agree_with_fps(tmp_path, capsys):
    from sril_trl.cli import main

    export_lerobot(synthetic_dataset([6, 7]), tmp_path / "lr", task="transfer_cube", extras=False)
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    info["fps"] = 30  # declared 30 Hz, timestamps 50 Hz apart
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info))
    message = (f"{tmp_path / 'lr'}: episode 0's timestamps are 0.02 s apart (50 Hz) but meta/info.json declares fps "
               "30 (0.0333333 s); they must agree (fix the fps or the timestamps)")
    with pytest.raises(ValueError) as err:
        read_lerobot(tmp_path / "lr", resample=True)
    assert str(err.value) == message
    assert main(["import-lerobot", str(tmp_path / "lr"), "--resample", "--out", str(tmp_path / "d")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"sril import-lerobot: {message}"]
    # frames out of order in time
    info["fps"] = 50
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info))
    path = tmp_path / "lr/data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    ts = table.column("timestamp").to_numpy().copy()
    ts[3] = ts[2]
    pq.write_table(table.set_column(table.column_names.index("timestamp"), "timestamp", pa.array(ts)), path)
    with pytest.raises(ValueError, match=r"lr: episode 0's timestamps do not increase \(frame 3: 0.04 s then 0.04 "
                       r"s\)$"):
        read_lerobot(tmp_path / "lr")
    assert math.isclose(ts[2], 0.04, rel_tol=1e-6)
