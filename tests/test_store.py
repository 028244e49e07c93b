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
