"""torch.distributed: 2-rank DDP training (one writer, equal replicas, averaged gradients, resume on any number
of ranks), sharded evaluation equal to the serial one episode by episode, and the launch errors."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
from pathlib import Path

import pytest
import torch

from sril_trl import distributed, keys, launcher
from sril_trl.data.synthetic import synthetic_dataset
from sril_trl.errors import DistributedError
from sril_trl.evaluation import evaluate
from sril_trl.modules import compute_stats, load_checkpoint, load_policy, make_loss, make_policy, total_loss
from sril_trl.modules.normalization import STATE_KEYS, TARGET_KEYS
from sril_trl.train import ChunkDataset, TrainConfig, train

TINY = dict(steps=3, batch_size=4, chunk_size=4, d_model=16, lr=1e-3, policy={"nheads": 2, "enc_layers": 1},
            eval_every=2, ckpt_every=1, log_every=1, progress=False)
CORES = len(os.sched_getaffinity(0))


def tiny_data():
    return synthetic_dataset([14, 16, 12], seed=5)


def _train_rank(cfg: TrainConfig, record_dir: str) -> str:
    """One rank: train, recording every file this rank writes, and this rank's final weights."""
    import sril_trl.train as train_module

    me = distributed.rank()
    writes = []
    save, write_json = train_module.save_checkpoint, train_module.atomic_write_json
    train_module.save_checkpoint = lambda ckpt, path: (writes.append(Path(path).name), save(ckpt, path))[1]
    train_module.atomic_write_json = lambda obj, path: (writes.append(Path(path).name), write_json(obj, path))[1]
    try:
        path = train(cfg)
    finally:
        train_module.save_checkpoint, train_module.atomic_write_json = save, write_json
    Path(record_dir, f"rank{me}.json").write_text(json.dumps({"writes": writes, "world": distributed.world_size()}))
    return str(path)


def _weights_rank(cfg: TrainConfig, record_dir: str) -> None:
    """One rank: train and save this rank's final state dict (to compare with uninterrupted runs)."""
    import sril_trl.train as train_module

    grabbed = {}
    make = train_module.make_policy
    train_module.make_policy = lambda *a, **k: grabbed.setdefault("policy", make(*a, **k))
    try:
        train(cfg)
    finally:
        train_module.make_policy = make
    torch.save(grabbed["policy"].state_dict(), Path(record_dir, f"weights{distributed.rank()}.pt"))


def test_two_ranks_train_with_one_writer_equal_replicas_and_resume_on_one(tmp_path):
    run, record = tmp_path / "run", tmp_path / "record"
    record.mkdir()
    cfg = TrainConfig(data=tiny_data(), preset="act", out=str(run), **TINY)
    assert launcher.launch(_train_rank, cfg, str(record), nproc=2, start_method="fork") == str(run / "checkpoint.pt")
    ranks = [json.loads((record / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["world"] == ranks[1]["world"] == 2
    assert ranks[1]["writes"] == []  # rank 0 alone writes the run directory
    assert {"checkpoint.pt", "best.pt", "log.json", "config.json"} <= set(ranks[0]["writes"])
    log = json.loads((run / "log.json").read_text())
    assert log["distributed"] == {"world_size": 2, "backend": "gloo", "batch_size_per_rank": 4,
                                  "effective_batch_size": 8}
    # the replicas' weights after every step (ckpt_every=1), and the saved weights are those replicas
    assert [e["step"] for e in log["replicas"]] == [1, 2, 3]
    assert all(e["sha256"][0] == e["sha256"][1] for e in log["replicas"])
    assert distributed.fingerprint(load_policy(run)) == log["replicas"][-1]["sha256"][0]
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["step"] == 3 and ckpt["world_size"] == 2 and len(ckpt["rng"]["ranks"]) == 1
    assert not torch.equal(ckpt["rng"]["sampler"], ckpt["rng"]["ranks"][0]["sampler"])  # own batch streams
    # a single-process resume continues the run (rank 0's streams)
    train(TrainConfig(data=tiny_data(), preset="act", out=str(run), **{**TINY, "steps": 5}, resume=True))
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 5
    assert [e["step"] for e in json.loads((run / "log.json").read_text())["train"]] == [1, 2, 3, 4, 5]


def _nan_loss_on_rank_1(cfg: TrainConfig) -> None:
    """One rank: train, rank 1's loss turning NaN at its 2nd training step."""
    import sril_trl.train as train_module

    real, steps = train_module.total_loss, []

    def total(td):
        loss = real(td)
        if torch.is_grad_enabled():  # a training step, not validation
            steps.append(1)
            if distributed.rank() == 1 and len(steps) == 2:
                return loss * float("nan")
        return loss

    train_module.total_loss = total
    try:
        train(cfg)
    finally:
        train_module.total_loss = real


def test_a_non_finite_loss_on_one_rank_stops_every_rank_at_that_step(tmp_path):
    from sril_trl.errors import NonFiniteError

    cfg = TrainConfig(data=tiny_data(), preset="act", out=str(tmp_path / "run"), **TINY)
    with pytest.raises(NonFiniteError, match=r"gradient norm nan on rank [01] .* at step 2 of .*; stopped"):
        launcher.launch(_nan_loss_on_rank_1, cfg, nproc=2, start_method="fork")
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 1  # the NaN step was never applied


def test_a_two_rank_resume_is_the_uninterrupted_run_and_any_rank_count_resumes(tmp_path):
    def cfg(name, steps, **kw):
        return TrainConfig(data=tiny_data(), preset="sril", out=str(tmp_path / name), **{**TINY, "steps": steps}, **kw)

    whole, part = tmp_path / "whole", tmp_path / "part"
    whole.mkdir(), part.mkdir()
    launcher.launch(_weights_rank, cfg("a", 4), str(whole), nproc=2, start_method="fork")
    launcher.launch(_weights_rank, cfg("b", 2), str(part), nproc=2, start_method="fork")
    launcher.launch(_weights_rank, cfg("b", 4, resume=True), str(part), nproc=2, start_method="fork")
    for r in (0, 1):
        a, b = torch.load(whole / f"weights{r}.pt"), torch.load(part / f"weights{r}.pt")
        assert all(torch.equal(a[k], b[k]) for k in a)  # bit-exact, like a single-process resume
    # a single-process checkpoint resumed on two ranks: rank 1 starts a fresh stream, the run goes on
    train(cfg("c", 2))
    launcher.launch(_weights_rank, cfg("c", 3, resume=True), str(part), nproc=2, start_method="fork")
    assert load_checkpoint(tmp_path / "c" / "checkpoint.pt")["step"] == 3


def _gradients(preset: str) -> tuple[bool, bool]:
    """One rank: DDP gradients vs this rank's own (no DDP) on its own batch, gathered and averaged."""
    data = tiny_data()
    targets = [keys.ACTION_KEY, keys.ACTION_QVEL] if preset == "sril" else [keys.ACTION_KEY]
    torch.manual_seed(0)
    stats = compute_stats(data.select(*[k for k in (*TARGET_KEYS, *STATE_KEYS) if k in data.keys(True)]))
    policy = make_policy(preset, chunk_size=4, d_model=16, nheads=2, enc_layers=1, dropout=0.0, stats=stats)
    loss = make_loss(policy)
    ds = ChunkDataset(data, torch.arange(data.shape[0]), chunk_size=4, target_keys=targets, obs_keys=policy.in_keys)
    batch = ds.sample(4, torch.Generator().manual_seed(distributed.rank()))
    ddp = distributed.DataParallelLoss(loss, "cpu")  # before any backward through the loss, as train() does
    torch.manual_seed(7)  # the same latent / noise draws with and without DDP
    total_loss(loss(batch)).backward()  # this rank's own gradients (no forward through DDP: no reduction)
    local = [p.grad.clone() for p in policy.parameters()]
    policy.zero_grad()
    torch.manual_seed(7)
    total_loss(ddp(batch)).backward()
    mean = [torch.stack(g).mean(0) for g in zip(*distributed.all_gather(local))]
    averaged = all(torch.allclose(p.grad, m, atol=1e-6) for p, m in zip(policy.parameters(), mean))
    differ = any(not torch.allclose(g, m) for g, m in zip(local, mean))  # the ranks' batches differ
    return averaged, differ


@pytest.mark.parametrize("preset", ["sril", "act", "diffusion"])
def test_ddp_averages_the_ranks_gradients(preset):
    assert launcher.launch(_gradients, preset, nproc=2, start_method="fork") == (True, True)


def _policy():
    return make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1, task="transfer_cube").eval()


TIMINGS = ("wall_s", "loop_time_s")


def _without_timings(report):
    episodes = [{k: v for k, v in e.items() if k not in TIMINGS} for e in report["episodes"]]
    summary = {k: v for k, v in report["summary"].items() if k not in ("wall_s", "loop_time_s")}
    return {**report, "episodes": episodes, "summary": summary}


@pytest.mark.parametrize("variant", ["act_te", "sril"])
def test_sharded_evaluation_is_the_serial_one_episode_by_episode(variant):
    policy = _policy()
    kwargs = dict(episodes=5, seed=200, max_steps=12, progress=False)
    serial = evaluate(policy, "transfer_cube", variant, **kwargs)
    sharded = evaluate(policy, "transfer_cube", variant, workers=2, **kwargs)
    assert _without_timings(sharded) == _without_timings(serial)
    assert [e["seed"] for e in sharded["episodes"]] == list(range(200, 205))
    assert len({e["cor_mean"] for e in serial["episodes"]}) == 5  # the seeds matter: a real comparison


def test_sharded_evaluation_of_a_stochastic_policy_keeps_each_episodes_seed():
    policy = make_policy("diffusion", chunk_size=4, d_model=16, nheads=2, enc_layers=1, task="transfer_cube",
                         inference_steps=2).eval()
    kwargs = dict(episodes=3, seed=7, max_steps=8, progress=False)
    serial = evaluate(policy, "transfer_cube", "act_te", **kwargs)
    assert _without_timings(evaluate(policy, "transfer_cube", "act_te", workers=2, **kwargs)) == _without_timings(serial)


def test_sharding_start_methods_and_refusals(monkeypatch):
    from sril_trl.evaluation.sharded import start_method_for

    pixels = make_policy("act", obs="pixels", chunk_size=3, d_model=16, nheads=2, enc_layers=1, image_size=(24, 32))
    assert start_method_for(_policy()) == "fork"  # renders nothing
    assert start_method_for(_policy(), video="ep.mp4") == start_method_for(pixels) == "spawn"
    with pytest.raises(DistributedError) as err:
        evaluate(_policy(), "transfer_cube", "act_te", episodes=2, workers=CORES + 1, progress=False)
    assert str(err.value) == (f"workers {CORES + 1} exceeds the {CORES} CPU cores this process may use; use at "
                              f"most {CORES} (one single-threaded process per core)")
    monkeypatch.setenv("WORLD_SIZE", "4")
    with pytest.raises(DistributedError, match="^workers=2 inside a torch.distributed job: the evaluation already "
                                               "shards over its 4 ranks; leave workers at 1$"):
        evaluate(_policy(), "transfer_cube", "act_te", episodes=2, workers=2, progress=False)


def _fails_on_rank_one(message: str) -> int:
    if distributed.rank() == 1:
        raise FileNotFoundError(message)
    distributed.barrier()  # waits for rank 1, which never comes: the launcher stops this rank
    return 0


def test_launch_reraises_the_failing_ranks_error():
    handlers = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    with pytest.raises(FileNotFoundError, match="^no such demo$"):
        launcher.launch(_fails_on_rank_one, "no such demo", nproc=2, start_method="fork")
    # the elastic agent's signal handlers are gone: Ctrl-C is a KeyboardInterrupt again
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("rank", [0, 1])
def test_a_failed_rendezvous_is_one_clear_error(monkeypatch, rank):
    port = _free_port()
    for name, value in {"WORLD_SIZE": "2", "RANK": str(rank), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port),
                        distributed.RENDEZVOUS_TIMEOUT_ENV: "0.5"}.items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("TORCHELASTIC_USE_AGENT_STORE", raising=False)
    with pytest.raises(DistributedError) as err:
        with distributed.process_group("cpu"):
            pass
    assert str(err.value) == (
        f"rendezvous failed: rank {rank} of 2 could not meet the other ranks at 127.0.0.1:{port} within 0.5 s; "
        "start every rank with the same endpoint (torchrun --rdzv-endpoint or MASTER_ADDR/MASTER_PORT), reachable "
        "from every node and not used by another job (SRIL_RENDEZVOUS_TIMEOUT sets the wait)")
    assert not distributed.is_initialized()


def test_sril_train_nproc_launches_itself_without_the_flag(monkeypatch, tmp_path, capsys):
    from sril_trl.cli import main
    from sril_trl.data import save_demos

    demos = tmp_path / "demos"
    save_demos(tiny_data(), demos, {"task": "transfer_cube", "obs": "state"})
    launched = {}
    monkeypatch.setattr(launcher, "launch_command",
                        lambda argv, nproc, device: launched.update(argv=argv, nproc=nproc, device=device) or 0)
    argv = ["--threads", "1", "train", "--data", str(demos), "--nproc", "2", "--steps", "3", "--out", str(tmp_path / "r")]
    assert main(argv) == 0
    assert launched == {"argv": ["--threads", "1", "train", "--data", str(demos), "--steps", "3", "--out",
                                 str(tmp_path / "r")], "nproc": 2, "device": "cpu"}
    monkeypatch.undo()
    assert main(["train", "--data", str(demos), "--nproc", str(CORES + 1), "--out", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"sril train: --nproc {CORES + 1} exceeds the {CORES} CPU cores this process may use; use at most {CORES} "
        "(one single-threaded process per core)")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert main(["train", "--data", str(demos), "--nproc", "2", "--out", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "sril train [rank 1]: --nproc starts its own processes; under torchrun leave it out (--nproc-per-node "
        "sets them)")


def test_bench_evaluates_every_row_on_its_workers(tmp_path):
    from sril_trl.cli import build_parser
    from sril_trl.cli.bench import config_from_args
    from sril_trl.envs import ServoGains
    from sril_trl.evaluation.bench import _evaluate_row
    from sril_trl.modules import policy_checkpoint, save_checkpoint

    cfg = config_from_args(build_parser().parse_args(["bench", "--workers", "2", "--episodes", "2"]))
    assert cfg.workers == 2
    run = tmp_path / "run"
    save_checkpoint(policy_checkpoint(_policy()), run / "checkpoint.pt")
    rows = [_evaluate_row(c, "transfer_cube", "act_chunk", 0, run, ServoGains.resolve("stock"), tmp_path / f"{c.workers}.json")
            for c in (cfg, dataclasses.replace(cfg, workers=1))]
    assert _without_timings(rows[0]) == _without_timings(rows[1]) and rows[0]["summary"]["episodes"] == 2


def test_sril_eval_on_two_ranks_and_on_two_workers_writes_the_serial_report(tmp_path):
    from sril_trl.cli import main
    from sril_trl.modules import policy_checkpoint, save_checkpoint

    run = tmp_path / "run"
    save_checkpoint(policy_checkpoint(_policy()), run / "checkpoint.pt")
    argv = ["eval", "--run", str(run), "--task", "transfer_cube", "--variant", "act_te", "--episodes", "3",
            "--max-steps", "10", "--out"]
    assert main([*argv, str(tmp_path / "serial.json")]) == 0
    # as `torchrun --nproc-per-node 2 -m sril_trl -- eval ...`: every rank runs the command, rank 0 reports
    assert launcher.launch(main, [*argv, str(tmp_path / "ranks.json")], nproc=2, start_method="fork") == 0
    assert main([*argv, str(tmp_path / "workers.json"), "--workers", "2"]) == 0
    serial = _without_timings(json.loads((tmp_path / "serial.json").read_text()))
    for name in ("ranks", "workers"):
        assert _without_timings(json.loads((tmp_path / f"{name}.json").read_text())) == serial


# -- issue 28: a rank killed by a signal is named, with how it ended --------------------------------------


def _dies_or_waits(victim: int, survivor: str):
    """A sharded-evaluation rank: ``victim`` kills itself (SIGKILL) once the other rank is in a collective (or
    busy computing); the other waits in a barrier or sleeps."""
    import time

    def rank_fn(policy, task, variant, kwargs):
        if distributed.rank() == victim:
            time.sleep(0.5)
            os.kill(os.getpid(), signal.SIGKILL)
        if survivor == "barrier":
            distributed.barrier()
        else:
            time.sleep(60)  # stopped by the agent's SIGTERM at once, not after its 30 s grace period
    return rank_fn


@pytest.mark.parametrize("victim, survivor", [(1, "barrier"), (1, "busy"), (0, "barrier")])
def test_a_worker_killed_by_a_signal_is_one_error_naming_it_and_its_seeds(monkeypatch, victim, survivor):
    import time

    import sril_trl.evaluation.sharded as sharded

    monkeypatch.setattr(sharded, "_evaluate_rank", _dies_or_waits(victim, survivor))  # forked ranks inherit it
    seeds = "seeds 201, 203, 205" if victim == 1 else "seeds 200, 202, 204"
    start = time.monotonic()
    with pytest.raises(DistributedError) as err:
        evaluate(_policy(), "transfer_cube", "act_te", episodes=6, seed=200, workers=2, progress=False)
    # victim 0 is the store's host: worker 1 may crash in gloo's barrier once it is gone, and torch's agent then
    # lists only that crash; the launcher's exit watcher still names worker 0
    named = f"worker {victim} of 2 (3 episodes, {seeds}) was killed by SIGKILL"
    assert str(err.value) == f"{named}; the other worker was stopped and no report was written"
    assert time.monotonic() - start < 20


def _fake_agent(codes: dict, reports: dict):
    """torch's elastic_launch, as if the ranks had ended with ``codes`` (in the order the agent saw them), having
    written their pids and ``reports`` (rank -> (exit code of its lost peers, or None for an own error))."""
    import pickle

    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError, ProcessFailure

    def elastic_launch(config, entrypoint):
        def run(*args):
            folder = Path(os.environ[distributed.LAUNCH_DIR_ENV])
            for r in codes:
                (folder / f"rank{r}.pid").write_text(str(1000 + r))
            for r, lost in reports.items():
                (folder / f"rank{r}.pkl").write_bytes(pickle.dumps(
                    {"time": float(r), "error": RuntimeError("Connection closed by peer") if lost else
                     FileNotFoundError("no such file"), "lost": lost or {}}))
            raise ChildFailedError("sril_trl", {r: ProcessFailure(local_rank=r, pid=1000 + r, exitcode=c,
                                                                  error_file="/nonexistent") for r, c in codes.items()})
        return run
    return elastic_launch


@pytest.mark.parametrize("codes, reports, line", [
    # the agent saw rank 0 first (stopped by its SIGTERM), rank 1 died of SIGKILL: issue 28's probe
    ({0: -15, 1: -9}, {}, "sril train: rank 1 of 2 (pid 1001) was killed by SIGKILL; the other ranks were stopped"),
    # rank 0 lost its connection to rank 1, then ended quietly (exit 3): rank 1 is named
    ({0: 3, 1: -9}, {0: {1: -9}}, "sril train: rank 1 of 2 (pid 1001) was killed by SIGKILL; the other ranks were "
                                  "stopped"),
    ({1: -15, 0: -15}, {1: {0: None}}, "sril train: rank 0 of 2 (pid 1000) was killed by SIGTERM; the other ranks "
                                       "were stopped"),
    # rank 0 (the store's host) killed, rank 1 crashed in its collective and the agent saw that first: rank 0
    ({1: -11, 0: -9}, {}, "sril train: rank 0 of 2 (pid 1000) was killed by SIGKILL; the other ranks were stopped"),
    # a rank's own error, printed by it as one line (exit 2): nothing more
    ({1: 2, 0: -15}, {1: None}, None),
])
def test_sril_train_nproc_names_the_rank_that_died_first(monkeypatch, tmp_path, capsys, codes, reports, line):
    import torch.distributed.launcher.api as api

    from sril_trl.cli import main

    monkeypatch.setattr(api, "elastic_launch", _fake_agent(codes, reports))
    assert main(["train", "--data", str(tmp_path), "--nproc", "2", "--out", str(tmp_path / "r")]) == 2
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("sril")]
    assert lines == ([line] if line else [])
    assert distributed.LAUNCH_DIR_ENV not in os.environ


def test_first_failure_names_the_rank_the_watcher_saw_end_first_when_the_agent_lists_only_a_later_crash(tmp_path):
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError, ProcessFailure

    (tmp_path / "rank0.pid").write_text("1000")
    (tmp_path / "rank1.pid").write_text("1001")
    failure = ChildFailedError("sril_trl", {1: ProcessFailure(local_rank=1, pid=1001, exitcode=-11,
                                                              error_file="/nonexistent")})
    kind, err = launcher._first_failure(str(tmp_path), failure, 2, {0: -9, 1: -11})
    assert (kind, str(err)) == ("died", "rank 0 of 2 (pid 1000) was killed by SIGKILL; the other ranks were stopped")
    # without the watcher's record only the agent's crash is known
    kind, err = launcher._first_failure(str(tmp_path), failure, 2)
    assert str(err) == "rank 1 of 2 (pid 1001) was killed by SIGSEGV; the other ranks were stopped"


def test_the_exit_watcher_records_how_and_in_which_order_ranks_end_before_they_are_reaped(tmp_path):
    import subprocess
    import sys
    import time

    sleeper = subprocess.Popen(["sleep", "30"])
    quitter = subprocess.Popen([sys.executable, "-c", "import sys, time; time.sleep(0.5); sys.exit(3)"])
    (tmp_path / "rank1.pid").write_text(str(sleeper.pid))
    (tmp_path / "rank0.pid").write_text(str(quitter.pid))
    try:
        with launcher._ExitWatcher(str(tmp_path), 2) as watcher:
            sleeper.kill()  # not reaped until the end: a zombie, as a rank is until the agent joins it
            deadline = time.monotonic() + 10
            while len(watcher.ended) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
        assert list(watcher.ended.items()) == [(1, -signal.SIGKILL), (0, 3)]
    finally:
        sleeper.kill()
        quitter.kill()
        sleeper.wait()
        quitter.wait()
