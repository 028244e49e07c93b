"""Per-control-step cost of the simulation, measured side by side in one run.

Rows: the raw dm_control physics step (10 substeps of 0.002 s), the raw render (mujoco.Renderer, no
shadows, no MSAA), our TorchRL env in state mode and in pixel mode (one camera) at 120x160 and 480x640,
and gym-aloha's ``gym_aloha/AlohaTransferCube-v0`` step (pixels, 480x640, dm_control's renderer).

    python benchmarks/env_step.py [--steps 200]
"""
from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from sril_trl.envs import make_env  # noqa: E402
from sril_trl.envs.aloha import START_ARM_POSE, SUBSTEPS  # noqa: E402
from sril_trl.envs.scene import compile_physics  # noqa: E402
from sril_trl.envs.tasks import get_task  # noqa: E402

HOLD_ACTION = torch.tensor(np.r_[START_ARM_POSE[:6], 1.0, START_ARM_POSE[8:14], 1.0], dtype=torch.float32)


def per_step_ms(fn, steps: int, warmup: int = 10) -> float:
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(steps):
        fn()
    return 1000 * (time.perf_counter() - start) / steps


def raw_physics(steps: int) -> float:
    physics = compile_physics(get_task("transfer_cube").build_spec("joint"))
    physics.data.ctrl[:] = START_ARM_POSE
    return per_step_ms(lambda: physics.step(SUBSTEPS), steps)


def raw_render(steps: int, size: tuple[int, int]) -> float:
    physics = compile_physics(get_task("transfer_cube").build_spec("joint"))
    renderer = mujoco.Renderer(physics.model.ptr, *size)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False

    def render():
        renderer.update_scene(physics.data.ptr, "top")
        renderer.render()

    return per_step_ms(render, steps)


def our_env(steps: int, **kwargs) -> float:
    env = make_env("transfer_cube", seed=0, max_steps=10**6, **kwargs)
    td = env.reset()
    td["action"] = HOLD_ACTION

    def step():
        nonlocal td
        out = env.step(td)
        td = out["next"]
        td["action"] = HOLD_ACTION

    return per_step_ms(step, steps)


def gym_aloha_env(steps: int) -> float | None:
    try:
        import gymnasium as gym
        import gym_aloha  # noqa: F401
    except ImportError:
        return None
    env = gym.make("gym_aloha/AlohaTransferCube-v0", obs_type="pixels_agent_pos", max_episode_steps=10**6)
    env.reset(seed=0)
    action = HOLD_ACTION.numpy()
    return per_step_ms(lambda: env.step(action), steps)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    n = args.steps
    physics = raw_physics(n)
    render_small, render_large = raw_render(n, (120, 160)), raw_render(n, (480, 640))
    rows = [
        ("raw dm_control physics step (10 substeps)", physics, None),
        ("raw render 120x160 (top)", render_small, None),
        ("raw render 480x640 (top)", render_large, None),
        ("sril_trl env, state", our_env(n, obs="state"), physics),
        ("sril_trl env, pixels 120x160", our_env(n, obs="pixels", image_size=(120, 160)), physics + render_small),
        ("sril_trl env, pixels 480x640", our_env(n, obs="pixels", image_size=(480, 640)), physics + render_large),
    ]
    aloha = gym_aloha_env(max(n // 4, 20))
    if aloha is not None:
        rows.append(("gym-aloha AlohaTransferCube-v0 (pixels 480x640)", aloha, physics + render_large))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"torch threads {torch.get_num_threads()}, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    print("| what | ms / control step | vs raw physics + render |")
    print("|---|---:|---:|")
    for name, ms, raw in rows:
        ratio = f"{ms / raw:.2f}x" if raw else ""
        print(f"| {name} | {ms:.2f} | {ratio} |")


if __name__ == "__main__":
    main()
