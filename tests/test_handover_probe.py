"""benchmarks/handover_probe.py's classification of a transfer-and-restore episode, on hand-made traces."""
import numpy as np
from benchmark_scripts import load_benchmark

probe = load_benchmark("handover_probe")
T = 12


def trace(stages, left_close_at=None, right_open_at=None, cube_z=0.2):
    """Stages per step; the left command closes (0) from ``left_close_at``, the right opens (1) from
    ``right_open_at``; the cube at height ``cube_z`` (an array or a constant)."""
    action = np.zeros((T, 14))
    action[:, probe.LEFT] = 1.0  # open
    if left_close_at is not None:
        action[left_close_at:, probe.LEFT] = 0.0
    if right_open_at is not None:
        action[right_open_at:, probe.RIGHT] = 1.0
    qpos, eeft = np.full((T, 14), 0.6), np.full((T, 2), 9.0)
    return np.asarray(stages), action, np.broadcast_to(cube_z, (T,)).astype(float), qpos, eeft


def test_classes():
    lifted = [0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]
    assert probe.classify(*trace(lifted))["class"] == "lifted, left never touches"
    touched = [0, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2, 2]
    assert probe.classify(*trace(touched))["class"] == "left never closes"
    assert probe.classify(*trace(touched, left_close_at=5))["class"] == "right never opens"
    falls = np.array([0.2] * 8 + [0.02] * 4)
    dropped = probe.classify(*trace(touched, left_close_at=5, right_open_at=7, cube_z=falls))
    assert dropped["class"] == "cube dropped" and dropped["close_to_open"] == 2 and dropped["first_touch"] == 3
    assert dropped["left_at_right_open"] == {"command": 0.0, "opening": 0.6, "force": 9.0}
    assert probe.classify(*trace(touched, left_close_at=5, right_open_at=7))["class"] == "left misses"
    held = probe.classify(*trace([0, 1, 1, 2, 2, 2, 3, 3, 3, 3, 3, 3], left_close_at=4, right_open_at=5))
    assert held["class"] == "held by the left, not restored" and held["touch_to_held"] == 3
    assert probe.classify(*trace([0, 1, 2, 2, 3, 3, 0, 0, 4, 4, 4, 4], left_close_at=3))["class"] == "restored"


def test_table_counts_and_openings():
    episodes = [{"class": "cube dropped", "left_at_right_open": {"opening": 0.2}},
                {"class": "cube dropped", "left_at_right_open": {"opening": 0.3}},
                {"class": "restored", "left_at_right_open": {"opening": 0.6}}]
    report = {"run": "runs/x/act_s0", "gains": "firm", "episodes": episodes,
              "classes": {"cube dropped": 2, "restored": 1}}
    row = probe.table([report]).splitlines()[2]
    assert row == "| act_s0 | firm | 3 | 1 | 0 | 2 | 0 | 0 | 0 | 0 | 0 | 0.25 / 0.60 |"


def restore_trace(left_open_at=None, cube_end=(0.0, 0.5, 0.2), restored=False):
    """Held by the left from step 4 (stage 3); the box at (0, 0.5) on the table, upright; the left command
    opens from ``left_open_at``; the cube at (0.01, 0.5, 0.1) until step 8, then at ``cube_end``."""
    stage = np.array([0, 1, 2, 2, 3, 3, 3, 3, 3, 3, 3, 4 if restored else 3])
    action = np.zeros((T, 14))
    if left_open_at is not None:
        action[left_open_at:, probe.LEFT] = 1.0
    env_state = np.zeros((T, 14))
    env_state[:, 7:10] = (0.0, 0.5, 0.003)
    env_state[:, 10] = 1.0  # the box upright (identity quaternion)
    env_state[:8, 0:3] = (0.01, 0.5, 0.1)
    env_state[8:, 0:3] = cube_end
    return probe.classify_restore(stage, action, env_state)


def test_restore_classes():
    assert restore_trace()["restore"] == "never released" and "release_offset_cm" not in restore_trace()
    outside = restore_trace(left_open_at=6, cube_end=(0.1, 0.5, 0.02))
    assert outside["restore"] == "released outside the box"
    # released at step 6: the cube 1 cm off the box centre, 10 - 0.3 - 2.7 = 7 cm over the walls' tops
    assert outside["release_offset_cm"] == 1.0 and outside["release_height_cm"] == 7.0
    assert restore_trace(left_open_at=6, cube_end=(0.05, 0.5, 0.055))["restore"] == "released on the rim"
    assert restore_trace(left_open_at=6, cube_end=(0.0, 0.5, 0.025))["restore"] == "released inside, not restored"
    assert restore_trace(left_open_at=6, cube_end=(0.0, 0.5, 0.025), restored=True)["restore"] == "restored"


def test_restore_table():
    episodes = [{"class": "restored", "restore": "restored", "release_offset_cm": 0.5, "release_height_cm": 2.0,
                 "release_xy_cm": [-15.0, 50.0], "fingers_xy_cm": [-21.0, 50.0], "held_cube_xy_cm": [1.0, 50.0]},
                {"class": "held by the left, not restored", "restore": "released outside the box",
                 "release_offset_cm": 5.0, "release_height_cm": 3.0, "release_xy_cm": [-18.0, 50.0],
                 "fingers_xy_cm": [-22.0, 50.0]},
                {"class": "held by the left, not restored", "restore": "never released"},
                {"class": "cube dropped"}]
    row = probe.restore_table([{"run": "runs/x/act_s0", "gains": "stock", "episodes": episodes}]).splitlines()[2]
    assert row == "| act_s0 | stock | 3 | 1 | 1 | 1 | 0 | 0 | 0.5 / 5.0 | 2.0 / 3.0 | 6.0 / 4.0 | 1.0 / - |"


def test_grasp_depth_rows_count_restores_and_the_failed_offsets():
    grasp = load_benchmark("grasp_depth")
    held = {"class": "held by the left, not restored", "max_stage": 3}
    seed0 = [{**held, "restore": "released outside the box", "release_xy_cm": [-18.0, 50.0], "box_xy_cm": [-15.0, 50.0],
              "fingers_xy_cm": [-22.0, 50.0]},
             {"class": "restored", "max_stage": 4, "restore": "restored", "release_xy_cm": [-15.0, 50.0],
              "box_xy_cm": [-15.0, 50.0], "fingers_xy_cm": [-21.0, 50.0]}]
    seed1 = [{**held, "restore": "released on the rim", "release_xy_cm": [-14.0, 40.0], "box_xy_cm": [-10.0, 40.0],
              "fingers_xy_cm": [-18.0, 40.0]}, {"class": "no touch", "max_stage": 0}]
    row = grasp.row(0.02, [{"episodes": seed0}, {"episodes": seed1}])
    assert row["episodes"] == 4 and row["held"] == 3 and row["restored"] == 1 and row["per_seed"] == [1, 0]
    assert row["fail_offset_x_cm"] == -3.5  # the median of -3 and -4
    # the cube sits 4, 6 and 4 cm ahead of the fingers: sd sqrt(8/9)
    assert abs(row["cube_to_fingers_x_cm_sd"] - (8 / 9) ** 0.5) < 1e-12
    line = grasp.table([row]).splitlines()[2]
    assert line == "| +-2 cm | 4 | 3 | 1 (25%) | 1/0 | 1 / 1 | -3.5 |"


def test_checkpoint_names():
    assert probe.checkpoint_name("None") == "scripted expert"
    assert probe.checkpoint_name("runs/bench/x/act_s0") == "act_s0"
    assert probe.checkpoint_name("runs/curves/runs/t/act_small_d50_s0/steps/10000") == "act_small_d50_s0 @10000"
