"""Per-control-step cost of the simulation, measured side by side in one run.

Every row replays the same workload: the joint targets of one scripted transfer-cube demonstration
(400 control steps: reach, grasp, lift, hand over), so physics runs with real contacts.
Rows: the raw dm_control physics step (10 substeps of 0.002 s), the raw render (mujoco.Renderer, no
shadows, no MSAA, camera ``top``), our TorchRL env in state mode and in pixel mode (one camera) at
120x160 and 480x640, and gym-aloha's ``gym_aloha/AlohaTransferCube-v0`` step (pixels, 480x640, its own
dm_control renderer with the scene's shadows and MSAA).

    python benchmarks/env_step.py [--repeats 2]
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
from tensordict import TensorDict  # noqa: E402

from sril_trl.envs import make_env, run_expert  # noqa: E402
from sril_trl.envs.aloha import SUBSTEPS  # noqa: E402

SEED = 0


def demo():
    episode, ok = run_expert("transfer_cube", SEED)
    assert ok
    return episode["action"], episode["observation", "env_state"][0]


def timed(fn, repeats: int, steps: int) -> float:
    """Best of ``repeats`` runs of ``fn`` (one pass over the demo), in ms per control step."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return 1000 * best / steps


def fresh_env(poses, **kwargs):
    env = make_env("transfer_cube", max_steps=10**6, terminate_on_success=False, **kwargs)
    td = env.reset(TensorDict({"object_poses": poses}, []))
    return env, td


def raw_physics(actions, poses, repeats) -> float:
    def run():
        env, _ = fresh_env(poses)
        for a in actions.double().numpy():
            env._apply_action(a)
            env.physics.step(SUBSTEPS)

    return timed(run, repeats, len(actions))


def raw_render(actions, poses, repeats, size) -> float:
    env, _ = fresh_env(poses)
    renderer = mujoco.Renderer(env.physics.model.ptr, *size)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    states = []
    for a in actions.double().numpy():  # render the demo's states, outside the timed loop
        env._apply_action(a)
        env.physics.step(SUBSTEPS)
        states.append(env.physics.get_state())

    def run():
        for state in states:
            env.physics.set_state(state)
            mujoco.mj_forward(env.physics.model.ptr, env.physics.data.ptr)
            renderer.update_scene(env.physics.data.ptr, "top")
            renderer.render()

    forward_only = timed(
        lambda: [
            (env.physics.set_state(s), mujoco.mj_forward(env.physics.model.ptr, env.physics.data.ptr))
            for s in states
        ],
        repeats,
        len(states),
    )
    return timed(run, repeats, len(states)) - forward_only


def our_env(actions, poses, repeats, **kwargs) -> float:
    def run():
        env, td = fresh_env(poses, **kwargs)
        for a in actions:
            td["action"] = a
            td = env.step(td)["next"]

    return timed(run, repeats, len(actions))


def gym_aloha_env(actions, repeats) -> float | None:
    try:
        import gymnasium as gym
        import gym_aloha  # noqa: F401
    except ImportError:
        return None
    env = gym.make("gym_aloha/AlohaTransferCube-v0", obs_type="pixels_agent_pos", max_episode_steps=10**6)
    acts = actions.numpy()[:100]  # it renders with shadows and MSAA: 100 steps are plenty

    def run():
        env.reset(seed=SEED)
        for a in acts:
            env.step(a)

    return timed(run, repeats, len(acts))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2, help="best of N passes over the demo")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    actions, poses = demo()
    r = args.repeats
    physics = raw_physics(actions, poses, r)
    render_small = raw_render(actions, poses, r, (120, 160))
    render_large = raw_render(actions, poses, r, (480, 640))
    rows = [
        ("raw dm_control physics step (10 substeps)", physics, None),
        ("raw render 120x160 (top)", render_small, None),
        ("raw render 480x640 (top)", render_large, None),
        ("sril_trl env, state", our_env(actions, poses, r, obs="state"), physics),
        ("sril_trl env, pixels 120x160", our_env(actions, poses, r, obs="pixels", image_size=(120, 160)),
         physics + render_small),
        ("sril_trl env, pixels 480x640", our_env(actions, poses, r, obs="pixels", image_size=(480, 640)),
         physics + render_large),
    ]
    aloha = gym_aloha_env(actions, r)
    if aloha is not None:
        rows.append(("gym-aloha AlohaTransferCube-v0 (pixels 480x640)", aloha, physics + render_large))
    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} cores, "
          f"torch threads {torch.get_num_threads()}, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    print(f"workload: the {len(actions)} joint targets of scripted transfer-cube demo seed {SEED}")
    print("| what | ms / control step | vs raw physics + render |")
    print("|---|---:|---:|")
    for name, ms, raw in rows:
        ratio = f"{ms / raw:.2f}x" if raw else ""
        print(f"| {name} | {ms:.2f} | {ratio} |")


if __name__ == "__main__":
    main()
