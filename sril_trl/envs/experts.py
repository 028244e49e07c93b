"""Scripted end-effector experts and their joint-space replays (ACT's recipe).

1. Roll the task's end-effector waypoints out in the mocap scene;
2. take the joint trajectory it produced, with the gripper entries replaced by the normalized
   gripper commands;
3. replay that trajectory as joint targets in the joint-space env and keep it only if the replay
   reaches stage 4.

Examples:
    >>> from sril_trl.envs import run_expert
    >>> episode, success = run_expert("transfer_cube", seed=0)
    >>> success, episode.batch_size, episode["action_qvel"].shape
    (True, torch.Size([400]), torch.Size([400, 14]))
"""
from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from sril_trl import keys
from sril_trl.envs.aloha import AlohaEnv
from sril_trl.envs.robot import INIT_MOCAP_LEFT, INIT_MOCAP_RIGHT
from sril_trl.envs.tasks import get_task
from sril_trl.envs.tasks.base import MAX_STAGE, interpolate_waypoints

__all__ = ["ee_trajectory", "ee_rollout", "replay_joint_trajectory", "replay_demonstration", "run_expert"]

logger = logging.getLogger(__name__)


def ee_trajectory(task_name: str, object_poses: np.ndarray, n_steps: int) -> np.ndarray:
    """The expert's per-step end-effector actions [n_steps, 16] for the given object poses."""
    task = get_task(task_name)
    left, right = task.expert_waypoints(INIT_MOCAP_LEFT, INIT_MOCAP_RIGHT, np.asarray(object_poses))
    return np.concatenate(
        [interpolate_waypoints(left, n_steps), interpolate_waypoints(right, n_steps)], axis=1
    )


def ee_rollout(task_name: str, seed: int, max_steps: int | None = None):
    """Run the scripted expert in the mocap scene.

    Returns:
        (joint_trajectory [T, 14], object_poses, max_stage): joint targets for a replay (ACT: the
        qpos observed before each step, grippers replaced by their normalized commands).
    """
    if max_steps is None:
        max_steps = get_task(task_name).demo_length
    env = AlohaEnv(task_name, control="ee", seed=seed, max_steps=max_steps, terminate_on_success=False)
    td = env.reset()
    poses = td["observation", "env_state"].double().numpy()
    n = env.max_steps
    actions = torch.as_tensor(ee_trajectory(task_name, poses, n), dtype=torch.float32)
    joint_traj = np.empty((n, keys.ACTION_DIM))
    max_stage = 0
    for t in range(n):
        joint_traj[t] = td["observation", "qpos"].double().numpy()
        joint_traj[t, [6, 13]] = env.gripper_ctrl()
        td["action"] = actions[t]
        td = env.step(td)["next"]
        max_stage = max(max_stage, int(td["stage"]))
        if bool(td["fault"]):
            break
    env.close()
    return joint_traj, poses, max_stage


def replay_joint_trajectory(
    task_name: str,
    joint_traj: np.ndarray,
    object_poses: np.ndarray,
    *,
    obs: str = "state",
    cameras: Sequence[str] = ("top",),
    image_size: tuple[int, int] = (480, 640),
    gains="stock",
) -> TensorDict:
    """Replay joint targets in the joint-space env (servos ``gains``) from the given object poses; a TED
    rollout [T]."""
    env = AlohaEnv(
        task_name,
        obs=obs,
        cameras=cameras,
        image_size=image_size,
        max_steps=len(joint_traj),
        terminate_on_success=False,
        gains=gains,
    )
    td = env.reset(TensorDict({"object_poses": torch.as_tensor(object_poses)}, []))
    actions = torch.as_tensor(joint_traj, dtype=torch.float32)
    step = iter(range(len(actions)))

    def replay(tensordict):
        return tensordict.set("action", actions[next(step)])

    rollout = env.rollout(
        len(actions), policy=replay, tensordict=td, auto_reset=False, break_when_any_done=True
    )
    env.close()
    return rollout


def run_expert(
    task: str,
    seed: int,
    *,
    obs: str = "state",
    cameras: Sequence[str] = ("top",),
    image_size: tuple[int, int] = (480, 640),
    episode: int = 0,
    max_steps: int | None = None,
    gains="stock",
) -> tuple[TensorDict, bool]:
    """Record one demonstration of ``task`` with object poses drawn from ``seed``, replayed on the servos
    ``gains`` (:class:`~sril_trl.envs.control.ServoGains`).

    Returns:
        (episode, success): the joint-space replay in TED layout with ``action``, ``action_qvel``
        (target joint velocities: backward finite difference of the targets,
        ``(action[t] - last_action[t]) / DT``), ``episode`` and ``step``;
        ``success`` is True when the replay reached stage 4.
    """
    joint_traj, poses, ee_stage = ee_rollout(task, seed, max_steps=max_steps)
    if ee_stage < MAX_STAGE:
        logger.debug("%s seed %d: the end-effector rollout itself failed (stage %d)", task, seed, ee_stage)
    return replay_demonstration(
        task, joint_traj, poses, obs=obs, cameras=cameras, image_size=image_size, episode=episode, gains=gains
    )


def replay_demonstration(
    task: str,
    joint_traj: np.ndarray,
    object_poses: np.ndarray,
    *,
    obs: str = "state",
    cameras: Sequence[str] = ("top",),
    image_size: tuple[int, int] = (480, 640),
    episode: int = 0,
    gains="stock",
) -> tuple[TensorDict, bool]:
    """Replay joint targets and return them as a demonstration: (episode, reached stage 4)."""
    rollout = replay_joint_trajectory(
        task, joint_traj, object_poses, obs=obs, cameras=cameras, image_size=image_size, gains=gains
    )
    n = rollout.shape[0]
    success = bool((rollout["next", "stage"] >= MAX_STAGE).any()) and not bool(
        rollout["next", "fault"].any()
    )
    qvel = (rollout["action"].double() - rollout[keys.LAST_ACTION].double()) / keys.DT
    rollout[keys.ACTION_QVEL] = qvel.float()
    rollout[keys.EPISODE] = torch.full((n,), episode, dtype=torch.int64)
    rollout["step"] = torch.arange(n)
    # the replay's own bookkeeping keys are not part of a demonstration
    for key in (keys.SKIP_RENDER, ("next", keys.SKIP_RENDER)):
        rollout.pop(key, None)
    return rollout, success
