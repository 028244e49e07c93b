"""The bench's checkpoints trained side by side (``sril bench --train-jobs N``, ``sril demo``)."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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


_TRAIN_UNTIL_KILLED = """
import sys
from pathlib import Path
from sril_trl.data import record_demos
from sril_trl.evaluation.bench import BenchConfig
from sril_trl.evaluation.bench_checkpoints import CheckpointJob, train_checkpoints

if __name__ == "__main__":
    root = Path(sys.argv[1])
    record_demos("transfer_cube", 2, root / "demos", seed=0, progress=False)
    cfg = BenchConfig(name="term", cache=str(root), tasks=["transfer_cube"], steps=10**7, batch_size=4,
                      chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1})
    jobs = [CheckpointJob("transfer_cube", "act", seed, root / "demos") for seed in (0, 1)]
    try:
        train_checkpoints(cfg, jobs, processes=2)
    except KeyboardInterrupt as err:
        print(f"stopped: {err}", file=sys.stderr)
        sys.exit(130)
"""


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[-1][0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


@two_cores
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads /proc for the workers")
def test_sigterm_of_the_caller_stops_the_side_by_side_trainings(tmp_path):
    # a `kill PID` of the bench used to end it at once and leave its two trainings running, holding their locks
    script = tmp_path / "train.py"
    script.write_text(_TRAIN_UNTIL_KILLED)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stderr=subprocess.PIPE, text=True)
    locks = [tmp_path / "term" / "runs" / "transfer_cube" / f"act_s{seed}.lock" for seed in (0, 1)]
    deadline = time.monotonic() + 120
    while not all(lock.exists() for lock in locks) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert all(lock.exists() for lock in locks), proc.stderr.read() if proc.poll() is not None else "no locks"
    workers = [json.loads(lock.read_text())["pid"] for lock in locks]
    try:
        assert all(_alive(pid) for pid in workers)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 130, stderr
        assert "stopped: terminated by SIGTERM" in stderr
        deadline = time.monotonic() + 10
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(pid) for pid in workers)
        assert not any((lock.parent / lock.stem / "done.json").exists() for lock in locks)
    finally:  # a failure leaves no training running
        for pid in [proc.pid] + [pid for pid in workers if _alive(pid)]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
