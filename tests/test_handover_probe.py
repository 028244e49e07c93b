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
