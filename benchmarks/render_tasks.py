"""README images: the start and the success state of one scripted expert episode per task.

For each task, records one expert demonstration (the joint-space replay, as ``sril record`` keeps it)
with pixel observations and writes ``<out>/<task>_start.png`` (the first frame) and
``<out>/<task>_success.png`` (the last frame when the episode ends in stage 4, else the first
stage-4 frame).

    python benchmarks/render_tasks.py                      # the non-ACT tasks, docs/images
    python benchmarks/render_tasks.py --tasks all --camera top --size 240 320
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import imageio.v2 as imageio  # noqa: E402
import torch  # noqa: E402

from sril_trl.envs import TASKS, run_expert  # noqa: E402
from sril_trl.envs.tasks.base import MAX_STAGE  # noqa: E402

NEW_TASKS = ["bimanual_extraction", "bimanual_stack", "transfer_restore", "bimanual_restore", "conveyor_handover"]


def render_task(task: str, out: Path, *, seed: int, camera: str, size: tuple[int, int]) -> tuple[Path, Path]:
    episode, success = run_expert(task, seed, obs="pixels", cameras=(camera,), image_size=size)
    if not success:
        raise RuntimeError(f"the {task} expert failed on seed {seed}; try another --seed")
    frames = episode["next", "observation", "image", camera]
    stage = episode["next", "stage"][:, 0]
    final = -1 if int(stage[-1]) >= MAX_STAGE else int(torch.nonzero(stage >= MAX_STAGE)[0])
    paths = out / f"{task}_start.png", out / f"{task}_success.png"
    for path, frame in zip(paths, (episode["observation", "image", camera][0], frames[final])):
        imageio.imwrite(path, frame.permute(1, 2, 0).numpy())
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=NEW_TASKS, help=f"task ids or 'all' ({sorted(TASKS)})")
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--camera", default="angle")
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    args = parser.parse_args(argv)
    tasks = sorted(TASKS) if args.tasks == ["all"] else args.tasks
    for task in tasks:
        if task not in TASKS:
            parser.error(f"unknown task {task!r}; known tasks: {sorted(TASKS)}")
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    for task in tasks:
        for path in render_task(task, args.out, seed=args.seed, camera=args.camera, size=tuple(args.size)):
            print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
