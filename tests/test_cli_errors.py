"""`sril` reports expected errors as one line on stderr with a non-zero exit (--debug: the traceback)."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys

import pytest
import torch

from sril_trl.cli import build_parser, main
from sril_trl.data import save_demos
from sril_trl.files.lock import lock_path
from sril_trl.data.synthetic import synthetic_dataset
from sril_trl.errors import DataIntegrityError
from sril_trl.modules import load_checkpoint, make_policy, policy_checkpoint, save_checkpoint

TINY = ["--steps", "2", "--batch-size", "4", "--chunk-size", "4", "--d-model", "16", "--nheads", "2",
        "--enc-layers", "1", "--eval-every", "2", "--ckpt-every", "2", "--no-progress"]


def run_cli(capsys, *argv):
    """(exit code, stderr's `sril ...` lines, stdout) of ``sril argv``."""
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, [line for line in err.splitlines() if line.startswith("sril")], out


@pytest.fixture
def dataset(tmp_path):
    path = tmp_path / "demos"
    save_demos(synthetic_dataset([8, 9, 7], seed=2), path, {"task": "transfer_cube"})
    return path


def test_one_line_on_stderr_from_a_real_process(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sril_trl", "verify", str(tmp_path / "nowhere")],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [f"sril verify: {tmp_path / 'nowhere'} is not a sril_trl demo dataset (no meta.json)"]


@pytest.mark.parametrize("argv, message", [
    (["eval", "--run", "r", "--task", "transfer_cube", "--episodes", "0"],
     "sril eval: argument --episodes: must be >= 1, got 0"),
    (["eval", "--run", "r", "--task", "transfer_cube", "--episodes", "-3"],
     "sril eval: argument --episodes: must be >= 1, got -3"),
    (["sweep-cot", "--run", "r", "--task", "transfer_cube", "--cots", "0.5,abc"],
     "sril sweep-cot: argument --cots: --cots must be comma-separated floats, got '0.5,abc'"),
    (["record", "--task", "transfer_cube", "--out", "x", "--image-size", "120-160"],
     "sril record: argument --image-size: image size must look like HxW (e.g. 120x160), got '120-160'"),
    (["record", "--task", "no_such_task", "--out", "x"], "sril record: unknown task"),
    (["bench", "--policy", "[1]"], "sril bench: argument --policy: expected a JSON object"),
    (["eval", "--run", "nowhere", "--task", "transfer_cube"], "sril eval: no policy checkpoint at 'nowhere'"),
    (["calibrate", "--run", "nowhere", "--task", "transfer_cube"], "sril calibrate: no policy checkpoint at"),
])
def test_argument_and_file_errors(capsys, tmp_path, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    code, lines, _ = run_cli(capsys, *argv)
    assert code == 2 and len(lines) == 1 and lines[0].startswith(message)


def test_bench_checks_the_policy_before_recording(capsys, tmp_path):
    code, lines, _ = run_cli(capsys, "bench", "--policy", '{"nhead": 4}', "--root", str(tmp_path / "results"),
                             "--cache", str(tmp_path / "cache"))
    assert code == 2
    assert lines == ["sril bench: BenchConfig.policy: make_policy() got an unexpected keyword argument 'nhead'"]
    assert not (tmp_path / "cache").exists() and not (tmp_path / "results").exists()


@pytest.mark.parametrize("damage, message", [
    ("truncate", r"storage/action.memmap is truncated: \d+ bytes, \d+ expected"),
    ("episode", r"storage/episode.memmap is missing \(entry 'episode'"),
    ("storage_meta", r"storage/meta.json is missing"),
    ("meta", r"demos/meta.json is not valid JSON"),
])
def test_train_on_a_broken_dataset(capsys, dataset, damage, message):
    if damage == "truncate":
        os.truncate(dataset / "storage" / "action.memmap", 10)
    elif damage == "episode":
        (dataset / "storage" / "episode.memmap").unlink()
    elif damage == "storage_meta":
        (dataset / "storage" / "meta.json").unlink()
    else:
        (dataset / "meta.json").write_text('{"format": ')
    code, lines, _ = run_cli(capsys, "train", "--data", str(dataset), "--out", str(dataset.parent / "run"), *TINY)
    assert code == 2 and len(lines) == 1
    assert lines[0].startswith("sril train: ") and str(dataset) in lines[0]
    import re

    assert re.search(message, lines[0])


def test_debug_shows_the_traceback(dataset):
    os.truncate(dataset / "storage" / "action.memmap", 0)
    with pytest.raises(DataIntegrityError):
        main(["--debug", "train", "--data", str(dataset), "--out", str(dataset.parent / "run"), *TINY])


def test_train_refuses_nan_data_task_mismatch_and_a_busy_run(capsys, tmp_path, dataset):
    data = synthetic_dataset([8, 9, 7])
    data["action"][3, 0] = float("inf")
    save_demos(data, tmp_path / "nan", {"task": "transfer_cube"})
    code, lines, _ = run_cli(capsys, "train", "--data", str(tmp_path / "nan"), "--out", str(tmp_path / "r1"), *TINY)
    assert code == 2 and lines == ["sril train: the dataset has NaN/inf in 'action': 1 step(s), the first at flat "
                                   "step 3 (episode 0, its step 3); fix or re-record the data"]
    code, lines, _ = run_cli(capsys, "train", "--data", str(dataset), "--task", "bimanual_insertion",
                             "--out", str(tmp_path / "r2"), *TINY)
    assert code == 2 and "does not match the dataset's" in lines[0]
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        lock_path(tmp_path / "r3").write_text(json.dumps({"pid": holder.pid, "host": os.uname().nodename}))
        code, lines, _ = run_cli(capsys, "train", "--data", str(dataset), "--out", str(tmp_path / "r3"), *TINY)
        assert code == 2 and lines == [f"sril train: {lock_path(tmp_path / 'r3')} is held by pid {holder.pid} on "
                                       f"{os.uname().nodename} (another writer of {tmp_path / 'r3'}); wait for it to "
                                       "finish, or remove the lock file if that process is gone"]
    finally:
        holder.kill()
        holder.wait()


def test_resume_without_data_uses_the_runs_and_keeps_its_threads(capsys, tmp_path, dataset, caplog):
    run = str(tmp_path / "run")
    code, _, out = run_cli(capsys, "train", "--data", str(dataset), "--out", run, *TINY)
    assert code == 0 and out.strip().endswith("checkpoint.pt")
    assert load_checkpoint(run)["train_config"]["threads"] == 1
    with caplog.at_level(logging.WARNING):
        code, lines, _ = run_cli(capsys, "--threads", "2", "train", "--out", run, "--resume", "--steps", "4",
                                 "--no-progress")
    assert code == 0 and lines == []
    assert "trained with 1 threads, continuing with 2" in caplog.text
    ckpt = load_checkpoint(run)
    assert ckpt["step"] == 4 and ckpt["train_config"]["data"] == str(dataset)
    code, _, _ = run_cli(capsys, "train", "--out", run, "--resume", "--steps", "6", "--no-progress")
    assert code == 0 and load_checkpoint(run)["train_config"]["threads"] == 2  # the run's count, reused


def test_image_size_takes_hxw_everywhere():
    from sril_trl.cli.train import config_from_args

    parser = build_parser()
    for form in (["96x128"], ["96", "128"]):
        args = parser.parse_args(["train", "--data", "d", "--image-size", *form])
        assert config_from_args(args).policy["image_size"] == [96, 128]
    assert parser.parse_args(["record", "--task", "t", "--out", "o", "--image-size", "96x128"]).image_size == (96, 128)


@pytest.mark.parametrize("command, shown", [
    ("record", ["(default: 50)", "(default: 480x640)", "(default: state)"]),
    ("eval", ["(default: 50)", "(default: 100000)", "(default: sril)"]),
    ("bench", ["(default: 50)", "(default: 2000)", "(default: benchmarks/results)"]),
    ("demo", ["(default: runs/demo)", "(default: 30)", "(default: 10)"]),
    ("calibrate", ["(default 20)", "(default [10])"]),
    ("train", ["(default runs/train)", "(default 2000)", "SEED default 0"]),
])
def test_help_shows_defaults(command, shown):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    text = " ".join(sub.format_help().split())
    for item in shown:
        assert item in text


def test_eval_fails_when_every_episode_errors(capsys, tmp_path):
    policy = make_policy("act", chunk_size=4, d_model=16, nheads=2, enc_layers=1, task="transfer_cube")
    ckpt = policy_checkpoint(policy)
    params = dict(policy.named_parameters())
    ckpt["state_dict"] = {k: torch.full_like(v, float("nan")) if k in params else v
                          for k, v in ckpt["state_dict"].items()}
    save_checkpoint(ckpt, tmp_path / "nan.pt")
    code, lines, _ = run_cli(capsys, "eval", "--run", str(tmp_path / "nan.pt"), "--task", "transfer_cube",
                             "--episodes", "2", "--max-steps", "4", "--variant", "act_chunk")
    assert code == 2 and len(lines) == 1
    assert lines[0].startswith("sril eval: all 2 evaluation episodes of transfer_cube/act_chunk failed with an "
                               "error; the first (seed 100000): ValueError: SRILOffload: ('vla_action', 'chunk') "
                               "contains NaN/inf")


def test_verify(capsys, dataset):
    code, lines, out = run_cli(capsys, "verify", str(dataset))
    assert code == 0 and lines == [] and out.startswith(f"{dataset}: ok, 3 episodes, 24 steps")
    assert "checksums ok" in out
    raw = bytearray((dataset / "storage" / "action.memmap").read_bytes())
    raw[0] ^= 1
    (dataset / "storage" / "action.memmap").write_bytes(bytes(raw))
    code, lines, _ = run_cli(capsys, "verify", str(dataset))
    assert code == 2 and lines == [f"sril verify: {dataset}/storage/action.memmap does not match its checksum in "
                                   f"{dataset}/meta.json (the file was modified or corrupted)"]


# -- issue 28 -----------------------------------------------------------------------------------------


def test_verify_refuses_an_edited_meta_json(capsys, dataset):
    meta = json.loads((dataset / "meta.json").read_text())
    meta["task"] = "bimanual_insertion"
    (dataset / "meta.json").write_text(json.dumps(meta))
    code, lines, _ = run_cli(capsys, "verify", str(dataset))
    assert code == 2 and lines == [f"sril verify: {dataset}/meta.json does not match its meta_checksum (the metadata, "
                                   "its task or its checksums, was edited after the dataset was written); restore it, "
                                   "or re-record the dataset"]


def test_train_resume_refuses_a_replaced_dataset(capsys, tmp_path, dataset):
    run = tmp_path / "run"
    assert run_cli(capsys, "train", "--data", str(dataset), "--out", str(run), *TINY)[0] == 0
    save_demos(synthetic_dataset([8, 9, 7], seed=4), dataset, {"task": "transfer_cube"}, overwrite=True)
    code, lines, _ = run_cli(capsys, "train", "--out", str(run), "--resume", "--steps", "3", "--no-progress")
    assert code == 2 and len(lines) == 1
    assert lines[0].startswith(f"sril train: resume: {dataset} is not the dataset {run}/checkpoint.pt was trained on: "
                               "its content differs (replaced or re-recorded since; dataset fingerprint ")
    assert lines[0].endswith("or pass --allow-data-change (allow_data_change=True) to continue on this one")
    code, lines, _ = run_cli(capsys, "train", "--out", str(run), "--resume", "--steps", "3", "--no-progress",
                             "--allow-data-change")
    assert code == 0 and lines == [] and load_checkpoint(run)["step"] == 3
    code, _, _ = run_cli(capsys, "train", "--out", str(run), "--resume", "--steps", "4", "--no-progress")
    assert code == 0  # the checkpoint now records the new dataset (and the override is not inherited)
    assert load_checkpoint(run)["train_config"]["allow_data_change"] is False


def _enospc(*args, **kwargs):
    import errno

    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_full_disk_is_one_line(capsys, tmp_path, dataset, monkeypatch):
    import sril_trl.envs

    monkeypatch.setattr(sril_trl.envs, "run_expert", lambda task, seed, *, episode=0, **kw: (
        synthetic_dataset([6], seed=seed).set("episode", torch.full((6,), episode)), True))
    monkeypatch.setattr(os, "posix_fallocate", _enospc)
    out = tmp_path / "cube"
    code, lines, _ = run_cli(capsys, "record", "--task", "transfer_cube", "--episodes", "2", "--out", str(out))
    assert code == 2 and lines == [f"sril record: cannot write episode {out}.partial/ep_00000: No space left on "
                                   f"device; the partial episode was removed; {out}.partial keeps the 0 episode(s) "
                                   "recorded so far: free some space and run the same command to resume"]
    assert not lock_path(out).exists()
    monkeypatch.setattr(os, "fsync", _enospc)
    code, lines, _ = run_cli(capsys, "train", "--data", str(dataset), "--out", str(tmp_path / "run"), *TINY)
    assert code == 2 and lines == [f"sril train: cannot write {tmp_path}/run/config.json: No space left on device; "
                                   "the partial file was removed"]
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == []
