"""benchmarks/budget_glance.py: both bars of issue 29 per task, from bench summaries, by hand."""
import json

import pytest
from benchmark_scripts import load_benchmark

glance = load_benchmark("budget_glance")


def row(task, variant, downsample, gains, seed, success, robot_time, stages):
    return {"task": task, "variant": variant, "downsample": downsample, "gains": gains, "train_seed": seed,
            "episodes": 50, "stage_rates": {stages[0]: 1.0, stages[1]: success}, "loop_time_s": robot_time,
            "robot_time_s": robot_time, "policy_calls_mean": 10.0, "train_data": "resimulated" if
            downsample != "none" else "raw", "train_gains": gains if downsample != "none" else "stock"}


def summary(steps, rows):
    return {"config": {"steps": steps}, "rows": rows}


TC, STACK = ("Lift", "Transfer"), ("Pick", "Stack")
SUMMARIES = {
    "fast_actnet": summary(3000, [
        row("transfer_cube", "act_te", "none", "stock", 0, 0.90, 4.0, TC),
        row("transfer_cube", "act_te", "none", "stock", 1, 0.94, 4.4, TC),
        row("transfer_cube", "sril_act", "stride3", "high", 0, 0.96, 1.4, TC),
        row("transfer_cube", "sril_act", "stride3", "high", 1, 0.92, 1.4, TC),
    ]),
    "budget30k": summary(30000, [
        row("bimanual_stack", "act_te", "none", "stock", 0, 0.76, 7.8, STACK),
        row("bimanual_stack", "act_te", "none", "stock", 1, 0.82, 8.0, STACK),
        row("bimanual_stack", "sril_act", "stride3", "firm", 0, 0.28, 2.5, STACK),
        row("bimanual_stack", "sril_act", "stride3", "firm", 1, 0.18, 2.5, STACK),
    ]),
}


def test_both_bars_by_hand():
    rows = glance.glance_rows(SUMMARIES)
    assert [r["task"] for r in rows] == ["transfer_cube", "bimanual_stack"]  # the paper's order, absent tasks left out
    tc, stack = rows
    # transfer cube: ACT (TE) (45 + 47) / 100, the fast row (48 + 46) / 100 in 1.4 s of (4.0 + 4.4) / 2
    assert (tc["act"], tc["fast_success"], tc["steps"], tc["seeds"]) == (0.92, 0.94, 3000, 2)
    assert tc["ratio"] == pytest.approx(1.4 / 4.2)
    assert tc["baseline_met"] and tc["fast_met"]  # 92% >= the paper's 94.33% - 10; 94% >= 92% - 3 at 0.33x
    # stack: 79% is more than 10 points under the paper's 92.59%; 23% is far under 79% - 3
    assert (stack["act"], stack["fast_success"], stack["steps"]) == (0.79, 0.23, 30000)
    assert not stack["baseline_met"] and not stack["fast_met"]
    table = glance.glance_table(rows)
    assert ("| Cube Transfer | 3000 | 92% | 85%-96% | 94% | yes | 94% | 88%-97% | 1.40 s / 4.20 s | 0.33x | yes | "
            "`fast_actnet` (stride3, high; 2 x 50 episodes) |") in table
    assert "The fast row meets its bar on 1 of 2 tasks; ACT (TE) is within 10 points" in table
    assert table.endswith("Not in the results yet: bimanual_extraction (`fast_new`), bimanual_insertion "
                          "(`fast_actnet`), transfer_restore (`budget30k`), bimanual_restore (`budget30k`).\n")


def test_the_time_bar_counts_too():
    slow = {name: summary(s["config"]["steps"], [dict(r) for r in s["rows"]]) for name, s in SUMMARIES.items()}
    for r in slow["fast_actnet"]["rows"]:
        if r["variant"] == "sril_act":
            r["robot_time_s"] = 1.5  # 1.5 / 4.2 = 0.357x: over 0.35x at equal success
    assert not glance.glance_rows(slow)[0]["fast_met"]


def test_a_missing_row_and_a_bad_source_are_one_line(tmp_path, capsys):
    folder = tmp_path / "budget30k"
    folder.mkdir()
    rows = [r for r in SUMMARIES["budget30k"]["rows"] if r["variant"] == "act_te"]
    (folder / "summary.json").write_text(json.dumps(summary(30000, rows)))
    assert glance.main(["--results", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == ("budget_glance: budget30k/summary.json has no ('sril_act', 'stride3', 'firm') "
                                       "row of bimanual_stack\n")
    assert glance.main(["--source", "stack=budget10k"]) == 2
    assert capsys.readouterr().err.startswith("budget_glance: --source 'stack=budget10k' must be TASK=FOLDER with "
                                              "TASK one of transfer_cube, ")
