"""benchmarks/blocking_offload.py: pooling the seeds' rows, the choice on validation seeds, the table."""
import pytest
from benchmark_scripts import load_benchmark


def _script():
    return load_benchmark("blocking_offload")


def _row(seed, successes, steps, calls, delay=12, execution="sync"):
    return dict(train_seed=seed, delay=delay, execution=execution, episodes=20, successes=successes,
                steps_mean=steps, policy_calls_mean=calls, held_steps_mean=12 * calls if calls else None)


def test_pooled_weights_the_means_by_successes():
    rows = [_row(0, 6, 900.0, 40.0), _row(1, 2, 1000.0, 50.0), _row(0, 20, 500.0, 500.0, delay=0)]
    p = _script().pooled(rows, 12)
    assert (p["successes"], p["episodes"], p["per_seed"]) == (8, 40, [6, 2])
    assert p["steps_mean"] == pytest.approx((6 * 900 + 2 * 1000) / 8)
    assert p["policy_calls_mean"] == pytest.approx(42.5) and p["held_steps_mean"] == pytest.approx(510.0)
    empty = _script().pooled([_row(0, 0, None, None)], 12)
    assert (empty["success_rate"], empty["steps_mean"]) == (0.0, None)


def test_choice_is_the_most_successful_then_the_fastest():
    choose = _script().choose
    grid = [dict(cot=0.9, mcod=10, successes=0, steps_mean=None, policy_calls_mean=None),
            dict(cot=0.7, mcod=20, successes=12, steps_mean=900.0, policy_calls_mean=40.0),
            dict(cot=0.5, mcod=20, successes=12, steps_mean=850.0, policy_calls_mean=45.0),
            dict(cot=0.5, mcod=30, successes=11, steps_mean=700.0, policy_calls_mean=30.0)]
    assert (choose(grid)["cot"], choose(grid)["mcod"]) == (0.5, 20)


def test_table_and_bad_flags(capsys):
    script = _script()
    cell = dict(episodes=40, successes=8, success_rate=0.2, success_ci95=[0.105, 0.348], steps_mean=950.4,
                policy_calls_mean=44.6)
    summary = dict(delay=12, grid=[dict(cot=0.5, mcod=20, **cell)], choice=dict(cot=0.5, mcod=20),
                   reported=[dict(cot=0.5, mcod=20, **cell)])
    lines = script.table(summary).splitlines()
    assert lines[4] == "| 0.5 | 20 | 20.0% (10-35) | 8/40 | 950 | 45 |"
    assert "Chosen: COT 0.5, MCOD 20." in lines
    with pytest.raises(SystemExit):
        script.parse_args(["--act-run", "a", "--mcods", "ten"])
    assert "--cots / --mcods: invalid literal for int() with base 10: 'ten'" in capsys.readouterr().err
    assert script.point_name("val", 0.5, 20) == "val_cot0.5_mcod20"
