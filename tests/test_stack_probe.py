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
    assert np.allclose(off["blue_xy_cm"], [3.0, 0.0], atol=1e-5) and np.allclose(off["red_xy_cm"], [0, 0], atol=1e-6)
    left = stack_probe.classify(*episode([0, 1, 2, 3, 3, 3], left_open_at=4, blue_offset=(-0.03, 0.01, 0.044)))
    assert np.allclose(left["blue_xy_cm"], [-3.0, 1.0], atol=1e-5)  # signed: the left arm's side is -x
    fell = stack_probe.classify(*episode([0, 2, 3, 3, 3], left_open_at=3, blue_offset=(0.01, 0.0, 0.05)))
    assert fell["class"] == "released over it, fell" and abs(fell["release_height_cm"] - 1.0) < 1e-6
    # a left command open before stage 3 (the grasp's approach) is not the release
    held = stack_probe.classify(*episode([0, 1, 2, 3, 3], left_open_at=None))
    assert held["class"] == "never released"
    early = episode([0, 1, 2, 3, 3])
    early[1][0, 6] = 1.0
    assert stack_probe.classify(*early)["class"] == "never released"
    # stacked with the gripper opened less than half: stacked, the release at the first step of stage 4
    partly = episode([0, 1, 2, 3, 3, 4, 4])
    partly[1][5:, 6] = 0.4
    assert stack_probe.classify(*partly)["class"] == "stacked" and stack_probe.classify(*partly)["release_step"] == 5
    assert stack_probe.classify(*episode([0, 1, 2, 2]))["class"] == "both lifted, red not placed"
    assert stack_probe.classify(*episode([0, 1, 1]))["class"] == "grasp fails"


def test_the_cubes_offset_in_their_grippers_by_hand():
    stages, action, state = episode([0, 1, 2, 3, 3, 4], left_open_at=4)
    fingers = np.zeros((6, 2, 3))
    fingers[:, 0] = [-0.01, 0.5, 0.1]  # the left hand 1 cm short of the centre, toward its own side
    fingers[:, 1] = [0.03, 0.49, 0.1]  # the right hand 3 cm past it, toward its own side, 1 cm off in y
    out = stack_probe.classify(stages, action, state, fingers)
    # the red cube's at the first step of stage 3 (step 3), the blue one's at its release (step 4)
    assert np.allclose(out["red_in_hand_xy_cm"], [-3.0, 1.0]) and np.allclose(out["right_hand_xy_cm"], [3.0, -1.0])
    assert np.allclose(out["blue_in_hand_xy_cm"], [1.0, 0.0]) and np.allclose(out["left_hand_xy_cm"], [-1.0, 0.0])
    assert "red_in_hand_xy_cm" not in stack_probe.classify(*episode([0, 1, 2, 2]), fingers[:4])


def test_table_counts_the_classes():
    reports = [{"run": "runs/x/act_s0", "gains": "firm", "episodes": [
        {"class": "stacked", "release_offset_cm": 0.2, "release_height_cm": 0.3, "release_offset_xy_cm": [0.2, 0.0],
         "red_xy_cm": [-1.0, 0.0], "blue_xy_cm": [-0.8, 0.0]},
        {"class": "released off the red cube", "release_offset_cm": 3.0, "release_height_cm": 1.0,
         "release_offset_xy_cm": [3.0, -0.4], "red_xy_cm": [-2.0, 0.1], "blue_xy_cm": [1.0, -0.3]},
        {"class": "grasp fails"}]}]
    row = stack_probe.table(reports).splitlines()[2]
    assert row == ("| act_s0 | firm | -0.01 | 3 | 1 | 0 | 1 | 0 | 0 | 1 | 0.2 / 3.0 | 0.3 / 1.0 | +1.6, -0.2 "
                   "| -1.5, +0.1 | -, - | -, - |")
    demos = [{"data": "runs/x/data/stack_stride3_firm_sim", "gains": "firm", "episodes": [
        {"class": "stacked", "release_offset_cm": 0.1, "release_height_cm": 0.4, "release_offset_xy_cm": [0.1, 0.0],
         "red_xy_cm": [0.0, 0.0], "blue_xy_cm": [0.1, 0.0], "right_hand_xy_cm": [3.4, 0.0],
         "left_hand_xy_cm": [-3.3, 0.0], "red_in_hand_xy_cm": [-3.4, 0.0], "blue_in_hand_xy_cm": [3.4, 0.0]}]}]
    assert stack_probe.table(demos).splitlines()[2] == (
        "| demos: stack_stride3_firm_sim | firm | - | 1 | 1 | 0 | 0 | 0 | 0 | 0 | 0.1 / - | 0.4 / - | +0.1, +0.0 "
        "| +0.0, +0.1 | +3.4, -3.3 | -3.4, +3.4 |")
    # an episode a report of before the partial-opening rule called "never released" counts as stacked
    # when it reached stage 4
    partial = [{"run": "act_s2", "episodes": [{"class": "never released", "furthest_stage": 4},
                                              {"class": "never released", "furthest_stage": 3}]}]
    assert "| 2 | 1 | 0 | 0 | 1 | 0 | 0 |" in stack_probe.table(partial).splitlines()[2]
    # reports written before the signed positions were recorded leave their column empty
    old = [{"run": "act_s1", "episodes": [{"class": "stacked", "release_offset_cm": 0.2, "release_height_cm": 0.3,
                                            "release_offset_xy_cm": [0.2, 0.0]}]}]
    assert stack_probe.table(old).splitlines()[2].endswith("| +0.2, +0.0 | -, - | -, - | -, - |")
    # a bench's checkpoint is named with its bench, so two benches' runs of one name stay apart
    assert stack_probe.checkpoint_label("runs/bench/budget10k/runs/bimanual_stack/act_s0") == "budget10k: act_s0"


def test_a_missing_dataset_is_one_line(tmp_path, capsys):
    assert stack_probe.main(["--data", str(tmp_path / "none")]) == 2
    assert capsys.readouterr().err == f"stack_probe: {tmp_path / 'none'} is not a dataset (no meta.json)\n"
