"""The bimanual ViperX 300 robot of the ACT/ALOHA sim: start pose, grippers, mocap frames, geom names.

A leaf module: it imports nothing else from :mod:`sril_trl.envs`, so the env (:mod:`sril_trl.envs.aloha`),
the tasks and the scripted experts all import it at their top. The values are gym-aloha's
(``gym_aloha.constants``) unless said otherwise.

Examples:
    >>> from sril_trl.envs.robot import GRIPPER_OPEN, START_ARM_POSE, gripper_normalize
    >>> START_ARM_POSE.shape
    (16,)
    >>> float(gripper_normalize(GRIPPER_OPEN))
    1.0
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "START_ARM_POSE",
    "GRIPPER_CLOSE",
    "GRIPPER_OPEN",
    "INIT_MOCAP_LEFT",
    "INIT_MOCAP_RIGHT",
    "ARM_JOINTS",
    "LEFT_FINGERS",
    "RIGHT_FINGERS",
    "LEFT_BASE",
    "gripper_normalize",
    "gripper_unnormalize",
]

#: the arms' start pose: per arm 6 joints (rad) and the two finger positions (m), left then right
START_ARM_POSE = np.array(
    [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239] * 2, dtype=np.float64
)
GRIPPER_CLOSE = 0.01844  # puppet finger position, closed
GRIPPER_OPEN = 0.05800  # puppet finger position, open
#: gym-aloha's initial mocap poses (xyz, quat wxyz) of the end-effector scenes
INIT_MOCAP_LEFT = np.array([-0.31718881, 0.5, 0.29525084, 1, 0, 0, 0])
INIT_MOCAP_RIGHT = np.array([0.31718881, 0.49999888, 0.29525084, 1, 0, 0, 0])
#: arm joints per arm (the gripper excluded)
ARM_JOINTS = 6
#: the finger geoms of each gripper
LEFT_FINGERS = ("vx300s_left/10_left_gripper_finger", "vx300s_left/10_right_gripper_finger")
RIGHT_FINGERS = ("vx300s_right/10_left_gripper_finger", "vx300s_right/10_right_gripper_finger")
#: xy of the left arm's base (gym-aloha's vx300s_left body)
LEFT_BASE = np.array([-0.469, 0.5])


def gripper_normalize(x):
    """Finger position (m) -> normalized gripper (0 closed, 1 open)."""
    return (x - GRIPPER_CLOSE) / (GRIPPER_OPEN - GRIPPER_CLOSE)


def gripper_unnormalize(x):
    """Normalized gripper (0 closed, 1 open) -> finger position (m)."""
    return x * (GRIPPER_OPEN - GRIPPER_CLOSE) + GRIPPER_CLOSE
