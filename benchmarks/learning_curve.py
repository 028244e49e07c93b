"""ACT (TE)'s success against its training budget, one training per curve (issue 29.1).

For each task, model config and demo count: record the demos (scripted expert, stock servos, seeds 0..),
train ACT once up to the largest of ``--steps`` while keeping a copy of the weights at every other one
(``TrainConfig.save_at``: ``RUN/steps/<step>``), and evaluate every point as ACT (TE) on *validation* seeds
(200000.., ``--episodes`` per point; the reported seeds 100000.. are left for the rows that use the chosen
budget). Every stage is cached under ``--work`` / ``--out`` (an interrupted training resumes from its
``checkpoint.pt``, a finished evaluation is not run again), so the command can be repeated until done.

Writes to ``--out``: ``summary.json`` (one row per point: task, config, demos, step, success and its 95%
interval; and per task the budget chosen), ``table.md`` and ``<task>.png`` (success against training steps,
one line per config and demo count). The choice: the cheapest point (fewest demos, the smaller model, fewest
steps, in that order) within ``--within`` points (default 5) of the task's best point.

    python benchmarks/learning_curve.py --tasks bimanual_stack --configs small,large --demos 50,100 \\
        --steps 3000,10000,30000 --episodes 20

``--saved-only``: train nothing; evaluate the points whose weights a (running or interrupted) training has
already kept, so a curve's early points are read while it trains (the summary gets those rows; the last point
appears when its training has finished).

``--downsample METHOD``: the curve of the fast recipe's policy instead. ACT's network is trained on the demos
accelerated by ``METHOD`` (any of ``sril downsample --method``, e.g. ``stride3``), keeping their recorded
observations, or re-simulated on ``--resimulate SERVOS``; each point is executed like ``act_te`` (every step a
call and the temporal ensemble: the bench's W/O SIL row, which has no knob to calibrate) on ``--gains`` (default:
the servos its data came from). Its rows say what they were trained on (``data``) and run on (``gains``), and its
budget is chosen among its own points:

    python benchmarks/learning_curve.py --tasks bimanual_insertion --downsample stride3 --gains stock \
        --steps 3000,10000,30000 --episodes 20

``--smoke``: a tiny model, 2 demos, steps 2,4, 1 episode of 10 steps (a minutes-long check of every stage).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import torch

#: the model configs of a curve: "small" is the bench's (docs/results.md), "large" twice as wide and deep
CONFIGS = {
    "small": dict(chunk_size=50, d_model=128, policy={"nheads": 4, "enc_layers": 2, "ff_dim": 256}),
    "large": dict(chunk_size=50, d_model=256, policy={"nheads": 8, "enc_layers": 4, "ff_dim": 1024}),
    "tiny": dict(chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1, "dec_layers": 1, "ff_dim": 32}),
}
TRAIN = dict(batch_size=16, lr=3e-4)
VALIDATION_SEED = 200_000

logger = logging.getLogger("learning_curve")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="bimanual_stack")
    p.add_argument("--configs", default="small", help=f"comma-separated, of {sorted(CONFIGS)}")
    p.add_argument("--demos", default="50", help="comma-separated demo counts")
    p.add_argument("--steps", default="3000,10000,30000", help="comma-separated training steps (the curve's points)")
    p.add_argument("--episodes", type=int, default=20, help="validation episodes per point")
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the task's)")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--within", type=float, default=5.0, help="points of success from the best the choice may lose")
    p.add_argument("--work", type=Path, default=Path("runs/curves"))
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/learning_curves"))
    p.add_argument("--downsample", default=None, metavar="METHOD",
                   help="train on the demos accelerated by METHOD (e.g. stride3; recorded observations)")
    p.add_argument("--resimulate", default=None, metavar="SERVOS",
                   help="with --downsample: re-simulate the accelerated demos on SERVOS (e.g. firm)")
    p.add_argument("--gains", default=None, metavar="SERVOS",
                   help="the servos the points run on (default: those their training data came from)")
    p.add_argument("--saved-only", action="store_true",
                   help="train nothing: evaluate only the points whose weights are already kept")
    p.add_argument("--smoke", action="store_true")
    args = p.parse_args(argv)
    split = lambda text, cast=str: [cast(v) for v in text.split(",") if v]  # noqa: E731
    args.tasks, args.configs = split(args.tasks), split(args.configs)
    args.demos, args.steps = split(args.demos, int), sorted(split(args.steps, int))
    if args.smoke:
        args.configs, args.demos, args.steps, args.episodes, args.max_steps = ["tiny"], [2], [2, 4], 1, 10
    unknown = [c for c in args.configs if c not in CONFIGS]
    if unknown:
        p.error(f"unknown configs {unknown}; expected some of {sorted(CONFIGS)}")
    if not args.steps or args.steps[0] < 1 or args.episodes < 1 or not args.demos or min(args.demos) < 1:
        p.error("--steps, --demos and --episodes must be positive")
    if args.resimulate and not args.downsample:
        p.error("--resimulate needs --downsample (the raw demos are the expert's own recording)")
    from sril_trl.data.accelerate import make_accelerator
    from sril_trl.envs.control import parse_gains

    try:
        if args.downsample:
            make_accelerator(args.downsample)
        for servos in (args.resimulate, args.gains):
            if servos:
                parse_gains(servos)
    except ValueError as e:
        p.error(str(e))
    return args


def data_label(args) -> str:
    """What a curve's policy is trained on: ``raw``, ``stride3 recorded`` or ``stride3 re-simulated (firm)``."""
    if not args.downsample:
        return "raw"
    return f"{args.downsample} " + (f"re-simulated ({args.resimulate})" if args.resimulate else "recorded")


def run_servos(args) -> str:
    """The name of the servos a curve's points run on: ``--gains``, else those its training data came from."""
    from sril_trl.envs.control import parse_gains

    return parse_gains(args.gains or args.resimulate or "stock").name


def short_servos(name: str) -> str:
    """A servo setting's name without the fields at their stock values, for a legend.

    Examples:
        >>> short_servos("arm=2,gripper=1,damping=0,force=1"), short_servos("firm")
        ('arm=2', 'firm')
    """
    if "=" not in name:
        return name
    stock = {"arm": "1", "gripper": "1", "damping": "0", "force": "1"}
    kept = [part for part in name.split(",") if stock.get(part.partition("=")[0]) != part.partition("=")[2]]
    return ",".join(kept) or "stock"


def curve_tag(args) -> str:
    """The run and evaluation names' part for the training data: empty for the raw demos."""
    if not args.downsample:
        return ""
    return f"_{args.downsample}" + (f"_{args.resimulate}_sim" if args.resimulate else "")


def demos(args, task: str, count: int) -> Path:
    from sril_trl.data import record_demos

    path = args.work / "data" / f"{task}_{count}"
    if not (path / "meta.json").exists():
        record_demos(task, count, path, obs="state", seed=0, overwrite=True)
    return path


def training_data(args, task: str, count: int) -> Path:
    """The demos a curve trains on: the raw ones, or those accelerated by ``--downsample`` (made once)."""
    raw = demos(args, task, count)
    if not args.downsample:
        return raw
    from sril_trl.data.accelerate import downsample_dataset, make_accelerator
    from sril_trl.envs.control import parse_gains

    out = args.work / "data" / f"{task}_{count}{curve_tag(args)}"
    if not (out / "meta.json").exists():
        downsample_dataset(raw, out, make_accelerator(args.downsample), resimulate=bool(args.resimulate),
                           gains=parse_gains(args.resimulate) if args.resimulate else None, overwrite=True)
    return out


def curve_run(args, task: str, config: str, count: int) -> Path:
    return args.work / "runs" / task / f"act_{config}_d{count}{curve_tag(args)}_s{args.seed}"


def saved_points(run: Path, steps: list[int]) -> list[int]:
    """The points of ``steps`` whose weights ``run`` holds: the kept copies, and the last one once trained."""
    kept = [s for s in steps[:-1] if (run / "steps" / str(s) / "checkpoint.pt").exists()]
    return kept + ([steps[-1]] if (run / "done.json").exists() else [])


def train_curve(args, task: str, config: str, count: int) -> Path:
    """One training to the last point, keeping the others; returns its run folder."""
    from sril_trl.train import TrainConfig, train

    run = curve_run(args, task, config, count)
    if not (run / "done.json").exists():
        cfg = CONFIGS[config]
        train(TrainConfig(data=str(training_data(args, task, count)), preset="act", out=str(run), steps=args.steps[-1],
                          save_at=list(args.steps[:-1]), chunk_size=cfg["chunk_size"], d_model=cfg["d_model"],
                          policy=dict(cfg["policy"]), seed=args.seed, task=task, progress=True,
                          resume=(run / "checkpoint.pt").exists(), **TRAIN))
        (run / "done.json").write_text(json.dumps({"steps": args.steps[-1]}))
    return run


def point_run(run: Path, step: int, last: int) -> Path:
    return run if step == last else run / "steps" / str(step)


def evaluate_point(args, task: str, run: Path, name: str) -> dict:
    from sril_trl.distributed import fingerprint
    from sril_trl.evaluation import store
    from sril_trl.envs.control import parse_gains
    from sril_trl.evaluation.api import evaluate
    from sril_trl.modules import load_policy

    gains = parse_gains(args.gains) if args.gains else None
    result = args.out / "evals" / task / f"act_te_{name}{'_on_' + gains.name if gains else ''}.json"
    settings = store.eval_settings(run, task=task, episodes=args.episodes, eval_seed=VALIDATION_SEED,
                                   max_steps=args.max_steps, gains=gains, mode="act_te", offload={},
                                   calibration=False)
    policy = load_policy(run, task=task)
    cached = store.cached_report(result, settings, stale="evaluate", weights=fingerprint(policy))
    if cached is not None:
        return cached
    report = evaluate(policy, task, "act_te", episodes=args.episodes, seed=VALIDATION_SEED,
                      max_steps=args.max_steps, gains=gains, progress=False)
    report["checkpoint"] = str(run)
    store.save_report(result, report, settings)
    return report


def curve_group(row: dict) -> str:
    """The curve a row belongs to, among which a budget is chosen: its task for ACT (TE) on the raw demos and
    the task's servos, ``"task [stride3 recorded, on stock]"`` for the others (rows written before the fast
    recipe's curves record neither, and are the former)."""
    data, gains = row.get("data", "raw"), row.get("gains", "stock")
    return row["task"] if (data, gains) == ("raw", "stock") else f"{row['task']} [{data}, on {gains}]"


def choose(rows: list[dict], within: float) -> dict:
    """The cheapest row (fewest demos, then the smaller model, then fewest steps) within ``within`` points of
    the best success."""
    best = max(r["success_rate"] for r in rows)
    size = {name: i for i, name in enumerate(["tiny", "small", "large"])}
    eligible = [r for r in rows if r["success_rate"] >= best - within / 100 - 1e-12]
    pick = min(eligible, key=lambda r: (r["demos"], size.get(r["config"], 9), r["step"]))
    return {**{k: pick[k] for k in ("config", "demos", "step", "success_rate")}, "best_success_rate": best}


def merged_summary(path: Path, command: str, rows: list[dict], within: float) -> dict:
    """This run's rows merged into the summary at ``path`` (a point measured again replaces its old row), with
    every task's choice made again."""
    old = json.loads(path.read_text()) if path.exists() else {"commands": [], "rows": []}
    key = lambda r: (r["task"], r.get("data", "raw"), r.get("gains", "stock"), r["config"], r["demos"],  # noqa: E731
                     r["seed"], r["step"])
    new = {key(r) for r in rows}
    merged = sorted([r for r in old["rows"] if key(r) not in new] + rows, key=key)
    groups = dict.fromkeys(curve_group(r) for r in merged)
    return {"commands": list(dict.fromkeys([*old["commands"], command])), "within": within,
            "configs": CONFIGS, "train": TRAIN, "rows": merged,
            "chosen": {g: choose([r for r in merged if curve_group(r) == g], within) for g in groups}}


def table(summary: dict) -> str:
    lines = ["| task | trained on | run on | config | demos | training steps | success | 95% interval | episodes |",
             "|---|---|---|---|---:|---:|---:|---|---:|"]
    for r in summary["rows"]:
        lo, hi = r["success_ci95"]
        lines.append(f"| {r['task']} | {r.get('data', 'raw')} | {r.get('gains', 'stock')} | {r['config']} | "
                     f"{r['demos']} | {r['step']} | {r['success_rate']:.0%} | {lo:.0%}-{hi:.0%} | {r['episodes']} |")
    lines += ["", f"(ACT's network executed as ACT (TE), every step a call and the temporal ensemble, on validation "
              f"seeds {VALIDATION_SEED}..; the choice: the cheapest point within {summary['within']:g} points of "
              "its curve's best)", ""]
    for group, pick in summary["chosen"].items():
        lines.append(f"- {group}: {pick['config']}, {pick['demos']} demos, {pick['step']} steps "
                     f"({pick['success_rate']:.0%}; best {pick['best_success_rate']:.0%})")
    return "\n".join(lines) + "\n"


def plot(summary: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sril_trl.evaluation.table1 import PAPER_TABLE_I

    for task in dict.fromkeys(r["task"] for r in summary["rows"]):
        fig, ax = plt.subplots(figsize=(6, 4))
        rows = [r for r in summary["rows"] if r["task"] == task]
        line_of = lambda r: (r["config"], r["demos"], r.get("data", "raw"), r.get("gains", "stock"))  # noqa: E731
        for key in dict.fromkeys(line_of(r) for r in rows):
            line = [r for r in rows if line_of(r) == key]
            ax.errorbar([r["step"] for r in line], [100 * r["success_rate"] for r in line], marker="o", capsize=3,
                        yerr=[[100 * (r["success_rate"] - r["success_ci95"][0]) for r in line],
                              [100 * (r["success_ci95"][1] - r["success_rate"]) for r in line]],
                        label=f"{key[0]}, {key[1]} demos" + ("" if key[2:] == ("raw", "stock") else
                                                             f", {key[2]}, on {short_servos(key[3])}"))
        paper = PAPER_TABLE_I.get(task, {}).get("act_te")
        if paper:  # the paper's ACT (its final stage's success), the level issue 29 asks for
            ax.axhline(100 * paper[1], color="gray", ls="--", lw=1, label="the paper's ACT")
        ax.set(xscale="log", xlabel="training steps", ylabel="success, ACT (TE)'s execution (%)", ylim=(0, 100),
               title=task)
        steps = sorted({r["step"] for r in rows})
        ax.set_xticks(steps, [f"{s / 1000:g}k" if s >= 1000 else str(s) for s in steps])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        fig.savefig(out / f"{task}.png", dpi=120)
        plt.close(fig)


def main(argv=None) -> int:
    from sril_trl.data.demos import atomic_write_json
    from sril_trl.evaluation.metrics import wilson_interval

    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    rows = []
    for task in args.tasks:
        for count in args.demos:
            for config in args.configs:
                if args.saved_only:
                    run = curve_run(args, task, config, count)
                    points = saved_points(run, args.steps)
                else:
                    run, points = train_curve(args, task, config, count), args.steps
                for step in points:
                    report = evaluate_point(args, task, point_run(run, step, args.steps[-1]),
                                            f"{config}_d{count}{curve_tag(args)}_s{args.seed}_{step}")
                    wins = sum(bool(e["success"]) for e in report["episodes"])
                    n = len(report["episodes"])
                    rows.append({"task": task, "data": data_label(args), "gains": run_servos(args),
                                 "config": config, "demos": count, "seed": args.seed, "step": step,
                                 "episodes": n, "success_rate": wins / n, "success_ci95": list(wilson_interval(wins, n)),
                                 "max_steps": report.get("max_steps")})
                    logger.info("%s %s %s %d demos, %d steps: %d/%d", task, data_label(args), config, count, step,
                                wins, n)
    command = "python benchmarks/learning_curve.py " + " ".join(argv if argv is not None else sys.argv[1:])
    summary = merged_summary(args.out / "summary.json", command, rows, args.within)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(summary, args.out / "summary.json")
    commands = "".join(f"    {c}\n" for c in summary["commands"])
    (args.out / "table.md").write_text(f"Commands:\n\n{commands}\n" + table(summary))
    plot(summary, args.out)
    sys.stdout.write(table(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
