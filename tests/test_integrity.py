"""Issue 16 "Nothing silently wrong": datasets, checkpoints, locks, non-finite data, env/transform checks."""
from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from sril_trl.data import export_act_hdf5, load_demos, load_episodes, load_meta, save_demos, verify_dataset
from sril_trl.files.lock import lock_path, output_lock
from sril_trl.data.synthetic import synthetic_dataset
from sril_trl.errors import DataIntegrityError, LockedError, NonFiniteError
from sril_trl.modules import load_checkpoint, load_policy, make_policy, policy_checkpoint, save_checkpoint
from sril_trl.modules.checkpoint import checksum_path
from sril_trl.train import TrainConfig, train

TINY = dict(steps=2, batch_size=4, chunk_size=4, d_model=16, policy={"nheads": 2, "enc_layers": 1},
            eval_every=2, ckpt_every=2, log_every=1, progress=False)


@pytest.fixture
def dataset(tmp_path):
    path = tmp_path / "demos"
    save_demos(synthetic_dataset([8, 9, 7], seed=2), path, {"task": "transfer_cube"})
    return path


def _action_file(path: Path) -> Path:
    return path / "storage" / "action.memmap"


# -- datasets -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", ["half", 0])
def test_truncated_storage_file_is_an_error_and_left_alone(dataset, size):
    file = _action_file(dataset)
    full = file.stat().st_size
    new = full // 2 if size == "half" else 0
    os.truncate(file, new)
    with pytest.raises(DataIntegrityError, match=rf"{file} is truncated: {new} bytes, {full} expected"):
        load_demos(dataset)
    with pytest.raises(DataIntegrityError, match="action.memmap is truncated"):
        train(TrainConfig(data=str(dataset), out=str(dataset.parent / "run"), **TINY))
    assert file.stat().st_size == new  # never padded on disk


def test_missing_files_and_broken_json_name_the_file(dataset):
    (dataset / "storage" / "episode.memmap").unlink()
    with pytest.raises(DataIntegrityError, match=r"storage/episode.memmap is missing \(entry 'episode'"):
        load_episodes(dataset)
    (dataset / "storage" / "meta.json").unlink()
    with pytest.raises(DataIntegrityError, match=r"demos/storage/meta.json is missing"):
        load_episodes(dataset)
    (dataset / "meta.json").write_text("{not json")
    with pytest.raises(DataIntegrityError, match=r"demos/meta.json is not valid JSON"):
        load_meta(dataset)


def test_checksums_recorded_and_verified(dataset):
    meta = load_meta(dataset)
    assert meta["checksums"]["algorithm"] == "blake2b"
    assert "action.memmap" in meta["checksums"]["files"]
    assert verify_dataset(dataset)["checksums"] == "ok"
    file = _action_file(dataset)
    raw = bytearray(file.read_bytes())
    raw[5] ^= 0x10  # a bit flip: same size
    file.write_bytes(bytes(raw))
    load_demos(dataset)  # sizes are fine: loads (checksums are checked on request)
    with pytest.raises(DataIntegrityError, match=rf"{file} does not match its checksum"):
        verify_dataset(dataset)
    with pytest.raises(DataIntegrityError, match="does not match its checksum"):
        load_demos(dataset, verify=True)


def _rewrite_meta(path: Path, seal: bool = False, **changes) -> None:
    """Edit meta.json by hand (``None`` deletes a field); ``seal``: with a valid meta_checksum (as written)."""
    from sril_trl.data.demos import meta_checksum

    meta = json.loads((path / "meta.json").read_text())
    for key, value in changes.items():
        meta.pop(key, None) if value is None else meta.__setitem__(key, value)
    if seal:
        meta["meta_checksum"] = meta_checksum(meta)
    (path / "meta.json").write_text(json.dumps(meta))


def test_dataset_without_checksums_still_loads(dataset):
    _rewrite_meta(dataset, checksums=None, meta_checksum=None)  # as written before either existed
    assert len(load_demos(dataset)) == 24
    report = verify_dataset(dataset)
    assert (report["checksums"], report["meta"]) == ("not recorded", "not recorded")


# -- issue 28: meta.json and the task ------------------------------------------------------------------


@pytest.mark.parametrize("edit", [{"task": "bimanual_insertion"}, {"task": "no_such_task"}, {"episodes": 2},
                                  {"checksums": {"algorithm": "blake2b", "files": {}}}])
def test_an_edited_meta_json_is_refused(dataset, tmp_path, edit):
    assert verify_dataset(dataset)["meta"] == "ok"
    _rewrite_meta(dataset, **edit)
    message = (rf"^{dataset}/meta.json does not match its meta_checksum \(the metadata, its task or its checksums, "
               r"was edited after the dataset was written\); restore it, or re-record the dataset$")
    for check in (lambda: verify_dataset(dataset), lambda: load_demos(dataset),
                  lambda: train(TrainConfig(data=str(dataset), out=str(tmp_path / "run"), **TINY))):
        with pytest.raises(DataIntegrityError, match=message):
            check()
    assert not (tmp_path / "run").exists()


def test_the_task_name_and_the_task_sizes_are_checked(dataset, tmp_path, caplog):
    # a dataset from before meta_checksum (nothing catches the edit but the checks of the task itself)
    _rewrite_meta(dataset, meta_checksum=None, task="bimanual_insertion")
    mislabelled = (rf"^{dataset} holds env_state of size 7 per step, but its task 'bimanual_insertion' has 14: the "
                   "dataset is labelled with another task than the one it was recorded for$")
    for check in (lambda: verify_dataset(dataset), lambda: load_demos(dataset),
                  lambda: train(TrainConfig(data=str(dataset), out=str(tmp_path / "run"), **TINY))):
        with pytest.raises(DataIntegrityError, match=mislabelled):
            check()
    _rewrite_meta(dataset, task="no_such_task")
    with caplog.at_level(logging.WARNING, logger="sril_trl.data.integrity"):
        assert len(load_demos(dataset)) == 24  # a library reader takes it (synthetic task names), with a warning
    assert "names the task 'no_such_task', which is not a known task" in caplog.text
    unknown = rf"^{dataset} names the task 'no_such_task', which is not a known task \(known: bimanual_extraction, "
    with pytest.raises(DataIntegrityError, match=unknown):
        verify_dataset(dataset)
    with pytest.raises(DataIntegrityError, match=unknown):
        train(TrainConfig(data=str(dataset), out=str(tmp_path / "run"), **TINY))
    with pytest.raises(ValueError, match=r"^unknown task 'no_such_task'; known tasks: "):  # in-memory data
        train(TrainConfig(data=synthetic_dataset([8, 9]), task="no_such_task", out=str(tmp_path / "run"), **TINY))
    with pytest.raises(DataIntegrityError, match=r"^the training data holds env_state of size 7 per step, but its "
                                                 r"task 'conveyor_handover' has 15"):
        train(TrainConfig(data=synthetic_dataset([8, 9]), task="conveyor_handover", out=str(tmp_path / "run"), **TINY))
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


# -- issue 28: resume on another dataset ----------------------------------------------------------------


def test_resume_refuses_a_replaced_dataset(dataset, tmp_path, caplog):
    from sril_trl.data.demos import dataset_fingerprint

    run = tmp_path / "run"
    train(TrainConfig(data=str(dataset), out=str(run), **TINY))
    assert load_checkpoint(run)["data_fingerprint"] == dataset_fingerprint(load_meta(dataset))
    from sril_trl.versions import software_versions

    assert load_checkpoint(run)["software"] == software_versions()  # the versions that trained it
    # the same content elsewhere resumes
    save_demos(load_episodes(dataset).clone(), tmp_path / "copy", {"task": "transfer_cube"})
    train(TrainConfig(data=str(tmp_path / "copy"), out=str(run), resume=True, **{**TINY, "steps": 3}))
    save_demos(synthetic_dataset([8, 9, 7], seed=5), dataset, {"task": "transfer_cube"}, overwrite=True)
    old, new = load_checkpoint(run)["data_fingerprint"], dataset_fingerprint(load_meta(dataset))
    with pytest.raises(ValueError) as err:
        train(TrainConfig(data=str(dataset), out=str(run), resume=True, **{**TINY, "steps": 4}))
    assert str(err.value) == (
        f"resume: {dataset} is not the dataset {run / 'checkpoint.pt'} was trained on (it was trained on "
        f"{tmp_path / 'copy'}): its content differs (dataset fingerprint {new[:12]}, the checkpoint's {old[:12]}); "
        "resume with that dataset, train into a new --out, or pass --allow-data-change (allow_data_change=True) to "
        "continue on this one")
    assert load_checkpoint(run)["step"] == 3
    with caplog.at_level(logging.WARNING):
        train(TrainConfig(data=str(dataset), out=str(run), resume=True, allow_data_change=True, **{**TINY, "steps": 4}))
    assert "continuing on it (allow_data_change)" in caplog.text
    ckpt = load_checkpoint(run)
    assert ckpt["step"] == 4 and ckpt["data_fingerprint"] == new and ckpt["train_config"]["allow_data_change"]


# -- issue 28: full disks and killed writers -----------------------------------------------------------


def _enospc(*args, **kwargs):
    import errno

    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _fail_after(monkeypatch, target, name: str, calls: int) -> None:
    """``target.name`` raises ENOSPC from its ``calls + 1``-th call on (as a disk that fills up)."""
    real, count = getattr(target, name), [0]

    def fake(*args, **kwargs):
        count[0] += 1
        return real(*args, **kwargs) if count[0] <= calls else _enospc()

    monkeypatch.setattr(target, name, fake)


def _siblings(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def test_a_full_disk_while_saving_a_dataset_keeps_the_old_one(dataset, monkeypatch):
    before = load_meta(dataset)
    _fail_after(monkeypatch, os, "posix_fallocate", 5)  # the space runs out at the 6th file
    with pytest.raises(OSError) as err:
        save_demos(synthetic_dataset([8, 9], seed=9), dataset, {"task": "transfer_cube"}, overwrite=True)
    assert str(err.value) == (f"cannot write the dataset {dataset}: No space left on device; the partial files were "
                              "removed and the existing demos is unchanged")
    assert _siblings(dataset) == [] and load_meta(dataset) == before and verify_dataset(dataset)["checksums"] == "ok"
    monkeypatch.setattr(shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**6, 10**6 - 100, 100))
    with pytest.raises(OSError, match=rf"^cannot write {re.escape(str(dataset))}: No space left on device \(\d+ bytes needed, 100 "
                                      r"free on its file system\); the partial files were removed and the existing"):
        save_demos(synthetic_dataset([8, 9], seed=9), dataset, {"task": "transfer_cube"}, overwrite=True)
    assert _siblings(dataset) == []


def test_orphans_of_killed_writers_are_removed(dataset, tmp_path):
    from sril_trl.files.lock import write_owner

    target = tmp_path / "new"
    dead, alive, legacy, recent = (tmp_path / f".new.{n}.writing" for n in ("dead0000", "live0000", "old00000", "now00000"))
    for folder in (dead, alive, legacy, recent):
        (folder / "storage").mkdir(parents=True)
    write_owner(dead).write_text(json.dumps({"pid": _dead_pid(), "host": os.uname().nodename}))
    write_owner(alive)  # this process: at work
    os.utime(legacy, (1, 1))  # no owner (an older version), long ago
    save_demos(synthetic_dataset([8, 9]), target, {"task": "transfer_cube"})
    assert _siblings(target) == [".new.live0000.writing", ".new.now00000.writing"]
    assert verify_dataset(target)["checksums"] == "ok" and not (target / ".writer").exists()


def _unshare_works() -> bool:
    import shutil as sh

    if not sh.which("unshare"):
        return False
    return subprocess.run(["unshare", "-rm", "true"], capture_output=True, timeout=30).returncode == 0


@pytest.mark.skipif(not _unshare_works(), reason="needs unprivileged user namespaces (unshare -rm) for a small tmpfs")
def test_a_really_full_disk_is_an_error_not_a_sigbus(tmp_path):
    """A 200 KiB tmpfs in a user namespace: before, TensorDict.memmap's mapped writes died of SIGBUS there."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    script = ("import sys, os\n"
              "from sril_trl.data import save_demos\n"
              "from sril_trl.data.synthetic import synthetic_dataset\n"
              "import sril_trl.data.demos as d\n"
              "d._check_free_space = lambda *a: None  # the allocation alone must catch it\n"
              "try:\n"
              "    save_demos(synthetic_dataset([20, 20], cameras=('top',), image_size=(48, 64)), sys.argv[1], {})\n"
              "except OSError as err:\n"
              "    print(err); print(sorted(os.listdir(os.path.dirname(sys.argv[1]))))\n")
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", f'mount -t tmpfs -o size=200k none "{mnt}" && exec '
                           f'"{sys.executable}" -c "$0" "{mnt}/demos"', script], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.splitlines() == [f"cannot write the dataset {mnt}/demos: No space left on device; the partial "
                                        "files were removed", "[]"]


def test_readers_never_write_the_dataset(dataset):
    before = _action_file(dataset).read_bytes()
    data = load_episodes(dataset)
    data["action"].fill_(7.0)  # copy-on-write mapping: stays in memory
    del data
    assert _action_file(dataset).read_bytes() == before
    assert verify_dataset(dataset)["checksums"] == "ok"


# -- non-finite data and losses -----------------------------------------------------------------------


def test_nan_in_the_data_stops_training_before_it_starts(tmp_path):
    data = synthetic_dataset([8, 9, 7], seed=2)
    data["action"][10, 3] = float("nan")  # episode 1, its step 2
    with pytest.raises(NonFiniteError, match=r"NaN/inf in 'action': 1 step\(s\), the first at flat step 10 "
                                             r"\(episode 1, its step 2\)"):
        train(TrainConfig(data=data, out=str(tmp_path / "run"), **TINY))
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_non_finite_loss_names_the_step(tmp_path, monkeypatch):
    import sril_trl.train as train_module

    real = train_module.total_loss
    calls = []

    def nan_at_step_2(td):
        calls.append(1)
        loss = real(td)
        return loss * float("nan") if len(calls) == 2 else loss

    monkeypatch.setattr(train_module, "total_loss", nan_at_step_2)
    with pytest.raises(NonFiniteError, match=r"training loss is nan at step 2 of "):
        train(TrainConfig(data=synthetic_dataset([8, 9, 7]), out=str(tmp_path / "run"), **{**TINY, "steps": 3}))


# -- locks --------------------------------------------------------------------------------------------


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_second_writer_is_refused(tmp_path):
    out = tmp_path / "cube"
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        lock_path(out).write_text(json.dumps({"pid": holder.pid, "host": os.uname().nodename}))
        from sril_trl.data import record_demos

        with pytest.raises(LockedError, match=rf"{lock_path(out)} is held by pid {holder.pid} on "):
            record_demos("transfer_cube", 1, out, progress=False)
        with pytest.raises(LockedError, match=rf"held by pid {holder.pid}"):
            train(TrainConfig(data=synthetic_dataset([8, 9]), out=str(out), **TINY))
        assert not out.exists() and not out.with_name("cube.partial").exists()
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_is_taken_over(tmp_path, caplog):
    run = tmp_path / "run"
    lock_path(run).write_text(json.dumps({"pid": _dead_pid(), "host": os.uname().nodename}))
    with caplog.at_level(logging.WARNING):
        train(TrainConfig(data=synthetic_dataset([8, 9]), out=str(run), **TINY))
    assert "stale lock" in caplog.text
    assert (run / "checkpoint.pt").exists() and not lock_path(run).exists()
    with output_lock(run) as lock:  # free again
        assert json.loads(lock.read_text())["pid"] == os.getpid()


# -- record, export, task ------------------------------------------------------------------------------


def test_resume_with_fewer_episodes_keeps_meta_consistent(tmp_path):
    from sril_trl.data.record import PROGRESS_FILE, _config, record_demos
    from sril_trl.envs import ServoGains

    out = tmp_path / "cube"
    partial = tmp_path / "cube.partial"
    partial.mkdir()
    for i in range(3):  # an interrupted run that had kept 3 episodes (seeds 0, 2, 3; seed 1 failed)
        synthetic_dataset([5], seed=i).set("episode", torch.full((5,), i)).memmap(partial / f"ep_{i:05d}")
    config = _config("transfer_cube", "state", ("top",), (480, 640), 0, None, ServoGains.resolve("stock"))
    (partial / PROGRESS_FILE).write_text(json.dumps(
        {"config": config, "attempts": 4, "kept_seeds": [0, 2, 3], "failed_seeds": [1]}))
    meta = record_demos("transfer_cube", 2, out, progress=False)
    assert (meta["episodes"], meta["seeds"], meta["attempts"], meta["failed_seeds"]) == (2, [0, 2], 3, [1])
    assert meta["expert_success_rate"] == 2 / 3 and load_meta(out)["episode_lengths"] == [5, 5]


def test_export_act_hdf5_refuses_to_mix_episodes(tmp_path):
    pytest.importorskip("h5py")
    export_act_hdf5(synthetic_dataset([4, 4, 4]), tmp_path)
    with pytest.raises(FileExistsError, match=r"already holds 3 episode_\*.hdf5 file\(s\); pass overwrite=True"):
        export_act_hdf5(synthetic_dataset([5, 5]), tmp_path)
    export_act_hdf5(synthetic_dataset([5, 5]), tmp_path, overwrite=True)
    assert sorted(p.name for p in tmp_path.glob("episode_*.hdf5")) == ["episode_0.hdf5", "episode_1.hdf5"]


def test_the_dataset_task_decides(dataset, tmp_path):
    with pytest.raises(ValueError, match=r"task 'bimanual_insertion' does not match the dataset's: .* holds demos "
                                         r"of 'transfer_cube'"):
        train(TrainConfig(data=str(dataset), out=str(tmp_path / "run"), task="bimanual_insertion", **TINY))
    path = train(TrainConfig(data=str(dataset), out=str(tmp_path / "run"), **TINY))
    ckpt = load_checkpoint(path)
    assert ckpt["task"] == "transfer_cube" and ckpt["train_config"]["threads"] == torch.get_num_threads()


# -- checkpoints --------------------------------------------------------------------------------------


@pytest.fixture
def checkpoint(tmp_path):
    policy = make_policy("act", chunk_size=3, d_model=16, nheads=2, enc_layers=1, task="transfer_cube")
    return save_checkpoint(policy_checkpoint(policy), tmp_path / "checkpoint.pt")


def test_checkpoint_checksum_catches_a_bit_flip(checkpoint):
    assert checksum_path(checkpoint).exists()
    raw = bytearray(checkpoint.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    checkpoint.write_bytes(bytes(raw))
    with pytest.raises(DataIntegrityError, match=rf"checkpoint {checkpoint} does not match its checksum "
                                                 r"checkpoint.pt.sha256"):
        load_policy(checkpoint)


@pytest.mark.parametrize("damage", ["truncate", "random"])
def test_unreadable_checkpoints_name_the_file_and_never_advise_unsafe_loading(checkpoint, damage):
    checksum_path(checkpoint).unlink()  # an older checkpoint: no sidecar
    if damage == "truncate":
        os.truncate(checkpoint, checkpoint.stat().st_size // 2)
    else:
        checkpoint.write_bytes(torch.randint(0, 256, (4096,), dtype=torch.uint8).numpy().tobytes())
    with pytest.raises(DataIntegrityError, match=rf"checkpoint {checkpoint} cannot be read \(truncated or corrupted") as err:
        load_policy(checkpoint.parent)
    assert "weights_only" not in str(err.value)


def test_checkpoint_without_sidecar_still_loads(checkpoint, caplog):
    checksum_path(checkpoint).unlink()
    with caplog.at_level(logging.INFO, logger="sril_trl.modules.checkpoint"):
        assert load_policy(checkpoint).task == "transfer_cube"
    assert "no checksum sidecar" in caplog.text


# -- env and transform checks --------------------------------------------------------------------------


def test_env_rejects_actions_float32_cannot_hold_and_non_float_actions():
    from sril_trl.envs import make_env

    env = make_env("transfer_cube", obs="state", seed=0, max_steps=5)
    td = env.reset()
    big = torch.zeros(14, dtype=torch.float64)
    big[3] = 1e300
    with pytest.raises(ValueError, match=r"non-finite values \(or values beyond the float32 range\)"):
        env.step(td.clone().set("action", big))
    for dtype in (torch.bool, torch.int64):
        with pytest.raises(TypeError, match=rf"'action' must be a floating-point tensor \(float32\), got {dtype}"):
            env.step(td.clone().set("action", torch.zeros(14, dtype=dtype)))
    assert torch.isfinite(env.step(td.clone().set("action", torch.zeros(14)))["next", "observation", "last_action"]).all()


def test_offload_reports_overflowing_rows():
    from torchrl.envs import TransformedEnv

    from sril_trl.envs import make_env
    from sril_trl.transforms import SRILOffload

    env = TransformedEnv(make_env("transfer_cube", obs="state", seed=0, max_steps=5), SRILOffload(4))
    td = env.reset()
    with pytest.raises(ValueError, match=r"overflows torch.float32 \(finite values up to 3e\+38\) in env rows \[0\]"):
        env.step(td.set(("vla_action", "chunk"), torch.full((4, 14), 3e38)))


def test_policy_module_does_not_import_diffusion():
    import ast

    import sril_trl.modules.policy as policy_module

    tree = ast.parse(Path(policy_module.__file__).read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    names += [a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names]
    assert not [n for n in names if "diffusion" in n]


def fake_expert(task, seed, *, episode=0, **kwargs):
    """sril_trl.envs.run_expert without the simulator: a short synthetic episode (seed 1 fails)."""
    return synthetic_dataset([6], seed=seed).set("episode", torch.full((6,), episode)), seed != 1


def test_a_full_disk_while_recording_keeps_the_episodes_and_releases_the_lock(tmp_path, monkeypatch):
    import sril_trl.envs
    from sril_trl.data import record_demos

    out = tmp_path / "cube"
    monkeypatch.setattr(sril_trl.envs, "run_expert", fake_expert)
    leaves = len(list(synthetic_dataset([6]).keys(include_nested=True, leaves_only=True)))
    _fail_after(monkeypatch, os, "posix_fallocate", leaves + 3)  # the second kept episode does not fit
    with pytest.raises(OSError) as err:
        record_demos("transfer_cube", 3, out, progress=False)
    partial = tmp_path / "cube.partial"
    assert str(err.value) == (f"cannot write episode {partial}/ep_00001: No space left on device; the partial episode "
                              f"was removed; {partial} keeps the 1 episode(s) recorded so far: free some space and run "
                              "the same command to resume")
    assert sorted(p.name for p in partial.iterdir()) == ["ep_00000", "progress.json"]
    assert not lock_path(out).exists() and not out.exists()
    real = monkeypatch.undo() or os.posix_fallocate
    monkeypatch.setattr(sril_trl.envs, "run_expert", fake_expert)
    # the last episode fits, the dataset (written into .cube.ID.writing) does not
    monkeypatch.setattr(os, "posix_fallocate", lambda fd, *a: _enospc() if ".writing" in os.readlink(
        f"/proc/self/fd/{fd}") else real(fd, *a))
    with pytest.raises(OSError, match=rf"^cannot write the dataset {re.escape(str(out))}: No space left on device; "
                                      rf"the partial files were removed; {re.escape(str(partial))} keeps the 3 "):
        record_demos("transfer_cube", 3, out, progress=False)
    monkeypatch.undo()
    monkeypatch.setattr(sril_trl.envs, "run_expert", fake_expert)
    meta = record_demos("transfer_cube", 3, out, progress=False)  # resumes
    assert meta["seeds"] == [0, 2, 3] and verify_dataset(out)["checksums"] == "ok"
    assert not partial.exists() and not lock_path(out).exists() and _siblings(out) == []


def test_a_full_disk_while_training_is_one_error_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    import sril_trl.modules.checkpoint as checkpoint_module

    run = tmp_path / "run"
    train(TrainConfig(data=synthetic_dataset([8, 9, 7]), out=str(run), **TINY))

    def full_open(file, mode="r", *args, **kwargs):  # the checkpoint's bytes do not fit (torch.save's writes)
        f = open(file, mode, *args, **kwargs)
        if Path(file).name.startswith(".checkpoint.pt.tmp"):
            f.write = _enospc
        return f

    monkeypatch.setattr(checkpoint_module, "open", full_open, raising=False)
    with pytest.raises(OSError) as err:
        train(TrainConfig(data=synthetic_dataset([8, 9, 7]), out=str(run), resume=True, **{**TINY, "steps": 4}))
    assert str(err.value) == (f"cannot write {run}/checkpoint.pt: No space left on device; the partial file was "
                              "removed and the previous checkpoint.pt is kept")
    assert load_checkpoint(run)["step"] == 2 and not lock_path(run).exists()
    assert not [p.name for p in run.iterdir() if ".tmp" in p.name]
    monkeypatch.setattr(os, "fsync", _enospc)  # log.json, config.json: atomic_write_json
    with pytest.raises(OSError, match=rf"^cannot write {re.escape(str(run))}/config.json: No space left on device; "
                                      "the partial file was removed and the previous config.json is kept$"):
        train(TrainConfig(data=synthetic_dataset([8, 9, 7]), out=str(run), resume=True, **{**TINY, "steps": 4}))
    assert not [p.name for p in run.iterdir() if ".tmp" in p.name] and not lock_path(run).exists()
