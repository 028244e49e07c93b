"""Which part of the stiff servos gives a recorded-data policy its success back? (issue 27, item 4)

A policy trained on stride-3 demos recorded on the stock servos succeeds far more often on the stiff
``high`` servos (kp x3, damping 0.01 s, force limits x3) than on the stock ones it was recorded on (insertion:
82% against 28% on the reported seeds at 10000 steps). This script runs the same checkpoints on servos that
change one part of ``high`` at a time (the grippers' kp, the arms' kp, the damping, the force limits), with the
COT/MCOD calibrated for one servo setting held fixed for every row, so that only the servos differ. Validation
seeds only (200000..), the ``sril`` execution.

Usage::

    .venv/bin/python benchmarks/servo_components.py --task bimanual_insertion \\
        --run runs/bench/recorded10k/runs/bimanual_insertion/act_stride3_stock_s0,... \\
        --servos "stock;high;gripper=3;arm=3;arm=3,damping=0.01,force=3;force=3" --episodes 20 [--json out.json]
    .venv/bin/python benchmarks/servo_components.py --plot out.json ... --png servos.png   # no evaluation
    .venv/bin/python benchmarks/servo_components.py --task bimanual_insertion --step-response \
        --servos "stock;high;stock,boost=1,boost_clip=0.03,boost_gripper=1" --step-sizes 0.01,0.03,0.1   # no policy

``--servos`` is a ``;``-separated list of ``sril eval --gains`` settings (a preset or ``arm=3,force=3``), each
optionally with ``@GAIN`` (all 14 position dims), ``@GAIN:arm`` (the arm joints only) or ``@GAIN:waist+shoulder``
(the named joints of both arms): the same servos with a
:class:`CommandBoost` of that gain, a stiffer servo made in software at
the control rate (``stock@2`` pushes as ``arm=3,gripper=3`` would at each step's start, up to the stock force limits;
the stock servos have no damping, and an outer loop sampled every 20 ms can make them ring instead);
``@GAIN:JOINTS:CLIP`` clips the boosted error to CLIP rad, and several ``@`` boosts of disjoint joints combine.
A gains text with the boost fields (``stock,boost=1,boost_clip=0.03,boost_gripper=1``, :class:`ServoGains`) makes
the same clipped boost inside the env, as ``sril eval`` and ``sril bench`` run it. A row counts the episodes that
faulted and those in which MuJoCo reset a state whose accelerations blew up (``unstable``).

``--step-response``: no policy; the fraction of a small step of each arm joint's target covered after 1-15
control steps, from rest, under each setting (``--step-sizes``).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Compose, Transform

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling script, when loaded by path (tests)
from command_lead import evaluate_with, pooled  # noqa: E402

from sril_trl.envs.control import parse_gains  # noqa: E402
from sril_trl.keys import ACTION_DIM, ACTION_KEY, DT, QPOS  # noqa: E402


def mujoco_version() -> str:
    import mujoco

    return mujoco.__version__
from sril_trl.transforms.settle import ARM_DIMS  # noqa: E402


class CommandBoost(Transform):
    """A stiffer servo in software: executes ``a + gain * (a - q)`` on the ``dims`` of the position command
    ``a`` (``q``: the observed joint positions in the step's input, the latest observation on an offloaded step
    too, since it sits under the offload). A servo of stiffness kp then pushes with ``(1 + gain) kp (a - q)``
    when the command is sent. With ``clip``, the boosted error is clamped to ``[-clip, clip]`` (rad): the small
    errors a slow servo leaves behind get the push, a large move is sent as planned plus at most
    ``gain * clip``.

    Args:
        gain: the extra stiffness, as a multiple of the servo's own (>= 0; 0 is the identity, 2 makes a
            servo act three times as stiff).
        dims: the position dims that are boosted (e.g. :data:`~sril_trl.transforms.settle.ARM_DIMS`);
            default all 14 (the grippers' normalised positions too, which the action shares with the
            observation).
        action_key: the action entry (positions first; velocity dims after them are left alone).
        qpos_key: the observed joint positions, in the action's units.
        clip: bound of the boosted error (rad, > 0); None: unbounded.
    """

    def __init__(self, gain: float, dims: Sequence[int] | None = None, action_key: NestedKey = ACTION_KEY,
                 qpos_key: NestedKey = QPOS, clip: float | None = None):
        if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not gain >= 0:
            raise ValueError(f"CommandBoost: gain must be a number >= 0, got {gain!r}")
        if clip is not None and (isinstance(clip, bool) or not isinstance(clip, (int, float)) or not clip > 0):
            raise ValueError(f"CommandBoost: clip must be a number > 0 or None, got {clip!r}")
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.gain = float(gain)
        self.clip = None if clip is None else float(clip)
        dims = list(range(ACTION_DIM)) if dims is None else list(dims)
        if not dims or any(not 0 <= d < ACTION_DIM for d in dims):
            raise ValueError(f"CommandBoost: dims must be position dims in [0, {ACTION_DIM}), got {dims}")
        self.dims = dims
        self.action_key, self.qpos_key = action_key, qpos_key

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.gain == 0.0:
            return tensordict
        qpos = tensordict.get(self.qpos_key, None)
        if qpos is None:
            raise KeyError(f"CommandBoost needs the observed joint positions {self.qpos_key!r} in the step's "
                           f"input; it has {sorted(map(str, tensordict.keys(True, True)))}")
        action = tensordict.get(self.action_key)
        dims = self.dims
        error = action[..., dims] - qpos[..., dims].to(action.dtype)
        if self.clip is not None:
            error = error.clamp(-self.clip, self.clip)
        boosted = action.clone()
        boosted[..., dims] = action[..., dims] + self.gain * error
        return tensordict.set(self.action_key, boosted)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gain={self.gain}, dims={self.dims}, clip={self.clip})"


#: the joints of one arm, in the order of its 7 position dims (the left arm's dims 0-6, the right arm's 7-13)
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")


def boost_dims(joints: str) -> list[int] | None:
    """The position dims a boost's ``:JOINTS`` names, on both arms: ``""`` all 14 (None), ``"arm"`` the six arm
    joints, else ``+``-separated joint names.

    Examples:
        >>> boost_dims("waist+shoulder")
        [0, 1, 7, 8]
        >>> boost_dims("arm") == list(ARM_DIMS)
        True
    """
    if not joints:
        return None
    if joints == "arm":
        return list(ARM_DIMS)
    names = joints.split("+")
    unknown = [n for n in names if n not in ARM_JOINTS]
    if unknown:
        raise ValueError(f"unknown joints {unknown} in a boost; known: arm or {'+'.join(ARM_JOINTS)}")
    return sorted(ARM_JOINTS.index(n) + arm for n in names for arm in (0, 7))


def parse_setting(text: str):
    """``"stock@2:arm"`` -> (the stock ServoGains, a CommandBoost(2, ARM_DIMS)); ``"stock@1:waist+shoulder"``
    boosts those joints of both arms, ``"stock@1:waist+shoulder:0.02"`` with the boosted error clipped to
    0.02 rad; several boosts (``"stock@1:waist+shoulder:0.02@2:gripper"``) give a ``Compose`` of them, applied
    in that order to disjoint dims; no ``@``: no boost (None)."""
    servos, *boosts = text.split("@")
    gains = parse_gains(servos)
    if not boosts:
        return gains, None
    parsed = [_parse_boost(boost, text) for boost in boosts]
    dims = [d for b in parsed for d in b.dims]
    if len(dims) != len(set(dims)):
        raise ValueError(f"the boosts of {text!r} overlap: each dim may be boosted once")
    return gains, parsed[0] if len(parsed) == 1 else Compose(*parsed)


def _parse_boost(boost: str, text: str) -> CommandBoost:
    gain, _, rest = boost.partition(":")
    joints, _, clip = rest.partition(":")
    try:
        value = float(gain)
    except ValueError:
        raise ValueError(f"a boost gain must be a number, got {gain!r} in {text!r}") from None
    try:
        bound = float(clip) if clip else None
    except ValueError:
        raise ValueError(f"a boost clip must be a number (rad), got {clip!r} in {text!r}") from None
    return CommandBoost(value, dims=boost_dims(joints), clip=bound)


def step_response(task: str, gains, boost: Transform | None, joint: int, size: float = 0.02,
                  steps: int = 15) -> list[float]:
    """The fraction of a ``size`` rad step of position dim ``joint`` that the joint has covered after each of
    ``steps`` control steps, from rest (the reset pose held until settled), on ``gains`` with ``boost`` (None:
    none) between the command and the servos.

    Examples:
        >>> from sril_trl.envs import ServoGains
        >>> f = step_response("transfer_cube", ServoGains(), None, joint=1, steps=3)
        >>> len(f), 0 < f[0] < f[1] < f[2] < 1
        (3, True)
    """
    from torchrl.envs import TransformedEnv

    from sril_trl.envs import make_env

    env = make_env(task, seed=0, max_steps=100 + steps, gains=gains)
    if boost is not None:
        env = TransformedEnv(env, copy.deepcopy(boost))
    td = env.reset()
    target = td[QPOS].clone()
    for _ in range(2):  # hold the pose, then hold where it settled (no steady error left to boost)
        for _ in range(30):
            td = env.step(td.set(ACTION_KEY, target.clone()))["next"]
        target = torch.where(torch.arange(ACTION_DIM) % 7 == 6, target, td[QPOS])
    start = float(td[QPOS][joint])
    target[joint] = start + size
    covered = []
    for _ in range(steps):
        td = env.step(td.set(ACTION_KEY, target.clone()))["next"]
        covered.append((float(td[QPOS][joint]) - start) / size)
    env.close()
    return covered


def step_table(task: str, settings, sizes=(0.01, 0.03), after=(1, 2, 3, 5, 10, 15)) -> str:
    """Step responses of the left arm's six joints (the right arm's are the same) under each setting."""
    lines = ["| servos | joint | step (rad) | " + " | ".join(f"after {k}" for k in after) + " |",
             "|---|---|---:|" + "---:|" * len(after)]
    for text, gains, boost in settings:
        for joint in range(6):
            for size in sizes:
                f = step_response(task, gains, boost, joint, size, steps=max(after))
                lines.append(f"| {text} | {ARM_JOINTS[joint]} | {size:g} | "
                             + " | ".join(f"{f[k - 1]:.2f}" for k in after) + " |")
    return "\n".join(lines)


def table(rows: list[dict]) -> str:
    """One line per servo setting, pooled over the checkpoints (steps: mean over successes)."""
    lines = ["| servos | success | 95% CI | per checkpoint | mean stage | steps | robot time |",
             "|---|---:|---:|---|---:|---:|---:|"]
    for servos in dict.fromkeys(r["servos"] for r in rows):
        group = [r for r in rows if r["servos"] == servos]
        wins, n, lo, hi, steps = pooled(group, "steps_mean")
        stage = sum(r["max_stage_mean"] * r["episodes"] for r in group) / n
        time = "- | -" if steps is None else f"{steps:.0f} | {steps * DT:.2f} s"
        lines.append(f"| {servos} | {wins / n:.0%} | {lo:.0%}-{hi:.0%} | "
                     f"{'/'.join(str(r['successes']) for r in group)} | {stage:.2f} | {time} |")
    return "\n".join(lines)


def plot(saved: list[dict], out: str) -> None:
    """Success (95% interval) of each servo setting, one panel per task, from saved ``--json`` files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(s["task"] for s in saved))
    rows_of = {t: [r for s in saved if s["task"] == t for r in s["rows"]] for t in tasks}
    settings = {t: list(dict.fromkeys(r["servos"] for r in rows_of[t])) for t in tasks}
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 0.35 * max(map(len, settings.values())) + 1.2),
                             squeeze=False)
    for ax, task in zip(axes[0], tasks):
        names = settings[task]
        stats = [pooled([r for r in rows_of[task] if r["servos"] == name]) for name in names]
        rates = [100 * wins / n for wins, n, *_ in stats]
        err = [[rate - 100 * lo for rate, (_, _, lo, _) in zip(rates, stats)],
               [100 * hi - rate for rate, (_, _, _, hi) in zip(rates, stats)]]
        colors = ["tab:red" if name == "stock" else "tab:gray" if "@" in name else "tab:blue" for name in names]
        ax.barh(range(len(names)), rates, xerr=err, color=colors, capsize=3)
        ax.set(yticks=range(len(names)), yticklabels=names, xlim=(0, 100), xlabel="success (%)", title=task)
        ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plot", nargs="+", metavar="JSON", help="draw --png from saved --json files; run nothing")
    parser.add_argument("--png", default="servo_components.png")
    parser.add_argument("--task")
    parser.add_argument("--run", help="comma-separated checkpoint folders")
    parser.add_argument("--servos", default="stock;high;gripper=3;arm=3,damping=0.01,force=3;force=3")
    parser.add_argument("--calibration", default="stock", help="the servos whose calibrated COT/MCOD every row uses")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=200_000, help="validation seeds by default")
    parser.add_argument("--json", default=None)
    parser.add_argument("--step-response", action="store_true",
                        help="print each setting's step responses on --task (no policy, no --run); run nothing else")
    parser.add_argument("--step-sizes", default="0.01,0.03", help="with --step-response: comma-separated steps (rad)")
    args = parser.parse_args()
    if args.plot:
        plot([json.loads(Path(f).read_text()) for f in args.plot], args.png)
        return
    if args.step_response:
        if not args.task:
            raise SystemExit("servo_components: --step-response needs --task")
        try:
            settings = [(text.strip(), *parse_setting(text.strip())) for text in args.servos.split(";") if text.strip()]
        except ValueError as err:
            raise SystemExit(f"servo_components: {err}") from None
        print(f"{platform.platform()}, MuJoCo {mujoco_version()}; {args.task}: the fraction of a step of one joint "
              f"covered after k control steps of {DT * 1000:.0f} ms, from rest\n")
        try:
            sizes = [float(v) for v in args.step_sizes.split(",") if v.strip()]
        except ValueError:
            raise SystemExit(f"servo_components: --step-sizes must be numbers, got {args.step_sizes!r}") from None
        print(step_table(args.task, settings, sizes=sizes))
        return
    if not (args.task and args.run):
        raise SystemExit("servo_components: --task and --run are required (or --plot JSON ...)")
    torch.set_num_threads(1)
    try:
        settings = [(text.strip(), *parse_setting(text.strip())) for text in args.servos.split(";") if text.strip()]
        calibration = parse_gains(args.calibration)
    except ValueError as err:
        raise SystemExit(f"servo_components: {err}") from None
    rows = []
    for text, gains, boost in settings:
        for run in args.run.split(","):
            transform = copy.deepcopy(boost)  # one per env
            row = evaluate_with(run, args.task, gains, transform, args.episodes, args.seed,
                                calibration_gains=calibration)
            rows.append({**row, "servos": text})
    print(f"{platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}; {args.task}, seeds {args.seed}.. "
          f"({args.episodes} per checkpoint), sril execution, COT/MCOD calibrated on {args.calibration}\n")
    print(table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": platform.platform(), "task": args.task, "calibration": args.calibration,
                       "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
