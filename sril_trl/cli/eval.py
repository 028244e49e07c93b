"""``sril eval``: seeded rollouts of a trained policy under one execution variant."""
from __future__ import annotations

import json
from pathlib import Path

from sril_trl.cli.common import add_gains_argument, add_latency_arguments, positive_int
from sril_trl.cli.config_args import add_config_arguments, config_kwargs
from sril_trl.cli.train import add_sampler_arguments, apply_sampler_arguments


#: the SRILOffload settings every command that executes a policy takes as flags (from OffloadConfig's fields)
OFFLOAD_FLAGS = ("m", "cot", "mced", "mcod")


def add_offload_arguments(p) -> None:
    """``--m --cot --mced --mcod``, derived from :class:`~sril_trl.transforms.offload_config.OffloadConfig`
    (shared by ``eval``, ``sweep-cot``, ``bench`` and ``latency-sweep``)."""
    from sril_trl.transforms.offload_config import OffloadConfig

    g = p.add_argument_group("SRILOffload (defaults: the mode's presets)")
    add_config_arguments(g, OffloadConfig, only=OFFLOAD_FLAGS)


def offload_kwargs(args) -> dict:
    """The offload flags given on the command line (the others are left to the mode's presets)."""
    from sril_trl.transforms.offload_config import OffloadConfig

    return config_kwargs(args, OffloadConfig, only=OFFLOAD_FLAGS)


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a trained policy (success, stages, time, policy calls)")
    p.add_argument("--run", required=True, help="run directory or checkpoint file")
    p.add_argument("--task", required=True, help="task to evaluate on (must be the checkpoint's)")
    p.add_argument("--variant", choices=("act_chunk", "act_te", "sril"), default="sril", help="execution mode")
    p.add_argument("--episodes", type=positive_int, default=50, help="evaluation episodes")
    p.add_argument("--seed", type=int, default=100_000, help="first episode seed")
    p.add_argument("--max-steps", type=positive_int, default=None, help="episode length (default: the task's)")
    p.add_argument("--video", default=None, help="save the first episode as .mp4 or .gif")
    p.add_argument("--out", default=None, help="JSON report path")
    add_gains_argument(p, default=None, help_text="servos (default: the checkpoint's): stock, high, firm or "
                       "arm=A,gripper=G,damping=D,force=F")
    p.add_argument("--feedforward", action="store_true",
                   help="execute the chunk's velocities too (velocity feed-forward, control=joint_velocity; "
                   "sril preset, servos with damping > 0)")
    add_offload_arguments(p)
    add_latency_arguments(p)
    p.add_argument("--no-calibration", action="store_true",
                   help="sril variant: ignore RUN/calibration.json (sril calibrate) and use the mode's defaults")
    add_sampler_arguments(p)
    p.add_argument("--workers", type=positive_int, default=1,
                   help="processes on this machine sharing the episodes (each keeps its seed: the same episodes as "
                   "one process); under torchrun the episodes are shared by its ranks instead")
    p.set_defaults(func=run)


def format_summary(report: dict) -> str:
    s = {k: (float("nan") if v is None else v) for k, v in report["summary"].items()}
    lo, hi = s["success_ci95"]
    stages = ", ".join(f"{k} {100 * v:.1f}%" for k, v in s["stage_rates"].items())
    offload = report.get("offload", {})
    latency = ""
    if offload.get("delay", 0) != 0:
        latency = (f" [delay {offload['delay']}, {offload['execution']}: {s['delay_mean']:.2f} steps per call, "
                   f"{s['held_steps_mean']:.1f} held steps]")
    return (
        f"{report['task']} / {report['variant']}{latency}: success {100 * s['success_rate']:.1f}% "
        f"[95% CI {100 * lo:.1f}-{100 * hi:.1f}] over {s['episodes']} episodes ({stages}); on successes: "
        f"{s['steps_mean']:.1f} steps, robot time {s['robot_time_s']:.2f} s, loop time {s['loop_time_s']:.2f} s, "
        f"{s['policy_calls_mean']:.1f} policy calls, {s['rendered_frames_mean']:.1f} frames, wall {s['wall_s']:.2f} s"
    )


def run(args) -> int:
    from sril_trl.evaluation import evaluate
    from sril_trl.modules import load_policy

    from sril_trl.evaluation.calibrate import with_calibration
    from sril_trl.evaluation.rollout import policy_gains

    policy = apply_sampler_arguments(load_policy(args.run, task=args.task), args)
    kwargs = {**offload_kwargs(args), "delay": args.delay, "execution": args.execution}
    if args.variant == "sril" and not args.no_calibration:
        kwargs = with_calibration(kwargs, args.run, args.task, policy_gains(policy, args.gains))
    from sril_trl import distributed

    with distributed.process_group("cpu"):  # under torchrun: this rank's share of the episodes
        report = evaluate(policy, args.task, args.variant, episodes=args.episodes, seed=args.seed,
                          max_steps=args.max_steps, video=args.video, gains=args.gains,
                          feedforward=args.feedforward, workers=args.workers, **kwargs)
    if report is None:  # a torchrun rank other than 0: rank 0 reports
        return 0
    report["checkpoint"] = str(args.run)
    print(format_summary(report))
    if args.out:
        from sril_trl.data.demos import atomic_write_json

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(report, args.out)
    return 0
