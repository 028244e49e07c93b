"""Synthetic episodes in the recorded-demo layout, for tests and examples.

The layout is the one :func:`sril_trl.envs.run_expert` produces (TorchRL's TED layout, flat over
steps): ``observation/{qpos,qvel,eeft,env_state,last_action[,image/<cam>]}``, ``action``,
``action_qvel``, ``episode``, ``step``, root ``done``/``terminated``/``truncated`` and the ``next``
entries (observations, ``reward``, ``stage``, ``success``, done flags).

Examples:
    >>> from sril_trl.data.synthetic import synthetic_episode
    >>> ep = synthetic_episode(length=20, episode=3, seed=0)
    >>> ep.batch_size, ep["episode"].unique().tolist(), bool(ep["next", "done"][-1])
    (torch.Size([20]), [3], True)
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDict

from sril_trl import keys

__all__ = ["synthetic_episode", "synthetic_dataset"]


def synthetic_episode(
    length: int,
    *,
    episode: int = 0,
    seed: int = 0,
    env_state_dim: int = 7,
    cameras: Sequence[str] = (),
    image_size: tuple[int, int] = (24, 32),
    dt: float = keys.DT,
) -> TensorDict:
    """One smooth random episode of ``length`` steps (joint targets follow sinusoids).

    ``action`` is the target joint position, ``action_qvel`` its finite difference over ``dt``,
    ``qpos`` lags the target by one step, and ``eeft`` peaks in the middle (a "grasp").
    """
    if length < 2:
        raise ValueError(f"length must be >= 2, got {length}")
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(length + 1, dtype=torch.float32) * dt
    freq = 0.2 + torch.rand(keys.ACTION_DIM, generator=g)
    phase = 2 * math.pi * torch.rand(keys.ACTION_DIM, generator=g)
    target = 0.5 * torch.sin(2 * math.pi * freq * t[:, None] + phase)  # [T+1, 14]
    action = target[1:]
    action_qvel = torch.diff(target, dim=0) / dt
    qpos_all = target  # the robot reaches the target one step later
    qvel_all = torch.cat([torch.zeros(1, keys.ACTION_DIM), action_qvel], 0)
    grasp = torch.exp(-(((t - t[length // 2]) / (0.1 * length * dt + 1e-6)) ** 2))
    eeft_all = torch.stack([grasp, 0.5 * grasp], -1)
    env_state_all = torch.zeros(length + 1, env_state_dim)
    env_state_all[:, 2] = 0.02 + 0.1 * grasp
    last_action_all = torch.cat([target[:1], action], 0)

    def obs(sl):
        o = {
            "qpos": qpos_all[sl].clone(),
            "qvel": qvel_all[sl].clone(),
            "eeft": eeft_all[sl].clone(),
            "env_state": env_state_all[sl].clone(),
            "last_action": last_action_all[sl].clone(),
        }
        if cameras:
            h, w = image_size
            o["image"] = {
                cam: torch.randint(0, 255, (length, 3, h, w), generator=g, dtype=torch.uint8)
                for cam in cameras
            }
        return o

    stage = torch.clamp((torch.arange(1, length + 1) * 5) // length, max=4).long()[:, None]
    done = torch.zeros(length, 1, dtype=torch.bool)
    next_done = done.clone()
    next_done[-1] = True
    td = TensorDict(
        {
            "observation": obs(slice(0, length)),
            "action": action.clone(),
            keys.ACTION_QVEL: action_qvel.clone(),
            keys.EPISODE: torch.full((length,), episode, dtype=torch.int64),
            "step": torch.arange(length),
            "done": done,
            "terminated": done.clone(),
            "truncated": done.clone(),
            "next": {
                "observation": obs(slice(1, length + 1)),
                "reward": stage.float(),
                keys.STAGE: stage,
                keys.SUCCESS: stage == 4,
                "done": next_done,
                "terminated": next_done.clone(),
                "truncated": torch.zeros_like(next_done),
            },
        },
        batch_size=[length],
    )
    return td


def synthetic_dataset(lengths: Sequence[int], **kwargs) -> TensorDict:
    """Episodes of the given lengths concatenated along the step dim (episode ids 0..N-1).

    Examples:
        >>> from sril_trl.data.synthetic import synthetic_dataset
        >>> data = synthetic_dataset([10, 12])
        >>> data.shape, data["episode"].bincount().tolist()
        (torch.Size([22]), [10, 12])
    """
    seed = kwargs.pop("seed", 0)
    return torch.cat(
        [synthetic_episode(n, episode=i, seed=seed + i, **kwargs) for i, n in enumerate(lengths)], 0
    )
