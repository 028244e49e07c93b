"""benchmarks/stack_probe.py: a stack episode's class and release geometry, by hand."""
import numpy as np
from benchmark_scripts import load_benchmark

stack_probe = load_benchmark("stack_probe")


def episode(stages, left_open_at=None, blue_offset=(0.0, 0.0, 0.044)):
    T = len(stages)
    action = np.zeros((T, 14))
    if left_open_at is not None:
        action[left_open_at:, 6] = 1.0
    state = np.zeros((T, 14))
    state[:, 0:3] = [0.0, 0.5, 0.02]  # the red cube on the table centre
    state[:, 7:10] = state[:, 0:3] + np.asarray(blue_offset)
    return np.asarray(stages), action, state


def test_classes_by_hand():
    stacked = stack_probe.classify(*episode([0, 1, 2, 3, 3, 4], left_open_at=4))
    assert stacked["class"] == "stacked" and stacked["release_step"] == 4
    assert abs(stacked["release_height_cm"] - 0.4) < 1e-6 and stacked["release_offset_cm"] == 0
    off = stack_probe.classify(*episode([0, 1, 2, 3, 3, 3], left_open_at=4, blue_offset=(0.03, 0.0, 0.044)))
    assert off["class"] == "released off the red cube" and abs(off["release_offset_cm"] - 3.0) < 1e-6
    assert np.allclose(off["release_offset_xy_cm"], [3.0, 0.0], atol=1e-5)
    assert abs(off["blue_from_centre_cm"] - 3.0) < 1e-5 and off["red_from_centre_cm"] < 1e-6
    fell = stack_probe.classify(*episode([0, 2, 3, 3, 3], left_open_at=3, blue_offset=(0.01, 0.0, 0.05)))
    assert fell["class"] == "released over it, fell" and abs(fell["release_height_cm"] - 1.0) < 1e-6
    # a left command open before stage 3 (the grasp's approach) is not the release
    held = stack_probe.classify(*episode([0, 1, 2, 3, 3], left_open_at=None))
    assert held["class"] == "never released"
    early = episode([0, 1, 2, 3, 3])
    early[1][0, 6] = 1.0
    assert stack_probe.classify(*early)["class"] == "never released"
    assert stack_probe.classify(*episode([0, 1, 2, 2]))["class"] == "both lifted, red not placed"
    assert stack_probe.classify(*episode([0, 1, 1]))["class"] == "grasp fails"


def test_table_counts_the_classes():
    reports = [{"run": "runs/x/act_s0", "gains": "firm", "episodes": [
        {"class": "stacked", "release_offset_cm": 0.2, "release_height_cm": 0.3},
        {"class": "released off the red cube", "release_offset_cm": 3.0, "release_height_cm": 1.0},
        {"class": "grasp fails"}]}]
    row = stack_probe.table(reports).splitlines()[2]
    assert row == "| act_s0 | firm | -0.01 | 3 | 1 | 0 | 1 | 0 | 0 | 1 | 0.2 / 3.0 | 0.3 / 1.0 |"
    # a bench's checkpoint is named with its bench, so two benches' runs of one name stay apart
    assert stack_probe.checkpoint_label("runs/bench/budget10k/runs/bimanual_stack/act_s0") == "budget10k: act_s0"
