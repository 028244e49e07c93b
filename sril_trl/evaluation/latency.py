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
never reused silently (:func:`~sril_trl.evaluation.store.cached_report`, the bench's cache rule too). The folder
is locked while the sweep runs. The sweep writes ``summary.json``
(``rows`` with ``task, variant, execution, delay, train_seed, episodes, success_rate, stage_rates,
robot_time_s, loop_time_s, policy_calls_mean``, the held steps and the mean delay per call), ``table.md``
(means over seeds) and ``success_vs_delay.png`` (:mod:`~sril_trl.evaluation.report`).

Examples:
    >>> from sril_trl.evaluation.latency import result_name
    >>> result_name("act_te", "async", 4, "act_s0"), result_name("sril", "sync", 0, "sril_s1")
    ('act_te_async_d4_act_s0', 'sril_d0_sril_s1')
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from sril_trl import distributed
from sril_trl.evaluation import store
from sril_trl.evaluation.report import MEAN_FIELDS, latency_plot, latency_table, mean_rows  # noqa: F401
from sril_trl.evaluation.rows import ROWS
from sril_trl.evaluation.store import StaleResultError, run_summary
from sril_trl.transforms.latency import EXECUTIONS, check_delay

__all__ = ["DEFAULT_DELAYS", "LatencySweepConfig", "run_latency_sweep", "result_name", "markdown_table",
           "StaleResultError"]

logger = logging.getLogger(__name__)

#: the delays of the sweep (control steps; 12 ~ the paper-size pixel policy's 243 ms per call on a CPU)
DEFAULT_DELAYS = (0, 1, 2, 4, 8, 12)
#: the sweep's table.md and plot (:mod:`sril_trl.evaluation.report`)
markdown_table, plot = latency_table, latency_plot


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
    with store.results_lock(cfg.out):
        return _run(cfg, checkpoints, command)


def _run(cfg: LatencySweepConfig, checkpoints, command: str) -> dict:
    from sril_trl.envs.control import parse_gains
    from sril_trl.modules import load_policy

    cfg.out.mkdir(parents=True, exist_ok=True)
    gains = None if cfg.gains is None else parse_gains(cfg.gains)
    rows = []
    for preset, run, tag, seed in checkpoints:
        policy = load_policy(run, task=cfg.task)
        weights = distributed.fingerprint(policy)
        for variant in [v for v in cfg.variants if ROWS[v][0] == preset]:
            for execution in cfg.executions:
                for delay in cfg.delays:  # d = 0: one file, evaluated under the first execution, reused
                    path = cfg.out / "evals" / cfg.task / f"{result_name(variant, execution, delay, tag)}.json"
                    settings = _settings(cfg, variant, run, gains, execution if delay != 0 else "sync", delay)
                    report = store.cached_report(path, settings, weights=weights)
                    if report is None:
                        report = _evaluate(cfg, policy, variant, execution if delay != 0 else "sync", delay,
                                           run, gains, settings)
                        store.save_report(path, report, settings)
                    rows.append(_row(cfg.task, variant, execution, delay, seed, run, report))
    summary = run_summary(command, cfg, rows)
    write_reports(summary, cfg.out)
    return summary


def _settings(cfg: LatencySweepConfig, variant: str, run: Path, gains, execution: str, delay) -> dict:
    """What decides an evaluation's result besides (variant, execution, delay): checked on reuse."""
    return store.eval_settings(run, task=cfg.task, episodes=cfg.episodes, eval_seed=cfg.eval_seed, max_steps=cfg.max_steps,
                               gains=gains, mode=ROWS[variant][1], offload=cfg.offload,
                               calibration=cfg.calibration, execution=execution, delay=delay)


def _evaluate(cfg, policy, variant, execution, delay, run, gains, settings) -> dict:
    from sril_trl.evaluation.api import evaluate
    from sril_trl.evaluation.calibrate import with_calibration
    from sril_trl.evaluation.rollout import policy_gains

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
    return report


def _row(task, variant, execution, delay, seed, run, report) -> dict:
    summary = dict(report["summary"])
    summary.setdefault("delay_mean", 0.0 if delay == 0 else None)  # d = 0: nothing is held or late
    summary.setdefault("held_steps_mean", 0.0 if delay == 0 and summary["successes"] else None)
    return {"task": task, "variant": variant, "execution": execution, "delay": delay, "train_seed": seed,
            "checkpoint": str(run), "gains": report["gains"]["name"], "offload": report["offload"], **summary}


def write_reports(summary: dict, out: Path) -> None:
    """Write the sweep's ``summary.json``, ``table.md`` and ``success_vs_delay.png`` to ``out``."""
    store.write_summary(summary, out, latency_table, latency_plot, "success_vs_delay.png")
