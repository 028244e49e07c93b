"""Tensordict keys shared by the envs, datasets, policies and transforms.

The VLA keys come from :mod:`torchrl.data.vla.schema`; the rest are this library's.

Examples:
    >>> from sril_trl import keys
    >>> keys.QPOS
    ('observation', 'qpos')
    >>> keys.ACTION_CHUNK_KEY
    ('vla_action', 'chunk')
"""
from __future__ import annotations

from torchrl.data.vla.schema import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    OBSERVATION_KEY,
)

__all__ = [
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_KEY",
    "IMAGE_KEY",
    "OBSERVATION_KEY",
    "QPOS",
    "QVEL",
    "EEFT",
    "ENV_STATE",
    "LAST_ACTION",
    "ACTION_QVEL",
    "STAGE",
    "SUCCESS",
    "SKIP_RENDER",
    "RENDERED",
    "EPISODE",
    "POLICY_TIME",
    "image_key",
    "ARM_DOF",
    "ACTION_DIM",
    "DT",
]

#: joint positions, 14 = per arm 6 joints + 1 normalized gripper (0 closed, 1 open)
QPOS = (OBSERVATION_KEY, "qpos")
#: joint velocities (14, gripper velocity normalized like the gripper position)
QVEL = (OBSERVATION_KEY, "qvel")
#: one gripper force magnitude per arm (2), from the finger actuator forces
EEFT = (OBSERVATION_KEY, "eeft")
#: object poses: free-joint qpos of every object (7 each)
ENV_STATE = (OBSERVATION_KEY, "env_state")
#: the last joint command sent to the robot (14); the start pose after a reset
LAST_ACTION = (OBSERVATION_KEY, "last_action")
#: target joint velocities of a recorded demonstration (14), finite difference of ``action``
ACTION_QVEL = "action_qvel"
#: integer task stage 0..4 reached at this step (4 = success)
STAGE = "stage"
#: bool, stage 4 reached
SUCCESS = "success"
#: env input (bool [1]): True = the caller will not read this step's images, do not render
SKIP_RENDER = "skip_render"
#: env output (bool [1]): True when this step's images were rendered
RENDERED = "rendered"
#: int64 episode index of a recorded step (TED layout)
EPISODE = "episode"
#: float [1]: wall time (s) of the policy call that wrote this step's chunk (evaluation's TimedPolicy)
POLICY_TIME = ("timing", "policy_s")

ARM_DOF = 7
ACTION_DIM = 14
DT = 0.02


def image_key(camera: str) -> tuple[str, str, str]:
    """The observation key of a camera's uint8 [3, H, W] image."""
    return (*IMAGE_KEY, camera)
