"""benchmarks/peg_probe.py: an insertion episode's moves in the grips, by hand."""
import numpy as np
from benchmark_scripts import load_benchmark

peg_probe = load_benchmark("peg_probe")


def still_grips(T):
    """Identity-quaternion objects and gripper frames at the origin, turned by nothing."""
    env_state = np.zeros((T, 14))
    env_state[:, 3] = env_state[:, 10] = 1.0
    return env_state, np.zeros((T, 2, 3)), np.tile(np.eye(3), (T, 2, 1, 1))


def test_a_peg_that_turns_in_a_moving_grip():
    T = 5
    env_state, origins, rotations = still_grips(T)
    # the right gripper (arm 1) carries the peg 10 cm along x: no slip
    origins[:, 1, 0] = env_state[:, 0] = np.linspace(0.0, 0.1, T)
    # ... and the peg turns 30 degrees about z in it by the attempt (the first step of stage 3)
    half = np.radians(30) / 2
    env_state[3:, 3:7] = [np.cos(half), 0.0, 0.0, np.sin(half)]
    # the socket slides 2 mm along the left gripper's y, which is turned 90 degrees about z (world -x)
    rotations[:, 0] = [[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]
    env_state[3:, 7] = -0.002
    out = peg_probe.measure(np.array([0, 2, 2, 3, 3]), env_state, origins, rotations)
    assert (out["lift"], out["attempt"], out["furthest_stage"], out["dropped"]) == (1, 3, 3, False)
    assert abs(out["peg_slip_mm"]) < 1e-9 and abs(out["peg_turn_deg"] - 30.0) < 1e-6
    assert abs(out["socket_slip_mm"] - 2.0) < 1e-9 and abs(out["socket_turn_deg"]) < 1e-6
    assert abs(out["tilt_deg"] - 30.0) < 1e-6 and abs(out["offset_yz_mm"]) < 1e-9
    grip = peg_probe.in_grip(env_state[3, 7:10], env_state[3, 10:14], origins[3, 0], rotations[3, 0])
    assert np.allclose(grip[0], [0.0, 0.002, 0.0])  # in the gripper's frame: its +y


def test_an_episode_that_never_touches_the_socket_is_measured_at_its_closest_approach():
    T = 6
    env_state, origins, rotations = still_grips(T)
    env_state[:, 7:10] = [0.1, 0.0, 0.0]
    env_state[:, 0] = [0.0, 0.02, 0.05, 0.08, 0.04, 0.0]  # closest to the socket at step 3
    env_state[:, 2] = [0.01, 0.01, 0.05, 0.1, 0.05, 0.015]  # carried up, then back to the table: dropped
    env_state[:, 9] = 0.1
    out = peg_probe.measure(np.array([0, 2, 2, 2, 2, 1]), env_state, origins, rotations)
    # measured from the lift (step 1) to the closest approach (step 3): the peg rose 9 cm in its still grip
    assert (out["attempt"], out["dropped"]) == (3, True) and abs(out["peg_slip_mm"] - np.hypot(60, 90)) < 1e-9
    assert abs(out["offset_yz_mm"]) < 1e-9
    env_state[:, 2] = [0.01, 0.01, 0.03, 0.1, 0.05, 0.03]  # lowered to 2 cm over the lift's height: held
    assert not peg_probe.measure(np.array([0, 2, 2, 2, 2, 1]), env_state, origins, rotations)["dropped"]
    assert peg_probe.measure(np.array([0, 1, 1]), *still_grips(3)) == {"furthest_stage": 1}


def test_table_takes_medians_over_the_inserted_and_the_failed():
    moves = dict(peg_turn_deg=1.0, socket_slip_mm=0.5, socket_turn_deg=0.1, offset_yz_mm=2.0, tilt_deg=5.0)
    report = {"run": "runs/bench/b/runs/bimanual_insertion/act_s0", "gains": "stock", "episodes": [
        {"furthest_stage": 4, "lift": 1, "attempt": 3, "dropped": False, "peg_slip_mm": 1.0, **moves},
        {"furthest_stage": 4, "lift": 1, "attempt": 3, "dropped": False, "peg_slip_mm": 3.0, **moves},
        {"furthest_stage": 3, "lift": 1, "attempt": 3, "dropped": True, "peg_slip_mm": 9.0, **moves},
        {"furthest_stage": 1}]}
    row = peg_probe.table([report]).splitlines()[2]
    assert row == ("| b: act_s0 | stock | 4 | 2 | 3 | 1 | 2.0 / 9.0 | 1.0 / 1.0 | 0.5 / 0.5 | 0.1 / 0.1 | 2.0 / 2.0"
                   " | 5.0 / 5.0 |")
