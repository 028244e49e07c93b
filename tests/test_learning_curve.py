"""benchmarks/learning_curve.py at tiny size: one training keeps its points, each point is evaluated once."""
import json

import pytest
from benchmark_scripts import load_benchmark


def _curve():
    return load_benchmark("learning_curve")


def test_choice_is_the_cheapest_point_near_the_best():
    choose = _curve().choose
    rows = [dict(config=c, demos=d, step=s, success_rate=p) for c, d, s, p in [
        ("small", 50, 3000, 0.30), ("small", 50, 10000, 0.62), ("small", 50, 30000, 0.66),
        ("large", 50, 10000, 0.70), ("small", 100, 3000, 0.69)]]
    # best 70%: within 5 points are small/50/30000 (66%), large/50/10000 and small/100/3000; fewest demos first
    assert choose(rows, 5.0) == {"config": "small", "demos": 50, "step": 30000, "success_rate": 0.66,
                                 "best_success_rate": 0.70}
    assert choose(rows, 10.0)["step"] == 10000 and choose(rows, 0.0)["config"] == "large"


def test_smoke_run_trains_once_and_caches(tmp_path, monkeypatch):
    curve = _curve()
    argv = ["--smoke", "--tasks", "transfer_cube", "--work", str(tmp_path / "work"), "--out", str(tmp_path / "out")]
    assert curve.main(argv) == 0
    run = tmp_path / "work" / "runs" / "transfer_cube" / "act_tiny_d2_s0"
    assert (run / "steps" / "2" / "checkpoint.pt").exists() and (run / "done.json").exists()
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [(r["step"], r["episodes"], r["max_steps"]) for r in summary["rows"]] == [(2, 1, 10), (4, 1, 10)]
    assert summary["chosen"]["transfer_cube"]["step"] in (2, 4) and (tmp_path / "out" / "transfer_cube.png").exists()
    evals = tmp_path / "out" / "evals" / "transfer_cube"
    assert sorted(p.name for p in evals.iterdir()) == ["act_te_tiny_d2_s0_2.json", "act_te_tiny_d2_s0_4.json"]
    # a second run trains and evaluates nothing, and keeps one row per point
    import sril_trl.evaluation.api as api
    import sril_trl.train as train

    monkeypatch.setattr(api, "evaluate", lambda *a, **k: pytest.fail("a cached point was evaluated again"))
    monkeypatch.setattr(train, "train", lambda *a, **k: pytest.fail("a finished curve was trained again"))
    assert curve.main(argv) == 0
    again = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert again["rows"] == summary["rows"] and len(again["commands"]) == 1


def test_saved_only_evaluates_the_kept_points_of_an_unfinished_training(tmp_path):
    curve = _curve()
    run = tmp_path / "work" / "runs" / "transfer_cube" / "act_tiny_d2_s0"
    assert curve.saved_points(run, [2, 4, 8]) == []
    (run / "steps" / "4").mkdir(parents=True)
    (run / "steps" / "4" / "checkpoint.pt").write_bytes(b"")
    assert curve.saved_points(run, [2, 4, 8]) == [4]  # 2 not kept yet (or lost), 8 not trained yet
    (run / "done.json").write_text("{}")
    assert curve.saved_points(run, [2, 4, 8]) == [4, 8]
    # nothing kept: --saved-only trains nothing and writes a summary without rows
    argv = ["--smoke", "--saved-only", "--tasks", "transfer_cube", "--work", str(tmp_path / "w2"),
            "--out", str(tmp_path / "out")]
    assert curve.main(argv) == 0
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["rows"] == []
    assert not (tmp_path / "w2").exists()


def test_fast_recipe_curve_trains_on_the_accelerated_recording_and_keeps_its_own_choice(tmp_path):
    curve = _curve()
    work, out = tmp_path / "work", tmp_path / "out"
    base = ["--smoke", "--tasks", "transfer_cube", "--work", str(work), "--out", str(out)]
    assert curve.main(base) == 0
    assert curve.main([*base, "--downsample", "stride2", "--gains", "high"]) == 0
    data = json.loads((work / "data" / "transfer_cube_2_stride2" / "meta.json").read_text())
    assert data["observations"]["source"] == "recorded" and data["downsample"]["params"]["stride"] == 2
    run = work / "runs" / "transfer_cube" / "act_tiny_d2_stride2_s0"
    assert json.loads((run / "config.json").read_text())["data"] == str(work / "data" / "transfer_cube_2_stride2")
    summary = json.loads((out / "summary.json").read_text())
    assert [(r["data"], r["gains"], r["step"]) for r in summary["rows"]] == [
        ("raw", "stock", 2), ("raw", "stock", 4), ("stride2 recorded", "high", 2), ("stride2 recorded", "high", 4)]
    assert sorted(summary["chosen"]) == ["transfer_cube", "transfer_cube [stride2 recorded, on high]"]
    evals = sorted(p.name for p in (out / "evals" / "transfer_cube").iterdir())
    assert evals[-2:] == ["act_te_tiny_d2_stride2_s0_2_on_high.json", "act_te_tiny_d2_stride2_s0_4_on_high.json"]
    assert json.loads((out / "evals" / "transfer_cube" / evals[-1]).read_text())["gains"]["name"] == "high"
    assert "| transfer_cube | stride2 recorded | high | tiny | 2 | 4 |" in (out / "table.md").read_text()


def test_rows_written_before_the_fast_recipe_curves_belong_to_their_task():
    group = _curve().curve_group
    assert group({"task": "bimanual_stack"}) == "bimanual_stack"
    assert group({"task": "bimanual_stack", "data": "raw", "gains": "stock"}) == "bimanual_stack"
    assert group({"task": "t", "data": "stride3 re-simulated (firm)", "gains": "firm"}) == \
        "t [stride3 re-simulated (firm), on firm]"


@pytest.mark.parametrize("argv, message", [
    (["--resimulate", "firm"], "--resimulate needs --downsample (the raw demos are the expert's own recording)"),
    (["--downsample", "strid3"], "unknown demo acceleration 'strid3'"),
    (["--downsample", "stride3", "--gains", "bogus"], "unknown gains preset 'bogus'"),
])
def test_bad_curve_arguments_fail_in_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        _curve().parse_args(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err
