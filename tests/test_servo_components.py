"""benchmarks/servo_components.py: servo settings parsed, the software boost's command, rows pooled."""
import pytest
import torch
from torchrl.envs import TransformedEnv

from sril_trl import keys
from sril_trl.envs import ServoGains, make_env
from sril_trl.transforms.settle import ARM_DIMS


def _script():
    from benchmark_scripts import load_benchmark

    return load_benchmark("servo_components")


def test_a_servo_setting_is_a_gains_text_with_an_optional_boost():
    script = _script()
    gains, boost = script.parse_setting("arm=3,gripper=3")
    assert (gains, boost) == (ServoGains(arm=3.0, gripper=3.0), None)
    gains, boost = script.parse_setting("stock@0.5:arm")
    assert gains.is_stock and (boost.gain, boost.dims) == (0.5, list(ARM_DIMS))
    assert script.parse_setting("firm@2")[1].dims == list(range(keys.ACTION_DIM))
    gains, boost = script.parse_setting("stock@1:waist+shoulder")
    assert (boost.gain, boost.dims, boost.clip) == (1.0, [0, 1, 7, 8], None)  # both arms' waist and shoulder
    assert script.parse_setting("stock@1:waist+shoulder:0.02")[1].clip == 0.02
    gains, both = script.parse_setting("stock@1:waist+shoulder:0.02@2:gripper")
    assert [(b.gain, b.dims, b.clip) for b in both] == [(1.0, [0, 1, 7, 8], 0.02), (2.0, [6, 13], None)]
    with pytest.raises(ValueError, match=r"the boosts of 'stock@1:arm@2:waist' overlap: each dim may be boosted once"):
        script.parse_setting("stock@1:arm@2:waist")
    with pytest.raises(ValueError, match=r"a boost clip must be a number \(rad\), got 'x' in 'stock@1:arm:x'"):
        script.parse_setting("stock@1:arm:x")
    with pytest.raises(ValueError, match=r"CommandBoost: clip must be a number > 0 or None, got 0.0"):
        script.parse_setting("stock@1:arm:0")
    with pytest.raises(ValueError, match=r"unknown joints \['legs'\] in a boost; known: arm or "
                                         r"waist\+shoulder\+elbow\+forearm_roll\+wrist_angle\+wrist_rotate\+gripper"):
        script.parse_setting("stock@1:legs")
    with pytest.raises(ValueError, match=r"a boost gain must be a number, got 'x' in 'stock@x'"):
        script.parse_setting("stock@x")
    with pytest.raises(ValueError, match=r"CommandBoost: gain must be a number >= 0, got -1.0"):
        script.parse_setting("stock@-1")


def test_the_boost_sends_the_plan_plus_gain_times_its_error_on_its_dims_only():
    script = _script()
    env = TransformedEnv(make_env("transfer_cube", seed=0, max_steps=20), script.CommandBoost(2.0, dims=ARM_DIMS))
    td = env.reset()
    qpos = td[keys.QPOS].clone()
    plan = qpos.clone()
    plan[0] += 0.1  # a right-arm joint 0.1 rad ahead: sent 0.3 ahead
    plan[6] += 0.2  # the gripper, not boosted here: sent as planned
    sent = env.transform.inv(td.clone().set(keys.ACTION_KEY, plan))[keys.ACTION_KEY]
    assert float(sent[0] - qpos[0]) == pytest.approx(0.3, abs=1e-6)
    assert torch.equal(sent[1:], plan[1:])
    # one control step toward the plan: the boosted servo pushes harder, so the joint gets further
    moved = {}
    for gain in (0.0, 2.0):
        stepped = TransformedEnv(make_env("transfer_cube", seed=0, max_steps=20), script.CommandBoost(gain, ARM_DIMS))
        start = stepped.reset()
        out = stepped.step(start.set(keys.ACTION_KEY, plan.clone()))
        moved[gain] = float(out["next"][keys.QPOS][0] - start[keys.QPOS][0])
        stepped.close()
    assert 0 < moved[0.0] < moved[2.0]
    # clipped: the error beyond 0.02 rad is not boosted (0.1 ahead is sent 0.1 + 2 x 0.02 ahead)
    clipped = script.CommandBoost(2.0, dims=ARM_DIMS, clip=0.02)
    sent = clipped._inv_call(td.clone().set(keys.ACTION_KEY, plan))[keys.ACTION_KEY]
    assert float(sent[0] - qpos[0]) == pytest.approx(0.14, abs=1e-6)
    with pytest.raises(KeyError, match=r"CommandBoost needs the observed joint positions \('observation', 'qpos'\)"):
        env.transform.inv(td.exclude("observation").set(keys.ACTION_KEY, plan))
    env.close()


def test_the_servo_table_pools_the_checkpoints_of_each_setting():
    script = _script()
    rows = [dict(servos="high", episodes=30, successes=28, steps_mean=110.0, max_stage_mean=3.9),
            dict(servos="high", episodes=30, successes=22, steps_mean=120.0, max_stage_mean=3.7),
            dict(servos="stock@0.5:arm", episodes=30, successes=0, steps_mean=None, max_stage_mean=0.0)]
    lines = script.table(rows).splitlines()
    # (28 * 110 + 22 * 120) / 50 = 114.4 steps; stage (3.9 + 3.7) / 2
    assert lines[2] == "| high | 83% | 72%-91% | 28/22 | 3.80 | 114 | 2.29 s |"
    assert lines[3] == "| stock@0.5:arm | 0% | 0%-11% | 0 | 0.00 | - | - |"


def test_the_servo_plot_draws_one_panel_per_task_from_saved_runs(tmp_path):
    script = _script()
    row = dict(episodes=30, successes=15, steps_mean=110.0, max_stage_mean=3.0)
    saved = [{"task": "bimanual_insertion", "rows": [{**row, "servos": "stock"}, {**row, "servos": "high"}]},
             {"task": "bimanual_stack", "rows": [{**row, "servos": "firm"}]}]
    out = tmp_path / "servos.png"
    script.plot(saved, str(out))
    import matplotlib.image

    height, width = matplotlib.image.imread(out).shape[:2]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and width == 2 * 4.5 * 120  # two panels, 4.5 in each
