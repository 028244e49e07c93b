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


#: the committed sources with the two-seed runs of stack and bimanual restore (the committed glance pools a third
#: seed into each)
SOURCES = {**glance.SOURCES, **{task: ("budget30k", glance.SOURCES[task][1])
                                for task in ("bimanual_stack", "bimanual_restore")}}


def test_both_bars_by_hand():
    rows = glance.glance_rows(SUMMARIES, SOURCES)
    assert [r["task"] for r in rows] == ["transfer_cube", "bimanual_stack"]  # the paper's order, absent tasks left out
    tc, stack = rows
    # transfer cube: ACT (TE) (45 + 47) / 100, the fast row (48 + 46) / 100 in 1.4 s of (4.0 + 4.4) / 2
    assert (tc["act"], tc["fast_success"], tc["steps"], tc["seeds"]) == (0.92, 0.94, 3000, 2)
    assert tc["ratio"] == pytest.approx(1.4 / 4.2)
    assert tc["baseline_met"] and tc["fast_met"]  # 92% >= the paper's 94.33% - 10; 94% >= 92% - 3 at 0.33x
    # stack: 79% is more than 10 points under the paper's 92.59%; 23% is far under 79% - 3
    assert (stack["act"], stack["fast_success"], stack["steps"]) == (0.79, 0.23, 30000)
    assert not stack["baseline_met"] and not stack["fast_met"]
    table = glance.glance_table(rows, SOURCES)
    assert ("| Cube Transfer | 3000 | 92% | 85%-96% | 94% | yes | 94% | 88%-97% | 1.40 s / 4.20 s | 0.33x | yes | "
            "`fast_actnet` (stride3, high; 2 x 50 episodes) |") in table
    assert "The fast row meets its bar on 1 of 2 tasks; ACT (TE) is within 10 points" in table
    assert table.endswith("Not in the results yet: bimanual_extraction (`fast_new`), bimanual_insertion "
                          "(`budget10k`), transfer_restore (`budget30k`), bimanual_restore (`budget30k`).\n")


def test_the_time_bar_counts_too():
    slow = {name: summary(s["config"]["steps"], [dict(r) for r in s["rows"]]) for name, s in SUMMARIES.items()}
    for r in slow["fast_actnet"]["rows"]:
        if r["variant"] == "sril_act":
            r["robot_time_s"] = 1.5  # 1.5 / 4.2 = 0.357x: over 0.35x at equal success
    assert not glance.glance_rows(slow, SOURCES)[0]["fast_met"]


def test_a_missing_row_and_a_bad_source_are_one_line(tmp_path, capsys):
    folder = tmp_path / "budget30k"
    folder.mkdir()
    rows = [r for r in SUMMARIES["budget30k"]["rows"] if r["variant"] == "act_te"]
    (folder / "summary.json").write_text(json.dumps(summary(30000, rows)))
    assert glance.main(["--results", str(tmp_path), "--out", str(tmp_path / "out"),
                        "--source", "bimanual_stack=budget30k"]) == 2
    assert capsys.readouterr().err == ("budget_glance: budget30k/summary.json has no ('sril_act', 'stride3', 'firm') "
                                       "row of bimanual_stack\n")
    assert glance.main(["--results", str(tmp_path / "empty"), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == f"budget_glance: no task's rows under {tmp_path / 'empty'}\n"
    assert glance.main(["--source", "stack=budget10k"]) == 2
    assert capsys.readouterr().err.startswith("budget_glance: --source 'stack=budget10k' must be TASK=FOLDER with "
                                              "TASK one of transfer_cube, ")


def recorded(task, gains, seed, success, robot_time, stages, downsample="stride3"):
    return dict(row(task, "sril_act", downsample, gains, seed, success, robot_time, stages), train_data="recorded",
                train_gains="stock")


RECORDED = {
    "budget30k": SUMMARIES["budget30k"],
    "recorded30k": summary(30000, [
        recorded("bimanual_stack", "stock", 0, 0.80, 3.0, STACK), recorded("bimanual_stack", "stock", 1, 0.76, 3.0, STACK),
        recorded("bimanual_stack", "firm", 0, 0.74, 2.6, STACK), recorded("bimanual_stack", "firm", 1, 0.80, 2.8, STACK),
    ]),
}
RECORDED_SOURCES = {"bimanual_stack": ("budget30k", [("recorded30k", ("sril_act", "stride3", "stock")),
                                                     ("recorded30k", ("sril_act", "stride3 recorded", "firm"))]),
                    "transfer_restore": ("budget30k", [("recorded30k", ("sril_act", "stride3", "stock"))])}


def test_recorded_bars_by_hand():
    stock, firm = glance.recorded_rows(RECORDED, RECORDED_SOURCES)
    # ACT (TE) (38 + 41) / 100 = 79% in (7.8 + 8.0) / 2 = 7.9 s; stock (40 + 38) / 100 = 78% in 3.0 s: 0.38x <= 0.5x
    assert (stock["act"], stock["fast_success"], stock["bar"]) == (0.79, 0.78, 0.5)
    assert stock["ratio"] == pytest.approx(3.0 / 7.9) and stock["fast_met"]
    # firm (37 + 40) / 100 = 77% >= 79% - 3 in 2.7 s: 0.342x <= 0.35x
    assert (firm["fast_success"], firm["bar"], firm["fast"][1]) == (0.77, 0.35, "stride3 recorded")
    assert firm["ratio"] == pytest.approx(2.7 / 7.9) and firm["fast_met"]
    table = glance.recorded_table([stock, firm], RECORDED_SOURCES)
    assert ("| Bimanual Stack | 30000 | 79% | 70%-86% | stride3 recorded | firm | 77% | 68%-84% | 2.70 s / 7.90 s | "
            "0.34x | >= ACT - 3 at <= 0.35x | yes | `recorded30k` / `budget30k` (2 x 50 episodes) |") in table
    assert "On the stock servos (<= 0.5x): met on 1 of 1 tasks by the stride3 row, on 1 by any" in table
    assert table.endswith("Not in the results yet: transfer_restore (`recorded30k`).\n")
    slow = {"budget30k": RECORDED["budget30k"], "recorded30k": summary(30000, [
        recorded("bimanual_stack", "firm", 0, 0.80, 2.8, STACK), recorded("bimanual_stack", "firm", 1, 0.80, 2.8, STACK)])}
    firm_only = {"bimanual_stack": ("budget30k", [("recorded30k", ("sril_act", "stride3 recorded", "firm"))])}
    assert not glance.recorded_rows(slow, firm_only)[0]["fast_met"]  # 80% at 2.8 / 7.9 = 0.354x > 0.35x


def test_recorded_rows_meet_act_te_on_their_own_seeds():
    act = summary(30000, SUMMARIES["budget30k"]["rows"] + [
        row("bimanual_stack", "act_te", "none", "stock", 2, 0.90, 7.6, STACK)])
    three = summary(30000, [recorded("bimanual_stack", "stock", s, 0.88, 3.4, STACK, "stride2.5") for s in (0, 1, 2)])
    sources = {"bimanual_stack": ("act", [("recorded30k", ("sril_act", "stride3", "stock")),
                                          ("three", ("sril_act", "stride2.5", "stock"))])}
    two, both = glance.recorded_rows({"act": act, "recorded30k": RECORDED["recorded30k"], "three": three}, sources)
    # seeds 0 and 1: ACT (TE) (38 + 41) / 100 = 79% in 7.9 s, as without the third seed
    assert (two["act"], two["act_time"], two["seeds"]) == (0.79, pytest.approx(7.9), 2)
    # seeds 0, 1 and 2: (38 + 41 + 45) / 150 = 82.7% in (7.8 + 8.0 + 7.6) / 3 = 7.8 s; 88% >= 79.7% at 0.436x
    assert (both["act"], both["act_time"], both["seeds"]) == (pytest.approx(124 / 150), pytest.approx(7.8), 3)
    assert both["ratio"] == pytest.approx(3.4 / 7.8) and both["fast_met"]
    other = summary(30000, [recorded("bimanual_stack", "stock", s, 0.88, 3.4, STACK, "stride2.5") for s in (0, 3)])
    with pytest.raises(ValueError, match=r"^bimanual_stack: three's stride2.5 row has training seeds \[0, 3\] and "
                                         r"act's ACT \(TE\) not all of them; a ratio needs the same seeds$"):
        glance.recorded_rows({"act": act, "three": other}, sources)


def test_a_recorded_row_may_name_its_own_act_te():
    # a row whose demos were recorded on another install meets that install's ACT (TE), not the task's
    rerun = summary(30000, [row("bimanual_stack", "act_te", "none", "stock", s, 0.96, 9.0, STACK) for s in (0, 1)])
    sources = {"bimanual_stack": ("budget30k", [("recorded30k", ("sril_act", "stride3", "stock")),
                                                ("recorded30k", ("sril_act", "stride3 recorded", "firm"), "rerun")])}
    stock, firm = glance.recorded_rows({**RECORDED, "rerun": rerun}, sources)
    assert (stock["act_source"], stock["act"], stock["act_time"]) == ("budget30k", 0.79, pytest.approx(7.9))
    # firm 77% against the rerun's 96%: under 93%, in 2.7 / 9.0 = 0.30x
    assert (firm["act_source"], firm["act"], firm["ratio"]) == ("rerun", 0.96, pytest.approx(0.3))
    assert not firm["fast_met"]
    assert "`recorded30k` / `rerun` (2 x 50 episodes)" in glance.recorded_table([stock, firm], sources)
    # without the rerun's summary the row is left out and named under the table
    (only,) = glance.recorded_rows(RECORDED, sources)
    assert only["fast"] == ("sril_act", "stride3", "stock")
    assert glance.recorded_table([only], sources).endswith("Not in the results yet: bimanual_stack (`recorded30k`).\n")


def test_recorded_rows_need_one_budget(tmp_path, capsys):
    other = {"budget30k": RECORDED["budget30k"], "recorded30k": dict(RECORDED["recorded30k"], config={"steps": 3000})}
    with pytest.raises(ValueError, match=r"^bimanual_stack: recorded30k trained 3000 steps and budget30k 30000 steps; "
                                         r"a ratio needs one budget$"):
        glance.recorded_rows(other, RECORDED_SOURCES)
    # the committed sources pool stack's third ACT (TE) seed (stack_seed2) into budget30k
    other["stack_seed2"] = summary(30000, [row("bimanual_stack", "act_te", "none", "stock", 2, 0.90, 7.6, STACK)])
    for name, data in other.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(data))
    assert glance.main(["--recorded", "--results", str(tmp_path)]) == 2
    assert capsys.readouterr().err == ("budget_glance: bimanual_stack: recorded30k trained 3000 steps and "
                                       "budget30k+stack_seed2 30000 steps; a ratio needs one budget\n")


def test_a_third_seed_from_another_run_is_pooled(tmp_path, capsys):
    third = summary(30000, [row("bimanual_stack", "act_te", "none", "stock", 2, 0.94, 7.6, STACK),
                            row("bimanual_stack", "sril_act", "stride3", "firm", 2, 0.70, 2.2, STACK)])
    for name, data in (("budget30k", SUMMARIES["budget30k"]), ("stack_seed2", third)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(data))
    sources = {"bimanual_stack": ("budget30k+stack_seed2", ("sril_act", "stride3", "firm"))}
    (stack,) = glance.glance_rows(glance.load_summaries(tmp_path, ["budget30k+stack_seed2"]), sources)
    # ACT (TE) (38 + 41 + 47) / 150 = 84% in (7.8 + 8.0 + 7.6) / 3 = 7.8 s; the fast row (14 + 9 + 35) / 150
    assert (stack["seeds"], stack["episodes"], stack["act"], stack["fast_success"]) == (3, 150, 0.84, 58 / 150)
    assert stack["act_time"] == pytest.approx(7.8) and stack["fast_time"] == pytest.approx((2.5 + 2.5 + 2.2) / 3)
    assert "`budget30k+stack_seed2` (stride3, firm; 3 x 50 episodes)" in glance.glance_table([stack], sources)
    # a seed both runs hold is one line, not a double count
    (tmp_path / "stack_seed2" / "summary.json").write_text(json.dumps(SUMMARIES["budget30k"]))
    assert glance.main(["--results", str(tmp_path), "--out", str(tmp_path / "out"),
                        "--source", "bimanual_stack=budget30k+stack_seed2"]) == 2
    assert capsys.readouterr().err == ("budget_glance: budget30k and stack_seed2 both hold ('bimanual_stack', "
                                       "'act_te', 'none', 'stock', 0): a pool takes each seed from one run\n")


def test_a_pool_may_differ_in_variants_and_resimulation_but_not_in_a_rows_data():
    # fast_actnet-like: every variant, re-simulated; a later seed: ACT (TE) and a recorded row only, no
    # train_data fields in the older run (taken from its resimulate setting)
    older = {"config": {"steps": 3000, "variants": ["act_te", "sril_act"], "resimulate": True, "train_seeds": [0]},
             "rows": [{k: v for k, v in r.items() if k not in ("train_data", "train_gains")} for r in
                      (row("transfer_cube", "act_te", "none", "stock", 0, 0.90, 4.0, TC),
                       row("transfer_cube", "sril_act", "stride3", "high", 0, 0.96, 1.4, TC))]}
    later = {"config": {"steps": 3000, "variants": ["act_te", "sril_act_no_sil"], "resimulate": False,
                        "train_seeds": [2]},
             "rows": [row("transfer_cube", "act_te", "none", "stock", 2, 0.98, 4.2, TC),
                      dict(row("transfer_cube", "sril_act_no_sil", "stride2.5", "stock", 2, 0.9, 2.2, TC),
                           train_data="recorded")]}
    pooled = glance.pool_summaries({"older": older, "later": later})
    assert pooled["config"]["variants"] == ["act_te", "sril_act", "sril_act_no_sil"]
    assert pooled["config"]["train_seeds"] == [0, 2] and pooled["config"]["resimulate"] is None
    assert [(r["variant"], r["train_data"], r["train_gains"]) for r in pooled["rows"]] == [
        ("act_te", "raw", "stock"), ("sril_act", "resimulated", "high"), ("act_te", "raw", "stock"),
        ("sril_act_no_sil", "recorded", "stock")]
    # ACT (TE) pooled over both runs: (45 + 49) / 100 in (4.0 + 4.2) / 2 s
    act = glance.pooled_cells(pooled["rows"], "transfer_cube", glance.ACT_TE)
    assert act["rates"]["Transfer"] == 0.94 and act["robot_time_s"] == pytest.approx(4.1)
    # a stride3 row on `high` re-simulated in one run and recorded on `high` in the other is not one row
    later["rows"].append(dict(row("transfer_cube", "sril_act", "stride3", "high", 2, 0.5, 1.5, TC),
                              train_data="recorded", train_gains="high"))
    with pytest.raises(ValueError, match=r"^older's and later's \('sril_act', 'stride3', 'high'\) rows of "
                                         r"transfer_cube were trained on resimulated \(high\) and recorded \(high\) "
                                         r"demos: not one row to pool$"):
        glance.pool_summaries({"older": older, "later": later})
