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

``--servos`` is a ``;``-separated list of ``sril eval --gains`` settings (a preset or ``arm=3,force=3``), each
optionally with ``@GAIN`` (all 14 position dims) or ``@GAIN:arm`` (the arm joints only): the same servos with a
:class:`CommandBoost` of that gain, a stiffer servo made in software at
the control rate (``stock@2`` pushes as ``arm=3,gripper=3`` would at each step's start, up to the stock force limits;
the stock servos have no damping, and an outer loop sampled every 20 ms can make them ring instead). A row
counts the episodes that faulted and those in which MuJoCo reset a state whose accelerations blew up (``unstable``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling script, when loaded by path (tests)
from command_lead import evaluate_with, pooled  # noqa: E402

from sril_trl.envs.control import parse_gains  # noqa: E402
from sril_trl.keys import ACTION_DIM, ACTION_KEY, DT, QPOS  # noqa: E402
from sril_trl.transforms.settle import ARM_DIMS  # noqa: E402


class CommandBoost(Transform):
    """A stiffer servo in software: executes ``a + gain * (a - q)`` on the ``dims`` of the position command
    ``a`` (``q``: the observed joint positions in the step's input, the latest observation on an offloaded step
    too, since it sits under the offload). A servo of stiffness kp then pushes with ``(1 + gain) kp (a - q)``
    when the command is sent.

    Args:
        gain: the extra stiffness, as a multiple of the servo's own (>= 0; 0 is the identity, 2 makes a
            servo act three times as stiff).
        dims: the position dims that are boosted (e.g. :data:`~sril_trl.transforms.settle.ARM_DIMS`);
            default all 14 (the grippers' normalised positions too, which the action shares with the
            observation).
        action_key: the action entry (positions first; velocity dims after them are left alone).
        qpos_key: the observed joint positions, in the action's units.
    """

    def __init__(self, gain: float, dims: Sequence[int] | None = None, action_key: NestedKey = ACTION_KEY,
                 qpos_key: NestedKey = QPOS):
        if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not gain >= 0:
            raise ValueError(f"CommandBoost: gain must be a number >= 0, got {gain!r}")
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.gain = float(gain)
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
        boosted = action.clone()
        boosted[..., dims] = action[..., dims] + self.gain * (action[..., dims] - qpos[..., dims].to(action.dtype))
        return tensordict.set(self.action_key, boosted)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gain={self.gain}, dims={self.dims})"


def parse_setting(text: str):
    """``"stock@2:arm"`` -> (the stock ServoGains, a CommandBoost(2, ARM_DIMS)); no ``@``: no boost (None)."""
    servos, _, boost = text.partition("@")
    gains = parse_gains(servos)
    if not boost:
        return gains, None
    gain, _, dims = boost.partition(":")
    if dims not in ("", "arm"):
        raise ValueError(f"a boost is @GAIN or @GAIN:arm, got {text!r}")
    try:
        value = float(gain)
    except ValueError:
        raise ValueError(f"a boost gain must be a number, got {gain!r} in {text!r}") from None
    return gains, CommandBoost(value, dims=ARM_DIMS if dims else None)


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
    args = parser.parse_args()
    if args.plot:
        plot([json.loads(Path(f).read_text()) for f in args.plot], args.png)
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
            transform = None if boost is None else CommandBoost(boost.gain, boost.dims)  # one per env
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
