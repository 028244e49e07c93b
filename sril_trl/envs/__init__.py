"""Bimanual ViperX simulations of the SRIL paper's tasks, as TorchRL environments.

Examples:
    >>> from sril_trl.envs import TASKS, make_env
    >>> {"transfer_cube", "bimanual_insertion"} <= set(TASKS)
    True
    >>> env = make_env("bimanual_insertion", obs="state", seed=1)
    >>> env.reset()["observation", "env_state"].shape
    torch.Size([14])
"""
from __future__ import annotations

from typing import Sequence

from sril_trl.envs.aloha import AlohaEnv
from sril_trl.envs.control import GAINS_PRESETS, ServoGains, parse_gains
from sril_trl.envs.tasks import TASKS, Task, get_task

__all__ = ["AlohaEnv", "GAINS_PRESETS", "ServoGains", "parse_gains", "TASKS", "Task", "get_task", "make_env", "run_expert"]


def make_env(
    task: str,
    *,
    obs: str = "state",
    cameras: Sequence[str] = ("top",),
    image_size: tuple[int, int] = (480, 640),
    control: str = "joint",
    seed: int | None = None,
    max_steps: int | None = None,
    terminate_on_success: bool = True,
    strict_success: bool = False,
    gains="stock",
    published_stages: bool = False,
) -> AlohaEnv:
    """A TorchRL env of ``task`` (see :class:`AlohaEnv` for the arguments)."""
    return AlohaEnv(
        task,
        obs=obs,
        cameras=cameras,
        image_size=image_size,
        control=control,
        seed=seed,
        max_steps=max_steps,
        terminate_on_success=terminate_on_success,
        strict_success=strict_success,
        gains=gains,
        published_stages=published_stages,
    )


def run_expert(task: str, seed: int, **kwargs):
    """Record one scripted demonstration; see :func:`sril_trl.envs.experts.run_expert`."""
    from sril_trl.envs.experts import run_expert as _run

    return _run(task, seed, **kwargs)
