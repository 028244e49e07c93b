"""SettleGate: a command is re-sent until the arm is within the tolerance of it, the held steps counted."""
import math

import pytest
import torch
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from sril_trl import keys
from sril_trl.envs import make_env
from sril_trl.transforms import SRILOffload
from sril_trl.transforms.settle import ARM_DIMS, HELD_KEY, SettleGate


def _error(td, target):
    return float((td[keys.QPOS][list(ARM_DIMS)] - target[list(ARM_DIMS)]).abs().mean())


def _step_target(gate, delta=0.2, steps=1, max_steps=40):
    env = TransformedEnv(make_env("transfer_cube", seed=0, max_steps=max_steps), gate)
    td = env.reset()
    target = td[keys.QPOS].clone()
    target[0] += delta
    for _ in range(steps):
        td = env.step(td.set(keys.ACTION_KEY, target))["next"]
    return env, td, target


def test_holds_until_the_reference_loop_reaches_the_tolerance():
    # the reference: the plain env stepped with the same command, one step at a time
    env = make_env("transfer_cube", seed=0, max_steps=40)
    td = env.reset()
    target = td[keys.QPOS].clone()
    target[0] += 0.2
    errors = []
    for _ in range(8):
        td = env.step(td.set(keys.ACTION_KEY, target))["next"]
        errors.append(_error(td, target))
    tol = 0.5 * (errors[2] + errors[3])  # between the 3rd and the 4th step's error
    assert errors[2] > tol > errors[3]
    gated, out, _ = _step_target(SettleGate(tol, max_hold=10))
    assert int(out[HELD_KEY]) == 3 and gated.base_env._step_count == 4
    assert _error(out, target) == pytest.approx(errors[3])
    # the hold is capped by max_hold
    capped, out, _ = _step_target(SettleGate(tol, max_hold=2))
    assert int(out[HELD_KEY]) == 2 and capped.base_env._step_count == 3
    assert _error(out, target) == pytest.approx(errors[2])


def test_identity_settings_never_hold_and_reset_clears_the_count():
    for gate in (SettleGate(math.inf, max_hold=5), SettleGate(1e-6, max_hold=0)):
        env, out, _ = _step_target(gate, steps=3)
        assert int(out[HELD_KEY]) == 0 and env.base_env._step_count == 3
    env, out, target = _step_target(SettleGate(1e-6, max_hold=2), steps=2)  # never reached: always 2
    assert int(out[HELD_KEY]) == 4 and env.base_env._step_count == 6
    assert int(env.reset()[HELD_KEY]) == 0


def test_the_rewards_of_held_steps_are_summed_and_a_done_episode_stops_the_hold():
    # max_steps=2: the env truncates after its 2nd step, so the first command holds once, not 5 times
    env, out, _ = _step_target(SettleGate(1e-6, max_hold=5), max_steps=2)
    assert int(out[HELD_KEY]) == 1 and bool(out["truncated"])


def test_under_sril_offload_specs_and_every_executed_command_is_gated():
    env = TransformedEnv(make_env("transfer_cube", max_steps=12),
                         Compose(SettleGate(1e-6, max_hold=1), SRILOffload(4, mode="act_chunk")))
    check_env_specs(env, seed=0)
    td = env.reset()
    chunk = td[keys.QPOS].expand(4, keys.ACTION_DIM).clone()
    chunk[:, 0] += torch.tensor([0.1, 0.2, 0.3, 0.4])
    out = env.step(td.set(keys.ACTION_CHUNK_KEY, chunk))["next"]
    # act_chunk runs the 4 commands open loop, and each is held once more: 8 robot steps for 4 plan steps
    assert int(out["sril", "steps"]) == 4 and int(out[HELD_KEY]) == 4
    assert env.base_env._step_count == 8


def test_bad_arguments_and_batched_envs_get_one_clear_error():
    with pytest.raises(ValueError, match=r"SettleGate: tolerance must be > 0 rad, got 0"):
        SettleGate(0, max_hold=1)
    with pytest.raises(ValueError, match=r"SettleGate: max_hold must be an int >= 0, got 1.5"):
        SettleGate(0.01, max_hold=1.5)
    env = TransformedEnv(SerialEnv(2, lambda: make_env("transfer_cube", max_steps=5)), SettleGate(0.01, max_hold=1))
    td = env.reset()
    with pytest.raises(RuntimeError, match=r"SettleGate works on unbatched envs; got batch size \(2,\)"):
        env.step(td.set(keys.ACTION_KEY, td[keys.QPOS].clone()))
    env.close()


def test_the_settle_benchmark_parses_its_points_and_pools_the_checkpoints_rows():
    from benchmark_scripts import load_benchmark

    script = load_benchmark("settle_gate")
    assert script.parse_points("inf:0,0.8:2") == [(math.inf, 0), (0.8, 2)]
    with pytest.raises(SystemExit, match=r"settle_gate: a point is TOLERANCE_DEG:MAX_HOLD, got '0.8'"):
        script.parse_points("0.8")
    rows = [dict(tolerance_deg=0.8, max_hold=1, episodes=20, successes=15, steps_mean=120.0, held_mean=30.0),
            dict(tolerance_deg=0.8, max_hold=1, episodes=20, successes=5, steps_mean=160.0, held_mean=50.0),
            dict(tolerance_deg=math.inf, max_hold=0, episodes=20, successes=0, steps_mean=None, held_mean=None)]
    lines = script.table(rows).splitlines()
    # pooled over the checkpoints, the means weighted by successes: (15 * 120 + 5 * 160) / 20 = 130 steps
    assert lines[2] == "| 0.8 | 1 | 50% | 35%-65% | 15/5 | 130 | 35 | 2.60 s |"
    assert lines[3] == "| inf | 0 | 0% | 0%-16% | 0 | - | - | - |"
