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
