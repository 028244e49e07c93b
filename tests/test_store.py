"""The result cache's step limits: recorded as numbers, a recorded null read as the limit of its time."""
import json

import pytest

from sril_trl.envs.tasks import get_task
from sril_trl.evaluation.store import (
    LIMITS_WHEN_NULL,
    StaleResultError,
    cached_report,
    episode_limit,
    eval_settings,
    save_report,
)


def settings(task="bimanual_stack", max_steps=None, **kw):
    return eval_settings("runs/act_s0", task=task, episodes=2, eval_seed=100, max_steps=max_steps, gains=None,
                         mode="act_te", offload={}, calibration=False, **kw)


def test_the_limit_is_recorded_as_a_number():
    assert settings()["max_steps"] == get_task("bimanual_stack").max_steps
    assert settings(max_steps=3000)["max_steps"] == 3000
    assert episode_limit("transfer_cube", None) == 400 and episode_limit("transfer_cube", 12) == 12


def _old_cache(path, task="bimanual_stack"):
    """A cache written before the limit was recorded: the task's default as null."""
    old = {**settings(task), "max_steps": None}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"task": task, "seeds": [100, 101], "episodes": [{}, {}], "sweep_settings": old}))


def test_a_recorded_null_is_the_limit_of_its_time(tmp_path, monkeypatch):
    path = tmp_path / "evals" / "act_te_s0.json"
    _old_cache(path)
    assert LIMITS_WHEN_NULL["bimanual_stack"] == 500
    if get_task("bimanual_stack").max_steps == 500:  # the task's limit has not changed since: reused
        assert cached_report(path, settings())["seeds"] == [100, 101]
    assert cached_report(path, settings(max_steps=500))["seeds"] == [100, 101]
    # the task's limit changes: the null cache was made under 500 and is not a result of the new limit
    monkeypatch.setattr(type(get_task("bimanual_stack")), "max_steps", 750)
    assert settings()["max_steps"] == 750
    with pytest.raises(StaleResultError, match=r"act_te_s0.json was made with other settings"):
        cached_report(path, settings())
    assert cached_report(path, settings(), stale="evaluate") is None


def test_a_legacy_report_is_checked_against_the_limit_it_records(tmp_path):
    path = tmp_path / "evals" / "act_te_s0.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"task": "bimanual_stack", "seeds": [100, 101], "episodes": [{}, {}],
                                "max_steps": 500}))
    assert cached_report(path, settings(max_steps=500), legacy=True)["seeds"] == [100, 101]
    assert cached_report(path, settings(max_steps=750), legacy=True, stale="evaluate") is None
    # one that records no limit ran under the task's limit of its time (stack: 500)
    path.write_text(json.dumps({"task": "bimanual_stack", "seeds": [100, 101], "episodes": [{}, {}]}))
    assert cached_report(path, settings(max_steps=500), legacy=True)["seeds"] == [100, 101]
    assert cached_report(path, settings(max_steps=750), legacy=True, stale="evaluate") is None


def test_a_new_cache_round_trips(tmp_path):
    path = tmp_path / "evals" / "act_te_s0.json"
    save_report(path, {"task": "bimanual_stack", "seeds": [100, 101], "episodes": [{}, {}]}, settings())
    assert json.loads(path.read_text())["sweep_settings"]["max_steps"] == get_task("bimanual_stack").max_steps
    assert cached_report(path, settings())["seeds"] == [100, 101]


def _summary(command, tasks, steps=3000, rows=None):
    rows = rows if rows is not None else [{"task": t, "variant": "act_te"} for t in tasks]
    return {"command": command, "machine": "m", "config": {"tasks": list(tasks), "steps": steps, "workers": 1},
            "rows": rows}


def test_a_bench_run_one_task_at_a_time_keeps_every_tasks_rows(tmp_path):
    from sril_trl.evaluation.store import merge_other_tasks, write_summary

    first = _summary("bench --tasks a,b", ["a", "b"])
    second = merge_other_tasks({**_summary("bench --tasks c", ["c"]), "config": {"tasks": ["c"], "steps": 3000,
                                                                                 "workers": 2}}, first)
    assert [r["task"] for r in second["rows"]] == ["a", "b", "c"] and second["config"]["tasks"] == ["a", "b", "c"]
    assert second["other_tasks_from"] == [{"command": "bench --tasks a,b", "tasks": ["a", "b"]}]
    # b again: a keeps the first command, c the second, b is this run's own
    third = merge_other_tasks(_summary("bench --tasks b", ["b"], rows=[{"task": "b", "variant": "new"}]), second)
    assert [(r["task"], r["variant"]) for r in third["rows"]] == [("a", "act_te"), ("c", "act_te"), ("b", "new")]
    assert third["other_tasks_from"] == [{"command": "bench --tasks a,b", "tasks": ["a"]},
                                         {"command": "bench --tasks c", "tasks": ["c"]}]
    write_summary(third, tmp_path, lambda s: "TABLE\n")
    assert (tmp_path / "table.md").read_text() == (
        "Command: `bench --tasks b`\n\nRows of a from: `bench --tasks a,b`\n\nRows of c from: `bench --tasks c`\n\n"
        "Machine: m\n\nTABLE\n\n")


def test_a_bench_run_one_training_seed_at_a_time_keeps_every_seeds_rows(tmp_path, caplog):
    from sril_trl.evaluation.store import merge_other_tasks, write_summary

    def seeded(command, task, seeds):
        summary = _summary(command, [task], rows=[{"task": task, "variant": "act_te", "train_seed": s} for s in seeds])
        summary["config"]["train_seeds"] = list(seeds)
        return summary

    first = merge_other_tasks(seeded("bench --tasks b --train-seeds 0,1", "b", [0, 1]),
                              seeded("bench --tasks a --train-seeds 0,1", "a", [0, 1]))
    with caplog.at_level("INFO"):
        second = merge_other_tasks(seeded("bench --tasks a --train-seeds 2", "a", [2]), first)
    assert "keeps the rows of a (training seeds 0, 1), b from the previous run" in caplog.text
    assert [(r["task"], r["train_seed"]) for r in second["rows"]] == [("a", 0), ("a", 1), ("a", 2), ("b", 0), ("b", 1)]
    assert second["config"]["train_seeds"] == [0, 1, 2] and second["config"]["tasks"] == ["a", "b"]
    assert second["other_tasks_from"] == [
        {"command": "bench --tasks a --train-seeds 0,1", "tasks": ["a"], "train_seeds": [0, 1]},
        {"command": "bench --tasks b --train-seeds 0,1", "tasks": ["b"]}]
    # seed 0 of a again: its rows are replaced, seeds 1 and 2 keep the commands that made them
    third = merge_other_tasks(seeded("bench --tasks a --train-seeds 0", "a", [0]), second)
    assert [(r["task"], r["train_seed"]) for r in third["rows"]] == [("a", 0), ("a", 1), ("a", 2), ("b", 0), ("b", 1)]
    assert third["other_tasks_from"] == [
        {"command": "bench --tasks a --train-seeds 0,1", "tasks": ["a"], "train_seeds": [1]},
        {"command": "bench --tasks b --train-seeds 0,1", "tasks": ["b"]},
        {"command": "bench --tasks a --train-seeds 2", "tasks": ["a"], "train_seeds": [2]}]
    # the same seeds again: the run's own rows replace them all
    assert merge_other_tasks(seeded("bench --tasks a,b", "a", [0, 1, 2]), {**third, "rows": [
        r for r in third["rows"] if r["task"] == "a"]})["rows"] == [
        {"task": "a", "variant": "act_te", "train_seed": s} for s in (0, 1, 2)]
    write_summary(third, tmp_path, lambda s: "TABLE\n")
    assert (tmp_path / "table.md").read_text() == (
        "Command: `bench --tasks a --train-seeds 0`\n\n"
        "Rows of a (training seeds 1) from: `bench --tasks a --train-seeds 0,1`\n\n"
        "Rows of b from: `bench --tasks b --train-seeds 0,1`\n\n"
        "Rows of a (training seeds 2) from: `bench --tasks a --train-seeds 2`\n\nMachine: m\n\nTABLE\n\n")


def test_a_summary_names_the_rows_evaluated_on_another_simulator(tmp_path):
    """A summary's machine is its last run's; rows kept from an earlier run, or read from evaluations cached on
    another install, keep the simulator version their evaluations recorded, and the table says which differ."""
    from sril_trl.evaluation.store import merge_other_tasks, write_summary

    earlier = _summary("bench --tasks a", ["a"], rows=[{"task": "a", "variant": "act_te", "mujoco": "4.1.0"},
                                                       {"task": "a", "variant": "sril_act"}])
    later = {**_summary("bench --tasks b", ["b"], rows=[{"task": "b", "variant": "act_te", "mujoco": "4.2.0"}]),
             "software": {"mujoco": "4.2.0"}}
    write_summary(merge_other_tasks(later, earlier), tmp_path, lambda s: "TABLE\n")
    assert (tmp_path / "table.md").read_text() == (
        "Command: `bench --tasks b`\n\nRows of a from: `bench --tasks a`\n\nMachine: m\n\n"
        "Evaluated on another simulator than this machine (mujoco 4.2.0): a (1 row on mujoco 4.1.0, 1 not recorded)"
        "\n\nTABLE\n\n")
    write_summary(later, tmp_path, lambda s: "TABLE\n")  # every row on this machine's simulator: no line
    assert (tmp_path / "table.md").read_text() == "Command: `bench --tasks b`\n\nMachine: m\n\nTABLE\n\n"


def test_a_bench_of_other_settings_replaces_the_previous_rows_with_a_warning(caplog):
    from sril_trl.evaluation.store import merge_other_tasks

    new = _summary("bench --tasks c --steps 10000", ["c"], steps=10000)
    with caplog.at_level("WARNING"):
        assert merge_other_tasks(new, _summary("bench --tasks a", ["a"])) is new
    assert "the previous summary.json (tasks ['a']) was made with other settings (steps): its rows are replaced" \
        in caplog.text
    assert merge_other_tasks(new, None) is new
    assert merge_other_tasks(new, _summary("bench --tasks c", ["c"], steps=10000)) is new  # the same tasks: replaced


def test_a_downsample_method_added_for_one_task_keeps_the_other_tasks_rows():
    from sril_trl.evaluation.store import merge_other_tasks

    old = _summary("bench --tasks a --downsample stride3", ["a"], rows=[{"task": "a", "downsample": "stride3"}])
    old["config"]["downsample"] = ["stride3"]
    new = _summary("bench --tasks b --downsample stride3,gripper2-5", ["b"],
                   rows=[{"task": "b", "downsample": m} for m in ("stride3", "gripper2-5")])
    new["config"]["downsample"] = ["stride3", "gripper2-5"]
    merged = merge_other_tasks(new, old)
    assert [(r["task"], r["downsample"]) for r in merged["rows"]] == [
        ("a", "stride3"), ("b", "stride3"), ("b", "gripper2-5")]
    assert merged["config"]["downsample"] == ["stride3", "gripper2-5"] and merged["config"]["tasks"] == ["a", "b"]
    assert merged["other_tasks_from"] == [{"command": "bench --tasks a --downsample stride3", "tasks": ["a"]}]
    # in the other order too: a method the previous run had for its task stays named in the config
    back = merge_other_tasks({**old, "config": {**old["config"], "tasks": ["a"]}}, merged)
    assert back["config"]["downsample"] == ["stride3", "gripper2-5"]
    assert [(r["task"], r["downsample"]) for r in back["rows"]] == [
        ("b", "stride3"), ("b", "gripper2-5"), ("a", "stride3")]


def test_a_setting_added_since_the_previous_summary_counts_as_its_default():
    from sril_trl.evaluation.bench_config import BenchConfig, config_defaults as _config_defaults
    from sril_trl.evaluation.store import merge_other_tasks, run_summary

    defaults = _config_defaults()
    assert defaults["calibrate_episodes"] == 20 and defaults["spam"] == {} and defaults["max_steps"] is None
    new = run_summary("bench --tasks b", BenchConfig(name="x", tasks=["b"]), [{"task": "b"}])
    old_config = {k: v for k, v in new["config"].items() if k not in ("calibrate_episodes", "spam")}  # written before
    old = {"command": "bench --tasks a", "config": {**old_config, "tasks": ["a"]}, "rows": [{"task": "a"}]}
    assert [r["task"] for r in merge_other_tasks(new, old, defaults=defaults)["rows"]] == ["a", "b"]
    # the added setting at another value than its default: other settings, the old rows go
    changed = {**new, "config": {**new["config"], "spam": {"cutoff_hz": 2.0}}}
    assert merge_other_tasks(changed, old, defaults=defaults) is changed
    # b's COTs calibrated on 40 episodes: the same benchmark, a's rows kept with the 20 they were calibrated on
    calibrated = {**new, "config": {**new["config"], "calibrate_episodes": 40}}
    merged = merge_other_tasks(calibrated, old, defaults=defaults)
    assert [r["task"] for r in merged["rows"]] == ["a", "b"] and merged["config"]["calibrate_episodes"] == 40
    assert merged["other_tasks_from"] == [{"command": "bench --tasks a", "tasks": ["a"],
                                           "settings": {"calibrate_episodes": 20}}]
    # a third run at 40 keeps that record; one back at 20 drops it
    third = {**calibrated, "command": "bench --tasks c", "config": {**calibrated["config"], "tasks": ["c"]},
             "rows": [{"task": "c"}]}
    assert merge_other_tasks(third, merged, defaults=defaults)["other_tasks_from"] == [
        {"command": "bench --tasks a", "tasks": ["a"], "settings": {"calibrate_episodes": 20}},
        {"command": "bench --tasks b", "tasks": ["b"]}]
    # b run on other servos (stack on firm, insertion on high): its rows name their servos; both kept
    servos = {**new, "config": {**new["config"], "gains": ["stock", "high"], "sril_gains": ["high"]}}
    before = {**old, "config": {**old["config"], "gains": ["stock", "firm"], "sril_gains": ["firm"]}}
    merged_servos = merge_other_tasks(servos, before, defaults=defaults)
    assert [r["task"] for r in merged_servos["rows"]] == ["a", "b"]
    assert (merged_servos["config"]["gains"], merged_servos["config"]["sril_gains"]) == (
        ["stock", "firm", "high"], ["firm", "high"])
    back = {**third, "config": {**third["config"], "calibrate_episodes": 20}}
    assert merge_other_tasks(back, merged, defaults=defaults)["other_tasks_from"] == [
        {"command": "bench --tasks a", "tasks": ["a"]},
        {"command": "bench --tasks b", "tasks": ["b"], "settings": {"calibrate_episodes": 40}}]


def test_a_report_of_other_weights_is_stale_and_one_without_any_is_accepted(tmp_path):
    path = tmp_path / "evals" / "act_te_s0.json"
    save_report(path, {"seeds": [100, 101], "episodes": [{}, {}], "weights_sha256": "a" * 64}, settings())
    assert cached_report(path, settings(), weights="a" * 64)["seeds"] == [100, 101]
    assert cached_report(path, settings())["seeds"] == [100, 101]  # no checkpoint to compare with
    with pytest.raises(StaleResultError, match=r"'weights': 'aaaaaaaaaaaa'}, now .*'weights': 'bbbbbbbbbbbb'}\)"):
        cached_report(path, settings(), weights="b" * 64)
    assert cached_report(path, settings(), weights="b" * 64, stale="evaluate") is None
    save_report(path, {"seeds": [100, 101], "episodes": [{}, {}]}, settings())  # written before weights were recorded
    assert cached_report(path, settings(), weights="b" * 64)["seeds"] == [100, 101]
