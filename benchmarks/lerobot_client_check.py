"""Open sril LeRobot exports with the real ``LeRobotDataset`` and compare every value with the sril data.

A check with LeRobot itself as the client (``lerobot`` is not a dependency of sril_trl). Three phases, which
may run in two interpreters:

``export --dir DIR`` (needs sril_trl): writes a tiny synthetic pixel dataset (2 episodes, 8 + 9 steps, a 24x32
``top`` camera with smooth frames; or ``--data`` a sril dataset folder) as ``DIR/default`` (``sril
export-lerobot``) and ``DIR/plain`` (``--plain``), and the sril values of every exported column, taken from
the sril data by key (not from the export), in ``DIR/expected.npz``.

``check --dir DIR`` (needs lerobot): opens both with ``LeRobotDataset(repo_id, root=...)`` (offline) and checks
every frame: each non-video feature equal to the sril value (exact as stored; LeRobot's ``__getitem__`` turns
float64 features into float32 tensors, so those are compared in float32), each camera frame within MAE 8/255 of
the sril frame and not shifted by one; an ``action`` chunk through ``delta_timestamps`` (as ACT trains);
``meta.stats`` and the per-episode ``stats/*`` columns with LeRobot's keys (``q01`` .. ``q99``) and shapes,
aggregated by LeRobot's own ``aggregate_stats``; ``observation.environment_state`` typed as the ENV feature
by ``dataset_to_policy_features``; the task text through ``meta.tasks``. Then the other way: LeRobot writes
the same frames (state, action, object state, reward, camera; ``LeRobotDataset.create`` / ``add_frame`` /
``save_episode``, h264) as ``DIR/lerobot_written``.

``import --dir DIR`` (needs sril_trl): ``read_lerobot`` reads ``DIR/lerobot_written`` back (the task from its
instruction text) and compares it with the sril data.

Without a phase it does all three: the export and the import here, the check in ``--client-python``
(default: this interpreter); for a venv made by ``../shared/tools/lerobot-client-venv.sh`` its ``ffmpeg/``
libraries and ``tvshim`` are put on ``LD_LIBRARY_PATH``/``PYTHONPATH``::

    bash ../shared/tools/lerobot-client-venv.sh /tmp/lrvenv
    .venv/bin/python benchmarks/lerobot_client_check.py --client-python /tmp/lrvenv/bin/python

Run with lerobot 0.4.4, torch 2.13.0+cpu, datasets 5.2.0, torchcodec 0.13.0+cpu, numpy 2.3.5, pyarrow 26.0.1
(the client venv; each run prints its versions), sril side torch 2.13.0, pyarrow 26.0.1, PyAV 18.1.1, on a
2-core x86_64 CPU. Result: both exports open; every stored value of all 17 synthetic frames equals the sril
data (default: 21 columns, plain: 8), camera MAE 2.63/255 (max 3.04), the LeRobot-written folder reads back
exact (camera MAE 5.49/255). With ``--data`` 2 scripted transfer_cube demos (800 frames, state only): the
same, 28 columns (its float64 ``object_poses`` come back from ``__getitem__`` as float32).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

H, W = 24, 32
STAT_KEYS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")


# ------------------------------------------------------------------------------------ export (sril side)
def smooth_images(n: int, h: int = H, w: int = W):
    import torch

    yy, xx = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    t = torch.arange(n).float()[:, None, None, None]
    c = torch.arange(3).float()[None, :, None, None]
    return (128 + 90 * torch.sin(xx / 9 + yy / 13 + t * 0.35 + c * 0.4)).clamp(0, 255).to(torch.uint8)


def export(out: Path, data_dir: Path | None) -> None:
    from sril_trl import keys
    from sril_trl.data import export_lerobot, load_episodes, load_meta
    from sril_trl.data.lerobot.layout import TASK_TEXT, _column_of, _leaves
    from sril_trl.data.synthetic import synthetic_dataset

    if data_dir is None:
        data = synthetic_dataset([8, 9], cameras=("top",), image_size=(H, W))
        data["observation", "image", "top"] = smooth_images(data.shape[0])
        task = "transfer_cube"
    else:
        data, task = load_episodes(data_dir)[:], load_meta(data_dir)["task"]
    out.mkdir(parents=True, exist_ok=True)
    for name, extras in (("default", True), ("plain", False)):
        export_lerobot(data, out / name, task=task, extras=extras, overwrite=True)
    n = data.shape[0]
    step = data["step"].numpy()
    expected = {"timestamp": (step / 50).astype(np.float32), "frame_index": step,
                "episode_index": data[keys.EPISODE].numpy(), "index": np.arange(n), "task_index": np.zeros(n, np.int64)}
    for key in _leaves(data):
        if key[0] == "next" and key[1] == keys.OBSERVATION_KEY:
            continue  # the following step's observation: not a column (its last value is in meta/sril_trl.json)
        if key in (("episode",), ("step",)):
            continue  # LeRobot's episode_index / frame_index
        expected[_column_of(key)] = data.get(key).numpy()
    np.savez(out / "expected.npz", **expected)
    (out / "task.json").write_text(json.dumps({"task": task, "text": TASK_TEXT.get(task, task)}))
    print(f"exported {n} frames of {task} to {out}/default and {out}/plain")


# ---------------------------------------------------------------------------------- check (LeRobot side)
def check(out: Path) -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # never download: the folders are local
    os.environ.setdefault("HF_DATASETS_CACHE", str(out / "hf_cache"))
    try:
        import tvshim  # noqa: F401  (lerobot-client-venv.sh: lets torchvision import beside CPU torch)
    except ImportError:
        pass
    import datasets
    import lerobot
    import pyarrow
    import torch
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import dataset_to_policy_features, load_nested_dataset, unflatten_dict

    try:
        import torchcodec
        backend, codec_version = "torchcodec", torchcodec.__version__
    except ImportError:
        backend, codec_version = "pyav", "-"
    print(f"lerobot {lerobot.__version__}, torch {torch.__version__}, datasets {datasets.__version__}, "
          f"pyarrow {pyarrow.__version__}, numpy {np.__version__}, video backend {backend} {codec_version}")
    expected = dict(np.load(out / "expected.npz"))
    failures = []

    def expect(ok, what):
        if not ok:
            failures.append(what)
            print("FAIL", what)

    for name in ("default", "plain"):
        root = out / name
        ds = LeRobotDataset(f"local/sril_{name}", root=root, video_backend=backend)
        feats = ds.meta.features
        videos = ds.meta.video_keys
        columns = [c for c, f in feats.items() if f["dtype"] != "video"]
        expect(len(ds) == len(expected["index"]), f"{name}: {len(ds)} frames, {len(expected['index'])} expected")
        unknown = [c for c in columns if c not in expected]
        expect(not unknown, f"{name}: columns without a sril value: {unknown}")
        exact, mae = 0, []
        raw = ds.hf_dataset.with_format(None)  # the stored values, before LeRobot's torch conversion
        for i in range(len(ds)):
            item, stored = ds[i], raw[i]
            for c in columns:
                if c not in expected:
                    continue
                got = item[c].numpy()
                want = expected[c][i].reshape(got.shape)
                # hf_transform_to_torch is torch.tensor(python floats): float64 features come back as float32
                shown = want.astype(np.float32) if want.dtype == np.float64 else want
                if got.dtype != shown.dtype or not np.array_equal(got, shown):
                    expect(False, f"{name}: frame {i} {c}: {got} ({got.dtype}) != sril {want} ({want.dtype})")
                elif not np.array_equal(np.asarray(stored[c], dtype=want.dtype).reshape(want.shape), want):
                    expect(False, f"{name}: frame {i} {c}: stored {stored[c]} != sril {want}")
                else:
                    exact += 1
            for c in videos:
                got = item[c].numpy() * 255.0  # [3, H, W] float in [0, 1]
                want = expected[c][i].astype(np.float64)
                mae.append(float(np.abs(got - want).mean()))
                if i + 1 < len(ds):  # not the next frame's picture
                    expect(np.abs(got - expected[c][i + 1]).mean() > 2 * mae[-1], f"{name}: frame {i} {c} shifted")
            expect(item["task"] == expected_task(root), f"{name}: task {item['task']!r}")
        if mae:
            expect(max(mae) < 8, f"{name}: video MAE up to {max(mae):.2f}/255")
        # an action chunk as ACT trains on it (delta timestamps, padded at the episode end)
        chunk = LeRobotDataset(f"local/sril_{name}", root=root, video_backend=backend,
                               delta_timestamps={"action": [0.0, 0.02, 0.04]})
        last = int(np.nonzero(expected["episode_index"] == 0)[0][-1])  # episode 0's last frame
        item = chunk[last - 1]
        expect(np.array_equal(item["action"][:2].numpy(), expected["action"][last - 1:last + 1])
               and item["action_is_pad"].tolist() == [False, False, True], f"{name}: action chunk at the episode end")
        # stats: LeRobot's keys and shapes, and its own aggregation of the per-episode stats
        for c, f in feats.items():
            st = ds.meta.stats.get(c)
            expect(st is not None and set(st) == set(STAT_KEYS), f"{name}: stats of {c}: {sorted(st or {})}")
            if st is None:
                continue
            shape = (3, 1, 1) if f["dtype"] == "video" else tuple(f["shape"])
            for k in STAT_KEYS:
                expect(st[k].shape == ((1,) if k == "count" else shape), f"{name}: stats {c}/{k} shape {st[k].shape}")
        episodes = load_nested_dataset(root / "meta" / "episodes")
        per_episode = []
        for row in episodes:
            stats = unflatten_dict({k[len("stats/"):]: np.array(v) for k, v in row.items() if k.startswith("stats/")})
            per_episode.append(stats)
            expect(set(stats) == set(feats), f"{name}: episode {row['episode_index']} stats of {sorted(stats)}")
        agg = aggregate_stats(per_episode)
        for c in feats:
            for k in ("min", "max", "mean", "std", "count"):
                expect(np.allclose(agg[c][k].astype(np.float64), ds.meta.stats[c][k].astype(np.float64), atol=1e-6),
                       f"{name}: aggregated episode stats {c}/{k} differ from meta/stats.json")
        policy = dataset_to_policy_features(feats)
        env = policy.get("observation.environment_state")
        expect(env is not None and env.type is FeatureType.ENV, f"{name}: no ENV feature ({sorted(policy)})")
        print(f"{name}: {len(ds)} frames, {len(columns)} columns + {len(videos)} camera(s) ({', '.join(columns)}); "
              f"{exact} values equal to the sril data"
              + (f"; camera MAE mean {np.mean(mae):.2f} / max {max(mae):.2f} (of 255)" if mae else ""))
    if failures:
        raise SystemExit(f"{len(failures)} check(s) failed")
    print("ok: both exports open with LeRobotDataset and match the sril data")
    write_with_lerobot(out, expected, json.loads((out / "task.json").read_text())["text"])


WRITTEN = ("observation.state", "action", "observation.environment_state", "next.reward", "observation.images.top")


def write_with_lerobot(out: Path, expected: dict, text: str) -> None:
    """The same frames written by LeRobot itself (for the import phase)."""
    import shutil

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = out / "lerobot_written"
    shutil.rmtree(root, ignore_errors=True)
    written = [c for c in WRITTEN if c in expected]
    features = {}
    for c in written:
        v = expected[c]
        if c.startswith("observation.images."):
            features[c] = {"dtype": "video", "shape": (v.shape[2], v.shape[3], 3),
                           "names": ["height", "width", "channels"]}
        else:
            shape = v.shape[1:] or (1,)
            features[c] = {"dtype": str(v.dtype), "shape": shape, "names": None}
    ds = LeRobotDataset.create("local/lerobot_written", fps=50, features=features, root=root, robot_type="aloha",
                               use_videos=True, vcodec="h264")
    ep = expected["episode_index"]
    for e in np.unique(ep):
        for i in np.nonzero(ep == e)[0]:
            frame = {"task": text}
            for c in written:
                v = expected[c][i]
                frame[c] = (np.ascontiguousarray(v.transpose(1, 2, 0)) if v.ndim == 3  # HWC
                            else v.reshape(features[c]["shape"]))
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    print(f"LeRobot wrote {len(ep)} frames to {root}")


# ------------------------------------------------------------------------------------ import (sril side)
def import_back(out: Path) -> None:
    from sril_trl import keys
    from sril_trl.data import read_lerobot

    expected = dict(np.load(out / "expected.npz"))
    task = json.loads((out / "task.json").read_text())["task"]
    data, meta = read_lerobot(out / "lerobot_written")
    assert meta["task"] == task, (meta["task"], task)
    for c, key in (("observation.state", keys.QPOS), ("action", "action"),
                   ("observation.environment_state", keys.ENV_STATE), ("next.reward", ("next", "reward"))):
        got, want = data.get(key).numpy(), expected[c]
        assert got.dtype == want.dtype and np.array_equal(got, want.reshape(got.shape)), f"{c} differs"
    camera = ""
    if "observation.images.top" in expected:
        got = data["observation", "image", "top"].numpy().astype(np.float64)
        mae = np.abs(got - expected["observation.images.top"]).mean()
        assert mae < 8, mae
        camera = f", camera MAE {mae:.2f}/255"
    print(f"sril read the LeRobot-written folder: {data.shape[0]} steps of {meta['task']}, state, action, object "
          f"state and reward exact{camera}; derived: {', '.join(meta['derived'])}")


def expected_task(root: Path) -> str:
    import pyarrow.parquet as pq

    rows = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet", columns=["tasks"]).to_pylist()
    return rows[0]["tasks"][0]


# ------------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("phase", nargs="?", choices=("export", "check", "import"), help="one phase only (default: all)")
    parser.add_argument("--dir", type=Path, default=None, help="working folder (default: a new temporary one)")
    parser.add_argument("--data", type=Path, default=None, help="a sril dataset to export (default: synthetic)")
    parser.add_argument("--client-python", default=sys.executable,
                        help="the python with lerobot for the check phase (default: this one)")
    args = parser.parse_args(argv)
    out = args.dir or Path(tempfile.mkdtemp(prefix="lerobot_client_"))
    if args.phase == "export":
        export(out, args.data)
        return 0
    if args.phase == "check":
        check(out)
        return 0
    if args.phase == "import":
        import_back(out)
        return 0
    export(out, args.data)
    env = dict(os.environ)
    venv = Path(args.client_python).absolute().parent.parent  # the venv, not the interpreter its python links to
    if (venv / "ffmpeg").is_dir():
        env["LD_LIBRARY_PATH"] = os.pathsep.join(filter(None, [str(venv / "ffmpeg"), env.get("LD_LIBRARY_PATH")]))
    if (venv / "tvshim.py").is_file():
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(venv), env.get("PYTHONPATH")]))
    rc = subprocess.call([args.client_python, str(Path(__file__).resolve()), "check", "--dir", str(out)], env=env)
    if rc == 0:
        import_back(out)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
