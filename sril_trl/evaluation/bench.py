"""The Table I benchmark: demos -> ACT on raw demos, SRIL on SPAM demos -> four execution variants.

Rows (paper Table I): ``act_chunk`` ACT (no integration: open-loop chunks), ``act_te`` ACT (temporal
ensemble every step), ``sril_no_sil`` SRIL (w/o SIL: the SRIL checkpoint executed like ``act_te``),
``sril`` SRIL (ensemble + cognitive offloading); optional ``diffusion`` (Diffusion Policy, open-loop chunks as in
the paper), ``diffusion_te`` (the same checkpoint, temporal ensemble every step) and ``diffusion_sril`` (the same
checkpoint with ensemble + cognitive offloading). ``BenchConfig.diffusion`` overrides the training settings of the
diffusion checkpoint (it needs more steps than ACT). Every stage of the pipeline is cached under the output folder
(datasets, checkpoints, one JSON per evaluation), so an interrupted bench resumes.

Examples:
    >>> from sril_trl.evaluation.bench import ROWS
    >>> [(v, ROWS[v]) for v in ("act_te", "sril")]
    [('act_te', ('act', 'act_te')), ('sril', ('sril', 'sril'))]
"""
from __future__ import annotations

import json
import logging
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import torch

from sril_trl.data.demos import atomic_write_json

__all__ = ["ROWS", "ROW_NAMES", "BenchConfig", "run_bench", "write_reports", "markdown_table"]

logger = logging.getLogger(__name__)

#: variant -> (checkpoint preset, SRILOffload mode)
ROWS = {
    "act_chunk": ("act", "act_chunk"),
    "act_te": ("act", "act_te"),
    "sril_no_sil": ("sril", "act_te"),
    "sril": ("sril", "sril"),
    "diffusion": ("diffusion", "act_chunk"),
    "diffusion_te": ("diffusion", "act_te"),
    "diffusion_sril": ("diffusion", "sril"),
}
ROW_NAMES = {
    "act_chunk": "ACT (No Integration)",
    "act_te": "ACT",
    "sril_no_sil": "SRIL (W/O SIL)",
    "sril": "SRIL",
    "diffusion": "Diffusion Policy",
    "diffusion_te": "Diffusion Policy (TE)",
    "diffusion_sril": "Diffusion Policy + offloading",
}


@dataclass
class BenchConfig:
    """What ``sril bench`` runs (every field has a flag)."""

    name: str = "bench"
    tasks: Sequence[str] = ("transfer_cube",)
    variants: Sequence[str] = ("act_chunk", "act_te", "sril_no_sil", "sril")
    obs: str = "state"
    train_seeds: Sequence[int] = (0,)
    demos: int = 50
    demo_seed: int = 0
    episodes: int = 50
    eval_seed: int = 100_000
    steps: int = 2000
    batch_size: int = 8
    lr: float = 1e-4
    chunk_size: int = 100
    d_model: int = 256
    policy: dict = field(default_factory=dict)
    #: TrainConfig overrides for the diffusion checkpoint, e.g. {"steps": 18000, "batch_size": 32,
    #: "policy": {"dec_layers": 4}} ("policy" is merged into ``policy``)
    diffusion: dict = field(default_factory=dict)
    spam: dict = field(default_factory=dict)
    resimulate: bool = False
    offload: dict = field(default_factory=dict)
    task_offload: dict = field(default_factory=dict)
    root: str = "benchmarks/results"
    cache: str = "runs/bench"
    cameras: Sequence[str] = ("top",)
    image_size: Sequence[int] = (120, 160)

    @property
    def out(self) -> Path:
        return Path(self.root) / self.name

    @property
    def work(self) -> Path:
        return Path(self.cache) / self.name


def _dataset(cfg: BenchConfig, task: str) -> tuple[Path, Path]:
    """Raw and SPAM datasets of ``task`` (recorded / downsampled once, then reused)."""
    from sril_trl.cli.downsample import downsample_dataset
    from sril_trl.data import record_demos
    from sril_trl.transforms import SPAMDownsample

    raw = cfg.work / "data" / task
    spam = cfg.work / "data" / (f"{task}_spam_sim" if cfg.resimulate else f"{task}_spam")
    if not (raw / "meta.json").exists():
        record_demos(task, cfg.demos, raw, obs=cfg.obs, cameras=cfg.cameras,
                     image_size=tuple(cfg.image_size), seed=cfg.demo_seed)
    if not (spam / "meta.json").exists():
        downsample_dataset(raw, spam, SPAMDownsample(**cfg.spam), plot=cfg.out / f"spam_{task}.png",
                           resimulate=cfg.resimulate)
    return raw, spam


def _checkpoint(cfg: BenchConfig, task: str, preset: str, seed: int, data: Path) -> Path:
    from sril_trl.train import TrainConfig, train

    run = cfg.work / "runs" / task / f"{preset}_s{seed}"
    done = run / "done.json"
    if not done.exists():
        overrides = dict(cfg.diffusion) if preset == "diffusion" else {}
        pixels = {"cameras": list(cfg.cameras), "image_size": list(cfg.image_size)} if cfg.obs == "pixels" else {}
        policy = {**cfg.policy, **overrides.pop("policy", {}), **pixels}
        settings = dict(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, chunk_size=cfg.chunk_size,
                        d_model=cfg.d_model)
        train(TrainConfig(
            data=str(data), preset=preset, obs=cfg.obs, out=str(run), **{**settings, **overrides},
            policy=policy, seed=seed, task=task, resume=(run / "checkpoint.pt").exists(),
        ))
        atomic_write_json({"finished": time.strftime("%Y-%m-%dT%H:%M:%S")}, done)
    return run


#: the TrainConfig fields ``BenchConfig.diffusion`` may override ("policy" is merged into ``policy``)
DIFFUSION_OVERRIDES = ("steps", "batch_size", "lr", "chunk_size", "d_model", "weight_decay", "grad_clip",
                       "eval_every", "ckpt_every", "policy")


def _offload_kwargs(cfg: BenchConfig, task: str, mode: str) -> dict:
    if mode != "sril":
        return {}
    return {**cfg.offload, **cfg.task_offload.get(task, {})}


def run_bench(cfg: BenchConfig, command: str = "") -> dict:
    """Run (or resume) the benchmark; returns the summary written to ``<root>/<name>/summary.json``."""
    from sril_trl.evaluation import evaluate
    from sril_trl.modules import load_policy

    unknown = set(cfg.variants) - set(ROWS)
    if unknown:
        raise ValueError(f"unknown variants {sorted(unknown)}; expected some of {list(ROWS)}")
    unknown = set(cfg.diffusion) - set(DIFFUSION_OVERRIDES)
    if unknown:
        raise ValueError(f"BenchConfig.diffusion: unknown training settings {sorted(unknown)}")
    cfg.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for task in cfg.tasks:
        raw, spam = _dataset(cfg, task)
        for seed in cfg.train_seeds:
            runs = {}
            for variant in cfg.variants:
                preset, mode = ROWS[variant]
                if preset not in runs:
                    # SRIL learns from the SPAM demos, the baselines from the raw ones
                    runs[preset] = _checkpoint(cfg, task, preset, seed, spam if preset == "sril" else raw)
                result_file = cfg.out / "evals" / task / f"{variant}_s{seed}.json"
                if result_file.exists():
                    report = json.loads(result_file.read_text())
                else:
                    policy = load_policy(runs[preset], task=task)
                    report = evaluate(policy, task, mode, episodes=cfg.episodes, seed=cfg.eval_seed,
                                      **_offload_kwargs(cfg, task, mode))
                    report["checkpoint"] = str(runs[preset])
                    result_file.parent.mkdir(parents=True, exist_ok=True)
                    atomic_write_json(report, result_file)
                rows.append({"task": task, "variant": variant, "train_seed": seed,
                             "offload": report["offload"], **report["summary"]})
                logger.info("%s %s seed %d: success %.0f%%, steps %s, calls %s", task, variant, seed,
                            100 * report["summary"]["success_rate"], _num(report["summary"]["steps_mean"], "{:.1f}"),
                            _num(report["summary"]["policy_calls_mean"], "{:.1f}"))
    summary = {
        "command": command,
        "machine": f"{platform.machine()} {platform.system()}, {os.cpu_count()} cores, torch {torch.__version__}",
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "rows": rows,
    }
    write_reports(summary, cfg.out)
    return summary


def _mean_over_seeds(rows: list[dict], task: str, variant: str) -> dict | None:
    picked = [r for r in rows if r["task"] == task and r["variant"] == variant]
    if not picked:
        return None
    out = {}
    for key in ("success_rate", "steps_mean", "robot_time_s", "loop_time_s", "wall_s", "policy_calls_mean",
                "rendered_frames_mean"):
        values = [r[key] for r in picked if _defined(r[key])]  # None: no success in that run
        out[key] = sum(values) / len(values) if values else None
    out["stage_rates"] = {
        col: sum(r["stage_rates"][col] for r in picked) / len(picked) for col in picked[0]["stage_rates"]
    }
    out["episodes"] = sum(r["episodes"] for r in picked)
    out["seeds"] = len(picked)
    return out


def _defined(x) -> bool:
    return x is not None and x == x


def _pct(x) -> str:
    return f"{100 * x:.1f}%" if _defined(x) else "-"


def _num(x, fmt: str = "{:.2f}") -> str:
    return fmt.format(x) if _defined(x) else "-"


def markdown_table(summary: dict) -> str:
    """Table I layout (two stage columns + cost time per task) and the speed columns, means over seeds."""
    rows = summary["rows"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    lines = []
    for task in tasks:
        cols = list(next(r for r in rows if r["task"] == task)["stage_rates"])
        ref = _mean_over_seeds(rows, task, "act_te")
        lines += [
            f"### {task}",
            "",
            f"| Policy | {cols[0]} | {cols[1]} | Cost time (loop) | steps | robot time | policy calls "
            f"| wall s | speed-up vs ACT (loop / robot time) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for variant in variants:
            m = _mean_over_seeds(rows, task, variant)
            if m is None:
                continue
            speed = "-"
            if ref is not None and all(_defined(x) for x in (m["loop_time_s"], ref["loop_time_s"])):
                speed = f"{ref['loop_time_s'] / m['loop_time_s']:.2f}x / {ref['robot_time_s'] / m['robot_time_s']:.2f}x"
            lines.append(
                f"| {ROW_NAMES.get(variant, variant)} | {_pct(m['stage_rates'][cols[0]])} | "
                f"{_pct(m['stage_rates'][cols[1]])} | {_num(m['loop_time_s'])}s | {_num(m['steps_mean'], '{:.0f}')} | "
                f"{_num(m['robot_time_s'])}s | {_num(m['policy_calls_mean'], '{:.0f}')} | {_num(m['wall_s'])} | {speed} |"
            )
        n = _mean_over_seeds(rows, task, variants[0])
        lines += ["", f"({n['episodes']} episodes per row over {n['seeds']} training seed(s); times are "
                      f"means over successful episodes.)", ""]
    return "\n".join(lines)


def write_reports(summary: dict, out: Path) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(summary, out / "summary.json")
    table = markdown_table(summary)
    header = f"Command: `{summary['command']}`\n\nMachine: {summary['machine']}\n\n"
    (out / "table.md").write_text(header + table + "\n")
    try:
        _plot(summary, out / "speed.png")
    except Exception as err:  # noqa: BLE001 - a plot must not lose the results
        logger.warning("could not plot: %s", err)


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    width = 0.8 / max(len(variants), 1)
    for j, variant in enumerate(variants):
        ms = [_mean_over_seeds(rows, t, variant) or {} for t in tasks]
        xs = [i + j * width for i in range(len(tasks))]
        axes[0].bar(xs, [m.get("success_rate") or 0 for m in ms], width, label=ROW_NAMES.get(variant, variant))
        axes[1].bar(xs, [m.get("loop_time_s") or 0 for m in ms], width)
    for ax, title in zip(axes, ("success rate", "loop time to success (s)")):
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(tasks))], tasks)
        ax.set_title(title)
    # below the bars: with 5+ rows a legend inside the axes covers them
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 3), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06 * ((len(labels) + 2) // 3) + 0.02, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
