"""Evaluation metrics, the eval loop and a tiny end-to-end Table I bench."""
from __future__ import annotations

import json
import math
import shutil

import pytest
import torch

from sril_trl.envs import TASKS
from sril_trl.evaluation import EpisodeResult, aggregate, evaluate, loop_time, wilson_interval
from sril_trl.evaluation.bench import BenchConfig, markdown_table, run_bench
from sril_trl.modules import make_policy
from sril_trl.versions import software_versions


def test_loop_time_waits_for_slow_inference_only():
    # 3 outer steps: 5 ms call (1 step), 50 ms call + 4 offloaded steps, 30 ms call (1 step)
    assert loop_time([0.005, 0.05, 0.03], [1, 5, 1], dt=0.02) == pytest.approx(0.02 + (0.05 + 4 * 0.02) + 0.03)
    with pytest.raises(ValueError, match="same length"):
        loop_time([0.1], [1, 2])
    with pytest.raises(ValueError, match="at least one control step"):
        loop_time([0.1], [0])


def test_wilson_interval_against_hand_values():
    # p = 0.5, n = 10: centre 0.5, half = 1.96 * sqrt(0.025 + 0.009604) / 1.38416
    half = 1.96 * math.sqrt(0.25 / 10 + 1.96**2 / 400) / (1 + 1.96**2 / 10)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.5 - half) and hi == pytest.approx(0.5 + half)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def _result(seed, success, stage, steps=100, calls=100, loop=2.0):
    return EpisodeResult(seed, success, stage, steps, calls, steps - calls, calls, 1.0, loop)


def test_aggregate_stage_columns_and_costs_over_successes():
    results = [_result(0, True, 4, steps=200, calls=50, loop=4.0), _result(1, False, 2, steps=400),
               _result(2, False, 1), _result(3, True, 4, steps=100, calls=30, loop=2.0)]
    s = aggregate(results, TASKS["transfer_cube"].columns)
    assert s["stage_rates"] == {"Lift": 0.75, "Transfer": 0.5}
    assert s["success_rate"] == 0.5 and s["successes"] == 2
    assert s["steps_mean"] == 150 and s["robot_time_s"] == pytest.approx(3.0)
    assert s["loop_time_s"] == 3.0 and s["policy_calls_mean"] == 40
    nothing = aggregate([_result(0, False, 0)], TASKS["transfer_cube"].columns)
    assert nothing["steps_mean"] is None and nothing["success_rate"] == 0.0


def tiny_policy(preset="act"):
    torch.manual_seed(0)  # an untrained policy's random actions may trip the physics: fix them
    return make_policy(preset, chunk_size=5, d_model=16, nheads=2, enc_layers=1, task="transfer_cube").eval()


def test_evaluate_counts_calls_per_variant():
    policy = tiny_policy()
    chunk = evaluate(policy, "transfer_cube", "act_chunk", episodes=2, max_steps=12, progress=False)
    te = evaluate(policy, "transfer_cube", "act_te", episodes=1, max_steps=12, progress=False)
    never = evaluate(policy, "transfer_cube", "sril", episodes=1, max_steps=12, progress=False, cot=1.0)
    for report, calls in ((chunk, 3), (te, 12), (never, 12)):  # act_chunk: ceil(12 / 5) calls
        ep = report["episodes"][0]
        assert ep["control_steps"] == 12 and ep["policy_calls"] == calls
        assert ep["loop_time_s"] >= 12 * 0.02 - 1e-9
    assert chunk["seeds"] == [100_000, 100_001] and chunk["max_steps"] == 12  # the limit it ran under
    assert [e["seed"] for e in chunk["episodes"]] == [100_000, 100_001]
    # the same policy, seeds and steps: sril that never offloads executes exactly act_te's actions
    assert never["episodes"][0]["max_stage"] == te["episodes"][0]["max_stage"]
    # what ran: the weights (a cache is reused for these only) and the simulator's version
    import mujoco

    from sril_trl.distributed import fingerprint

    assert chunk["weights_sha256"] == fingerprint(policy) and chunk["software"]["mujoco"] == mujoco.__version__


def test_evaluate_refuses_a_policy_of_another_task():
    policy = make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1, task="bimanual_insertion")
    with pytest.raises(ValueError, match="trained for task 'bimanual_insertion', not 'transfer_cube'"):
        evaluate(policy, "transfer_cube", "act_te", episodes=1, progress=False)
    with pytest.raises(ValueError, match="unknown variant"):
        evaluate(tiny_policy(), "transfer_cube", "fast", episodes=1, progress=False)


def test_a_failing_episode_does_not_end_the_evaluation(monkeypatch):
    policy = tiny_policy()
    calls = {"n": 0}
    forward = type(policy).forward

    def flaky(self, td, *args, **kwargs):
        calls["n"] += 1
        out = forward(self, td, *args, **kwargs)
        if calls["n"] == 1:  # the first episode's first call returns NaN actions
            out["vla_action", "chunk"] = torch.full_like(out["vla_action", "chunk"], float("nan"))
        return out

    monkeypatch.setattr(type(policy), "forward", flaky)
    report = evaluate(policy, "transfer_cube", "act_chunk", episodes=2, max_steps=10, progress=False)
    first, second = report["episodes"]
    assert first["fault"] and not first["success"] and "contains NaN/inf" in first["error"]
    # the next episode runs normally (its own outcome, a fault included, is the policy's business)
    assert second["error"] is None and second["policy_calls"] >= 1 and second["seed"] == 100_001
    assert report["summary"]["errors"] == 1


def test_tiny_bench_writes_the_schema(tmp_path):
    cfg = BenchConfig(name="tiny", tasks=["transfer_cube"], train_seeds=[0], demos=2, episodes=2, steps=3,
                      batch_size=4, chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1},
                      root=str(tmp_path / "results"), cache=str(tmp_path / "cache"),
                      task_offload={"transfer_cube": {"cot": 0.5}})
    summary = run_bench(cfg, command="sril bench --name tiny")
    out = tmp_path / "results" / "tiny"
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["command"] == "sril bench --name tiny" and on_disk["rows"] == json.loads(json.dumps(summary["rows"]))
    assert [r["variant"] for r in on_disk["rows"]] == ["act_chunk", "act_te", "sril_no_sil", "sril"]
    for row in on_disk["rows"]:
        for key in ("task", "variant", "train_seed", "episodes", "success_rate", "stage_rates", "steps_mean",
                    "robot_time_s", "loop_time_s", "wall_s", "policy_calls_mean"):
            assert key in row, key
        assert set(row["stage_rates"]) == {"Lift", "Transfer"} and row["episodes"] == 2
    assert on_disk["rows"][-1]["offload"]["cot"] == 0.5  # the per-task offload settings reach the sril row
    assert {r["mujoco"] for r in on_disk["rows"]} == {software_versions()["mujoco"]}  # what each row ran on
    table = (out / "table.md").read_text()
    assert "| ACT (No Integration) |" in table and "| SRIL |" in table
    assert table.count("\n| ") >= 5 and (out / "speed.png").exists()
    # resumable: a second run reuses every cached result
    again = run_bench(cfg, command="sril bench --name tiny")
    assert json.loads(json.dumps(again["rows"])) == on_disk["rows"]
    assert "### transfer_cube" in markdown_table(again)
    # with the cache gone, a task whose evaluations are all there is read back: nothing is recorded or trained
    shutil.rmtree(tmp_path / "cache")
    assert json.loads(json.dumps(run_bench(cfg)["rows"])) == on_disk["rows"]
    assert not (tmp_path / "cache" / "tiny").exists()
    # a row without its evaluation needs the task's pipeline again
    more = BenchConfig(**{**cfg.__dict__, "variants": ["act_te", "sril_act"]})
    rows = run_bench(more)["rows"]
    assert [r["variant"] for r in rows] == ["act_te", "sril_act"] and rows[0] == on_disk["rows"][1]
    assert (tmp_path / "cache" / "tiny" / "runs" / "transfer_cube" / "act_spam_s0" / "done.json").exists()


def test_bench_reuses_an_evaluation_only_with_its_settings(tmp_path, monkeypatch):
    from sril_trl.evaluation import api
    from sril_trl.evaluation.store import SETTINGS_KEY

    cfg = BenchConfig(name="cache", tasks=["transfer_cube"], variants=["act_te"], train_seeds=[0], demos=2,
                      episodes=1, max_steps=8, steps=2, batch_size=4, chunk_size=5, d_model=16,
                      policy={"nheads": 2, "enc_layers": 1}, root=str(tmp_path / "results"),
                      cache=str(tmp_path / "cache"))
    path = tmp_path / "results" / "cache" / "evals" / "transfer_cube" / "act_te_s0.json"
    assert run_bench(cfg)["rows"][0]["episodes"] == 1
    assert json.loads(path.read_text())[SETTINGS_KEY]["episodes"] == 1
    # other settings: evaluated again (not reused because the file exists), the file overwritten
    more = BenchConfig(**{**cfg.__dict__, "episodes": 2})
    assert run_bench(more)["rows"][0]["episodes"] == 2
    assert json.loads(path.read_text())[SETTINGS_KEY]["episodes"] == 2
    # a JSON from before the bench recorded its settings is reused when what it records agrees ...
    report = json.loads(path.read_text())
    del report[SETTINGS_KEY]
    path.write_text(json.dumps(report))
    with monkeypatch.context() as patch:
        patch.setattr(api, "evaluate", lambda *a, **k: pytest.fail("a cached evaluation was redone"))
        assert run_bench(more)["rows"][0]["episodes"] == 2
    # ... and evaluated again when it does not (two episodes recorded, one asked for)
    assert run_bench(cfg)["rows"][0]["episodes"] == 1
    assert json.loads(path.read_text())[SETTINGS_KEY]["episodes"] == 1
    # another training seed under the same name adds its rows beside seed 0's
    seed1 = run_bench(BenchConfig(**{**cfg.__dict__, "train_seeds": [1]}), command="sril bench --train-seeds 1")
    assert [(r["variant"], r["train_seed"]) for r in seed1["rows"]] == [("act_te", 0), ("act_te", 1)]
    assert seed1["config"]["train_seeds"] == [0, 1]
    assert seed1["other_tasks_from"] == [{"command": "", "tasks": ["transfer_cube"], "train_seeds": [0]}]


def test_bench_evaluates_again_when_the_checkpoint_at_its_path_has_other_weights(tmp_path, monkeypatch, caplog):
    """A cache outlives its checkpoint (results are committed, checkpoints are not): a checkpoint trained again
    at the same path is reused only when its weights are those the cached evaluation ran."""
    from sril_trl.distributed import fingerprint
    from sril_trl.evaluation import api
    from sril_trl.evaluation.store import WEIGHTS_KEY
    from sril_trl.modules import load_checkpoint, load_policy, save_checkpoint

    cfg = BenchConfig(name="weights", tasks=["transfer_cube"], variants=["act_te"], train_seeds=[0], demos=2,
                      episodes=1, max_steps=8, steps=2, batch_size=4, chunk_size=5, d_model=16,
                      policy={"nheads": 2, "enc_layers": 1}, root=str(tmp_path / "results"),
                      cache=str(tmp_path / "cache"))
    path = tmp_path / "results" / "weights" / "evals" / "transfer_cube" / "act_te_s0.json"
    run = tmp_path / "cache" / "weights" / "runs" / "transfer_cube" / "act_s0"
    run_bench(cfg)
    first = json.loads(path.read_text())[WEIGHTS_KEY]
    assert first == fingerprint(load_policy(run))
    with monkeypatch.context() as patch:  # the same weights: reused
        patch.setattr(api, "evaluate", lambda *a, **k: pytest.fail("a cached evaluation was redone"))
        run_bench(cfg)
    checkpoint = load_checkpoint(run / "checkpoint.pt")
    name = next(name for name, _ in load_policy(run).named_parameters())
    checkpoint["state_dict"][name] = checkpoint["state_dict"][name] + 1.0
    save_checkpoint(checkpoint, run / "checkpoint.pt")
    second = fingerprint(load_policy(run))
    with caplog.at_level("WARNING"):
        run_bench(cfg)
    assert f"act_te_s0.json was made with other settings (weights: {first[:12]!r} -> {second[:12]!r}); " \
           "evaluating it again" in caplog.text
    assert json.loads(path.read_text())[WEIGHTS_KEY] == second


def test_bench_trains_the_diffusion_rows_with_their_own_settings(tmp_path):
    cfg = BenchConfig(name="dp", tasks=["transfer_cube"], train_seeds=[0], demos=2, episodes=1, steps=3,
                      batch_size=4, chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1},
                      variants=["diffusion", "diffusion_te", "diffusion_sril"],
                      diffusion={"steps": 2, "batch_size": 2, "policy": {"dec_layers": 1, "inference_steps": 2}},
                      root=str(tmp_path / "results"), cache=str(tmp_path / "cache"))
    summary = run_bench(cfg)
    assert [(r["variant"], r["offload"]["mode"]) for r in summary["rows"]] == [
        ("diffusion", "act_chunk"), ("diffusion_te", "act_te"), ("diffusion_sril", "sril")]
    ckpt = torch.load(tmp_path / "cache" / "dp" / "runs" / "transfer_cube" / "diffusion_s0" / "checkpoint.pt",
                      weights_only=False)
    assert ckpt["train_config"]["steps"] == 2 and ckpt["train_config"]["batch_size"] == 2
    assert (ckpt["config"]["dec_layers"], ckpt["config"]["inference_steps"], ckpt["config"]["nheads"]) == (1, 2, 2)
    report = json.loads((tmp_path / "results" / "dp" / "evals" / "transfer_cube" / "diffusion_sril_s0.json").read_text())
    assert report["policy"]["sampler"] == "ddpm" and report["policy"]["inference_steps"] == 2
    table = markdown_table(summary)
    assert "| Diffusion Policy (TE) |" in table and "| Diffusion Policy + offloading |" in table
    bad = BenchConfig(**{**cfg.__dict__, "name": "bad", "diffusion": {"stepz": 2}})
    with pytest.raises(ValueError, match=r"BenchConfig.diffusion: unknown training settings \['stepz'\]"):
        run_bench(bad)


def test_sril_demo_runs_its_bench_at_tiny_size(tmp_path, capsys):
    """`make demo` is `sril demo`: the same command at tiny size prints its Table I rows."""
    from sril_trl.cli import main
    from sril_trl.launcher import available_processes

    assert main(["demo", "--out", str(tmp_path), "--demos", "2", "--steps", "2", "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    for row in ("| ACT [stock] |", "| ACT [high] |", "| SRIL (ACT net) [stride3, high] |",
                "| SRIL (ACT net, W/O SIL) [stride3, high] |"):
        assert row in out, row
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    rows = summary["rows"]
    # two processes where two cores are: checkpoints side by side, evaluations sharded
    assert summary["config"]["train_jobs"] == summary["config"]["workers"] == min(2, available_processes())
    assert {(r["variant"], r["downsample"], r["gains"]) for r in rows} == {
        ("act_chunk", "none", "stock"), ("act_chunk", "none", "high"), ("act_te", "none", "stock"),
        ("act_te", "none", "high"), ("sril_act_no_sil", "stride3", "high"), ("sril_act", "stride3", "high")}
