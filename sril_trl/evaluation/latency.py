"""Success and time against inference delay (Real-Time Chunking's delay sweep): ``sril latency-sweep``.

Each executor (a bench row: ``act_chunk`` and ``act_te`` on the ACT checkpoints, ``sril`` and optionally
``sril_no_sil`` on the SRIL checkpoints, the ``diffusion*`` rows on Diffusion Policy checkpoints) is
evaluated under each execution (``sync``, ``async``) and inference delay ``d``, on every checkpoint given
for its preset (one per training seed). The timeline is in :mod:`sril_trl.transforms.latency`. ``d = 0``
is the undelayed loop in both executions, so it is evaluated once and reported under both.
``"measured"`` in ``delays`` takes each call's ``d`` from its wall time: a timing row of the machine it
runs on.

Every evaluation is cached as one JSON under ``<root>/<name>/evals/<task>/``, together with the settings
that made it, so an interrupted sweep resumes. A cached result made with other settings is refused and
never reused silently. The folder is locked while the sweep runs. The sweep writes ``summary.json``
(``rows`` with ``task, variant, execution, delay, train_seed, episodes, success_rate, stage_rates,
robot_time_s, loop_time_s, policy_calls_mean``, the held steps and the mean delay per call), ``table.md``
(means over seeds) and ``success_vs_delay.png``.

Examples:
    >>> from sril_trl.evaluation.latency import result_name
    >>> result_name("act_te", "async", 4, "act_s0"), result_name("sril", "sync", 0, "sril_s1")
    ('act_te_async_d4_act_s0', 'sril_d0_sril_s1')
"""
from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from sril_trl.data.demos import atomic_write_json
from sril_trl.data.lock import output_lock
from sril_trl.errors import UserError
from sril_trl.evaluation.bench import ROW_NAMES, ROWS, run_summary
from sril_trl.transforms.latency import EXECUTIONS, MEASURED, SYNC_TIMELINE, check_delay

__all__ = ["DEFAULT_DELAYS", "LatencySweepConfig", "run_latency_sweep", "result_name", "markdown_table",
           "StaleResultError"]

logger = logging.getLogger(__name__)

#: the delays of the sweep (control steps; 12 ~ the paper-size pixel policy's 243 ms per call on a CPU)
DEFAULT_DELAYS = (0, 1, 2, 4, 8, 12)
#: the summary fields averaged over training seeds in the table
MEAN_FIELDS = ("success_rate", "steps_mean", "robot_time_s", "loop_time_s", "policy_calls_mean", "held_steps_mean",
               "delay_mean")


class StaleResultError(UserError, ValueError):
    """A cached evaluation was made with other settings than the sweep asks for."""


@dataclass
class LatencySweepConfig:
    """What ``sril latency-sweep`` runs (every field has a flag)."""

    task: str
    #: checkpoints per preset ("act", "sril", "diffusion"), one per training seed
    runs: dict = field(default_factory=dict)
    name: str = "latency"
    variants: Sequence[str] = ("act_chunk", "act_te", "sril")
    executions: Sequence[str] = EXECUTIONS
    delays: Sequence[int | str] = DEFAULT_DELAYS
    episodes: int = 50
    eval_seed: int = 100_000
    max_steps: int | None = None
    #: servos (a preset name or "arm=..,damping=.."); None: each checkpoint's own
    gains: str | None = None
    #: SRILOffload kwargs of the rows that offload (mode "sril")
    offload: dict = field(default_factory=dict)
    #: offloading rows use RUN/calibration.json's COT/MCOD (sril calibrate) unless ``offload`` sets them
    calibration: bool = True
    root: str = "benchmarks/results"
    #: local processes sharing each evaluation's episodes (the episodes are those of a serial run)
    workers: int = 1

    @property
    def out(self) -> Path:
        return Path(self.root) / self.name


def result_name(variant: str, execution: str, delay, run_tag: str) -> str:
    """The cache name of one evaluation (``d = 0`` has no execution: both are the undelayed loop)."""
    if delay == 0:
        return f"{variant}_d0_{run_tag}"
    return f"{variant}_{execution}_d{delay}_{run_tag}"


def _run_tag(run: str | Path) -> str:
    path = Path(run)
    name = path.name if path.is_dir() or path.suffix != ".pt" else f"{path.parent.name}_{path.stem}"
    return re.sub(r"[^A-Za-z0-9._-]+", "-", name)


def check_config(cfg: LatencySweepConfig) -> list[tuple[str, Path, str, int]]:
    """Fail before anything runs; returns the checkpoints to sweep as (preset, path, tag, train seed)."""
    from sril_trl.envs import get_task
    from sril_trl.envs.control import parse_gains
    from sril_trl.modules import load_checkpoint

    get_task(cfg.task)
    unknown = set(cfg.variants) - set(ROWS)
    if unknown:
        raise ValueError(f"unknown variants {sorted(unknown)}; expected some of {list(ROWS)}")
    unknown = set(cfg.runs) - {preset for preset, _ in ROWS.values()}
    if unknown:
        raise ValueError(f"unknown checkpoint presets {sorted(unknown)}; expected act, sril or diffusion")
    bad = [e for e in cfg.executions if e not in EXECUTIONS]
    if bad or not cfg.executions:
        raise ValueError(f"executions must be some of {list(EXECUTIONS)}, got {list(cfg.executions)}")
    if not cfg.delays:
        raise ValueError("give at least one delay")
    for delay in cfg.delays:
        check_delay(delay)
    if len(set(cfg.delays)) != len(cfg.delays):
        raise ValueError(f"delays must be distinct, got {list(cfg.delays)}")
    if isinstance(cfg.episodes, bool) or not isinstance(cfg.episodes, int) or cfg.episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {cfg.episodes!r}")
    if cfg.gains is not None:
        parse_gains(cfg.gains)
    wanted = {ROWS[v][0] for v in cfg.variants}
    if not any(cfg.runs.get(preset) for preset in wanted):
        raise ValueError(f"no checkpoint for the variants {list(cfg.variants)}: give --act-run and/or --sril-run "
                         "(the presets they need: " + ", ".join(sorted(wanted)) + ")")
    checkpoints = []
    for preset, runs in cfg.runs.items():
        tags = [_run_tag(r) for r in runs]
        if len(set(tags)) != len(tags):
            raise ValueError(f"the {preset} checkpoints {list(runs)} must have distinct folder names (their "
                             "results are cached by name)")
        for i, (run, tag) in enumerate(zip(runs, tags)):
            ckpt = load_checkpoint(run)  # a missing, broken or foreign file fails here
            if ckpt.get("preset") != preset:
                raise ValueError(f"{run} is a {ckpt.get('preset')!r} checkpoint, not {preset!r}")
            if ckpt.get("task") not in (None, cfg.task):
                raise ValueError(f"{run} was trained for task {ckpt['task']!r}, not {cfg.task!r}")
            seed = (ckpt.get("train_config") or {}).get("seed", i)
            checkpoints.append((preset, Path(run), tag, int(seed)))
    return checkpoints


def run_latency_sweep(cfg: LatencySweepConfig, command: str = "") -> dict:
    """Run (or resume) the sweep; returns the summary written to ``<root>/<name>/summary.json``."""
    checkpoints = check_config(cfg)
    skipped = [v for v in cfg.variants if not cfg.runs.get(ROWS[v][0])]
    if skipped:
        logger.info("latency sweep: no checkpoint for %s (give their preset's runs)", ", ".join(skipped))
    with output_lock(cfg.out.resolve()):
        return _run(cfg, checkpoints, command)


def _run(cfg: LatencySweepConfig, checkpoints, command: str) -> dict:
    from sril_trl.envs.control import parse_gains

    cfg.out.mkdir(parents=True, exist_ok=True)
    gains = None if cfg.gains is None else parse_gains(cfg.gains)
    rows = []
    for preset, run, tag, seed in checkpoints:
        policy = None
        for variant in [v for v in cfg.variants if ROWS[v][0] == preset]:
            for execution in cfg.executions:
                for delay in cfg.delays:  # d = 0: one file, evaluated under the first execution, reused
                    path = cfg.out / "evals" / cfg.task / f"{result_name(variant, execution, delay, tag)}.json"
                    settings = _settings(cfg, variant, run, gains, execution if delay != 0 else "sync", delay)
                    report = _cached(path, settings)
                    if report is None:
                        if policy is None:
                            from sril_trl.modules import load_policy

                            policy = load_policy(run, task=cfg.task)
                        report = _evaluate(cfg, policy, variant, execution if delay != 0 else "sync", delay,
                                           run, gains, settings)
                        path.parent.mkdir(parents=True, exist_ok=True)
                        atomic_write_json(report, path)
                    rows.append(_row(cfg.task, variant, execution, delay, seed, run, report))
    summary = run_summary(command, cfg, rows)
    write_reports(summary, cfg.out)
    return summary


def _settings(cfg: LatencySweepConfig, variant: str, run: Path, gains, execution: str, delay) -> dict:
    """What decides an evaluation's result besides (variant, execution, delay): checked on reuse."""
    settings = {"checkpoint": str(run), "episodes": cfg.episodes, "eval_seed": cfg.eval_seed,
                "max_steps": cfg.max_steps, "gains": None if gains is None else gains.name,
                "offload": dict(cfg.offload) if ROWS[variant][1] == "sril" else {},
                "calibration": cfg.calibration and ROWS[variant][1] == "sril"}
    if execution == "sync" and delay != 0:  # refuses a result of the old sync, which skipped the waited steps
        settings["sync"] = SYNC_TIMELINE
    return settings


def _cached(path: Path, settings: dict) -> dict | None:
    if not path.exists():
        return None
    try:
        report = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err}); remove it to evaluate again") from None
    if report.get("sweep_settings") != settings:
        raise StaleResultError(
            f"{path} was made with other settings ({report.get('sweep_settings')}, now {settings}); use another "
            "--name or remove it"
        )
    return report


def _evaluate(cfg, policy, variant, execution, delay, run, gains, settings) -> dict:
    from sril_trl.evaluation.calibrate import with_calibration
    from sril_trl.evaluation.rollout import evaluate, policy_gains

    mode = ROWS[variant][1]
    offload = dict(settings["offload"])
    if settings["calibration"]:
        offload = with_calibration(offload, run, cfg.task, policy_gains(policy, gains))
    logger.info("latency sweep: %s %s d=%s on %s", variant, execution if delay != 0 else "(sync = async)",
                delay, run)
    report = evaluate(policy, cfg.task, mode, episodes=cfg.episodes, seed=cfg.eval_seed, max_steps=cfg.max_steps,
                      gains=gains, progress=False, delay=delay, execution=execution, workers=cfg.workers,
                      **offload)
    report["checkpoint"] = str(run)
    report["sweep_settings"] = settings
    return report


def _row(task, variant, execution, delay, seed, run, report) -> dict:
    summary = dict(report["summary"])
    summary.setdefault("delay_mean", 0.0 if delay == 0 else None)  # d = 0: nothing is held or late
    summary.setdefault("held_steps_mean", 0.0 if delay == 0 and summary["successes"] else None)
    return {"task": task, "variant": variant, "execution": execution, "delay": delay, "train_seed": seed,
            "checkpoint": str(run), "gains": report["gains"]["name"], "offload": report["offload"], **summary}


# ---------------------------------------------------------------------------------------------- reports
def mean_rows(rows: Sequence[dict]) -> list[dict]:
    """One row per (task, variant, execution, delay): the means over training seeds (costs over the seeds
    that have a success), stage rates averaged, episodes summed."""
    groups: dict = {}
    for row in rows:
        groups.setdefault((row["task"], row["variant"], row["execution"], row["delay"]), []).append(row)
    out = []
    for (task, variant, execution, delay), picked in groups.items():
        mean = {"task": task, "variant": variant, "execution": execution, "delay": delay,
                "seeds": len(picked), "episodes": sum(r["episodes"] for r in picked)}
        for key in MEAN_FIELDS:
            values = [r[key] for r in picked if r.get(key) is not None]
            mean[key] = sum(values) / len(values) if values else None
        mean["stage_rates"] = {c: sum(r["stage_rates"][c] for r in picked) / len(picked) for c in picked[0]["stage_rates"]}
        out.append(mean)
    return out


def _fmt(x, spec: str = "{:.2f}") -> str:
    return "-" if x is None else spec.format(x)


def markdown_table(summary: dict) -> str:
    """Success, stages and costs per executor, execution and delay (means over training seeds)."""
    means = mean_rows(summary["rows"])
    lines = []
    for task in dict.fromkeys(m["task"] for m in means):
        picked = [m for m in means if m["task"] == task]
        cols = list(picked[0]["stage_rates"])
        lines += [f"### {task}", "",
                  f"| executor | execution | d | success | {' | '.join(cols)} | steps | robot time (s) | loop time (s) "
                  "| policy calls | held steps | d per call |",
                  "|---|---|---:|---:|" + "---:|" * len(cols) + "---:|---:|---:|---:|---:|---:|"]
        for m in picked:
            stages = " | ".join(f"{100 * m['stage_rates'][c]:.1f}%" for c in cols)
            lines.append(
                f"| {ROW_NAMES.get(m['variant'], m['variant'])} | {m['execution']} | {m['delay']} | "
                f"{_fmt(None if m['success_rate'] is None else 100 * m['success_rate'], '{:.1f}%')} | "
                f"{stages} | {_fmt(m['steps_mean'], '{:.0f}')} | {_fmt(m['robot_time_s'])} | {_fmt(m['loop_time_s'])} | "
                f"{_fmt(m['policy_calls_mean'], '{:.0f}')} | {_fmt(m['held_steps_mean'], '{:.0f}')} | "
                f"{_fmt(m['delay_mean'])} |")
        n = picked[0]
        lines += ["", f"({n['episodes']} episodes per row over {n['seeds']} training seed(s); steps, times, calls and "
                      "held steps are means over successful episodes; d = 0 is the same loop in both executions.)", ""]
    return "\n".join(lines)


def write_reports(summary: dict, out: Path) -> None:
    out = Path(out)
    atomic_write_json(summary, out / "summary.json")
    header = f"Command: `{summary['command']}`\n\nMachine: {summary['machine']}\n\n"
    (out / "table.md").write_text(header + markdown_table(summary) + "\n")
    try:
        plot(summary, out / "success_vs_delay.png")
    except Exception as err:  # noqa: BLE001 - a plot must not lose the results
        logger.warning("could not plot: %s", err)


def plot(summary: dict, path: Path) -> Path:
    """Success rate and loop time to success against the delay, one line per executor and execution (a
    measured delay is a star at its mean delay per call)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    means = mean_rows(summary["rows"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    variants = list(dict.fromkeys(m["variant"] for m in means))
    for m_key in dict.fromkeys((m["task"], m["variant"], m["execution"]) for m in means):
        task, variant, execution = m_key
        points = [m for m in means if (m["task"], m["variant"], m["execution"]) == m_key]
        fixed = sorted((m for m in points if m["delay"] != MEASURED), key=lambda m: m["delay"])
        color = colors[variants.index(variant) % len(colors)]
        style, marker = ("-", "o") if execution == "sync" else ("--", "s")
        label = f"{ROW_NAMES.get(variant, variant)}, {execution}"
        for ax, key in zip(axes, ("success_rate", "loop_time_s")):
            ys = [float("nan") if m[key] is None else m[key] for m in fixed]
            ax.plot([m["delay"] for m in fixed], ys, style, marker=marker, color=color, label=label, alpha=0.85)
            for m in points:
                if m["delay"] == MEASURED and m["delay_mean"] is not None and m[key] is not None:
                    ax.plot([m["delay_mean"]], [m[key]], "*", markersize=12, color=color)
    axes[0].set(xlabel="inference delay d (control steps)", ylabel="success rate", ylim=(0, 1.05), title="success")
    axes[1].set(xlabel="inference delay d (control steps)", ylabel="loop time to success (s)",
                title="loop time (successful episodes)")
    axes[1].set_ylim(bottom=0)
    axes[0].legend(fontsize=7, handlelength=3.5)
    tasks = ", ".join(dict.fromkeys(m["task"] for m in means))
    fig.suptitle(f"{tasks}: success against inference delay (solid sync, dashed async; star: measured)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
