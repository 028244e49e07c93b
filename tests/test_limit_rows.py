"""benchmarks/limit_rows.py: the rows of shorter limits from a long evaluation's episodes, by hand."""
import json

import pytest
from benchmark_scripts import load_benchmark

limit_rows = load_benchmark("limit_rows")


def report(steps_and_success, max_steps=650):
    return {"max_steps": max_steps,
            "episodes": [{"control_steps": s, "success": ok} for s, ok in steps_and_success]}


def test_rows_by_hand():
    a = report([(300, True), (420, True), (650, False), (500, True)])
    b = report([(390, True), (650, False)])
    table = limit_rows.rows({"s0": a, "s1": b}, [400, 650])
    assert [(r["limit"], r["successes"], r["episodes"]) for r in table] == [(400, 2, 6), (650, 4, 6)]
    assert table[0]["per_report"] == {"s0": 0.25, "s1": 0.5} and table[0]["steps_mean"] == 345
    assert table[1]["steps_mean"] == pytest.approx((300 + 420 + 500 + 390) / 4)


def test_a_longer_limit_than_the_evaluation_is_refused(tmp_path, capsys):
    path = tmp_path / "act_te_s0.json"
    path.write_text(json.dumps(report([(300, True)], max_steps=400)))
    assert limit_rows.main([str(path), "--limits", "400,650"]) == 2
    assert capsys.readouterr().err == ("limit_rows: act_te_s0 ran under a limit of 400 steps; it cannot give the row "
                                       "of 650\n")
    assert limit_rows.main([str(path), "--limits", "300,400"]) == 0
    assert "| 300 | 100% |" in capsys.readouterr().out
