"""The bench's checkpoints trained side by side (``sril bench --train-jobs N``, ``sril demo``)."""
from __future__ import annotations

import json

import pytest
import torch

from sril_trl import launcher
from sril_trl.errors import DistributedError
from sril_trl.evaluation.bench import BenchConfig, run_bench
from sril_trl.evaluation.bench_checkpoints import CheckpointJob, train_checkpoints

two_cores = pytest.mark.skipif(launcher.available_processes() < 2, reason="needs two CPU cores")

TINY = dict(tasks=["transfer_cube"], train_seeds=[0], demos=2, episodes=1, max_steps=6, steps=3, batch_size=4,
            chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1})


def _weights(run):
    return torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)["state_dict"]


def _without_timings(rows):
    return [{k: v for k, v in r.items() if k not in ("wall_s", "loop_time_s")} for r in rows]  # measured


@two_cores
def test_checkpoints_trained_side_by_side_are_those_trained_one_after_the_other(tmp_path):
    # entropy: its demos need the proxy checkpoint, so it is trained after the others
    common = dict(TINY, variants=["act_te", "sril_no_sil", "sril_act_no_sil"], downsample=["stride2", "entropy"],
                  root=str(tmp_path / "results"), cache=str(tmp_path / "cache"))
    serial = run_bench(BenchConfig(name="serial", **common))
    parallel = run_bench(BenchConfig(name="parallel", train_jobs=2, **common))
    runs = {name: tmp_path / "cache" / name / "runs" / "transfer_cube" for name in ("serial", "parallel")}
    names = sorted(p.name for p in runs["serial"].iterdir())
    assert names == ["act_entropy_stock_s0", "act_s0", "act_stride2_stock_s0", "sril_entropy_stock_s0",
                     "sril_stride2_stock_s0"]
    assert sorted(p.name for p in runs["parallel"].iterdir()) == names
    for name in names:
        a, b = _weights(runs["serial"] / name), _weights(runs["parallel"] / name)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    assert _without_timings(parallel["rows"]) == _without_timings(serial["rows"])
    assert parallel["config"]["train_jobs"] == 2


@two_cores
def test_a_failed_side_by_side_training_is_raised_in_the_caller(tmp_path):
    cfg = BenchConfig(name="fail", cache=str(tmp_path), **TINY)
    jobs = [CheckpointJob("transfer_cube", "act", 0, tmp_path / "no_such_demos"),
            CheckpointJob("transfer_cube", "act", 1, tmp_path / "no_such_demos")]
    with pytest.raises(FileNotFoundError, match=r"no_such_demos"):
        train_checkpoints(cfg, jobs, processes=2)
    assert not (tmp_path / "fail" / "runs" / "transfer_cube" / "act_s0" / "done.json").exists()


def test_more_train_jobs_than_cores_are_refused_before_anything_runs(tmp_path):
    cfg = BenchConfig(name="big", train_jobs=10_000, root=str(tmp_path / "r"), cache=str(tmp_path / "c"), **TINY)
    with pytest.raises(DistributedError, match=r"^train_jobs 10000 exceeds the \d+ CPU cores"):
        run_bench(cfg)
    assert not (tmp_path / "c").exists()
