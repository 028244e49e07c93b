"""The Table I benchmark: demos -> ACT on raw demos, SRIL on accelerated demos -> four execution variants.

Rows (paper Table I): ``act_chunk`` ACT (no integration: open-loop chunks), ``act_te`` ACT (temporal
ensemble every step), ``sril_no_sil`` SRIL (w/o SIL: the SRIL checkpoint executed like ``act_te``),
``sril`` SRIL (ensemble + cognitive offloading); optional ``diffusion`` (Diffusion Policy, open-loop chunks as in
the paper), ``diffusion_te`` (the same checkpoint, temporal ensemble every step) and ``diffusion_sril`` (the same
checkpoint with ensemble + cognitive offloading); optional ``sril_act_no_sil`` / ``sril_act`` (SRIL's accelerated
demos and execution with ACT's network: the ``act`` preset trained on the same accelerated demos as the ``sril``
rows, executed like ``act_te`` / with offloading). ``BenchConfig.diffusion`` overrides the training settings of the
diffusion checkpoint (it needs more steps than ACT). Every stage of the pipeline is cached under the output folder
(datasets, checkpoints, one JSON per evaluation), so an interrupted bench resumes; a task whose evaluation JSONs
are all in the results folder is read back from them without recording or training anything (the cache folder
may be gone, e.g. on a fresh clone); one made with other settings is not reused but evaluated again
(:func:`~sril_trl.evaluation.store.cached_report`). With ``train_jobs`` > 1 every checkpoint is trained
first, that many side by side in their own processes
(:func:`~sril_trl.evaluation.bench_checkpoints.train_checkpoints`: the same tensors as one after the other).

Fast execution: ``downsample`` lists the demo accelerations SRIL is trained on (``spam``, ``strideN``,
``phaseP-C``, ``gripperP-C``, ``entropy``) and ``gains`` the servos
(:class:`~sril_trl.envs.control.ServoGains`). The baselines (ACT,
Diffusion Policy) are trained once on the raw demos and evaluated under every servo setting, so no speed-up
is credited to the controller alone; SRIL gets one checkpoint per (acceleration, servos), trained on the
accelerated demos re-simulated on those servos (``resimulate``, required for non-stock servos). With
``calibrate`` the ``sril`` row uses the COT/MCOD that :func:`~sril_trl.evaluation.calibrate.calibrate` picks on
validation seeds. Every row carries ``downsample`` (``"none"`` for the baselines) and ``gains``. The rows are
:mod:`~sril_trl.evaluation.rows`' registry, the tables and plots :mod:`~sril_trl.evaluation.report`'s.

Examples:
    >>> from sril_trl.evaluation.bench import ROWS
    >>> [(v, ROWS[v]) for v in ("act_te", "sril")]
    [('act_te', ('act', 'act_te')), ('sril', ('sril', 'sril'))]
"""
from __future__ import annotations

import json
import logging
import re
from pathlib import Path

from sril_trl import distributed
from sril_trl.data.accelerate import is_entropy
from sril_trl.envs.control import ServoGains
from sril_trl.evaluation import store
from sril_trl.evaluation.bench_checkpoints import CheckpointJob, checkpoint_dir, train_checkpoint, train_checkpoints
from sril_trl.evaluation.bench_config import BenchConfig, check_config, config_defaults
from sril_trl.evaluation.report import bench_plot, bench_table, num
from sril_trl.evaluation.rows import ACCELERATED, ROW_NAMES, ROWS, row_key, row_name  # noqa: F401
from sril_trl.evaluation.store import run_summary  # noqa: F401

__all__ = ["ROWS", "ROW_NAMES", "ACCELERATED", "BenchConfig", "check_config", "run_bench", "write_reports",
           "markdown_table"]

logger = logging.getLogger(__name__)

#: the bench's table.md (:func:`sril_trl.evaluation.report.bench_table`)
markdown_table = bench_table


def _tag(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "-", name)


def _sril_tag(method: str, gains: ServoGains) -> str:
    """The cache/result name part of a SRIL (acceleration, servos); "" for SPAM on stock servos, whose
    names predate the fast-execution rows."""
    return "" if method == "spam" and gains.is_stock else f"{method}_{_tag(gains.name)}"


#: the servos the bench records its raw demos on (the baselines' and the recorded SRIL rows' training data)
RECORDED_GAINS = ServoGains.resolve("stock")


def _raw_dataset(cfg: BenchConfig, task: str) -> Path:
    """The raw demos of ``task`` (stock servos; recorded once, then reused)."""
    from sril_trl.data import record_demos

    raw = cfg.work / "data" / task
    if not (raw / "meta.json").exists():
        record_demos(task, cfg.demos, raw, obs=cfg.obs, cameras=cfg.cameras,
                     image_size=tuple(cfg.image_size), seed=cfg.demo_seed)
    return raw


def _accelerated_dataset(cfg: BenchConfig, task: str, raw: Path, method: str, gains: ServoGains,
                         proxy: Path | None) -> Path:
    """``raw`` accelerated by ``method`` (re-simulated on ``gains`` when ``cfg.resimulate``), made once."""
    from sril_trl.data.accelerate import downsample_dataset, make_accelerator

    tag = _sril_tag(method, gains) or "spam"
    out = cfg.work / "data" / (f"{task}_{tag}" + ("_sim" if cfg.resimulate else ""))
    if not (out / "meta.json").exists():
        accel = make_accelerator(method, spam=cfg.spam, proxy=proxy)
        plot = cfg.out / f"spam_{task}.png" if method == "spam" and gains.is_stock else None
        downsample_dataset(raw, out, accel, plot=plot, resimulate=cfg.resimulate, gains=gains, overwrite=True)
    return out


def _sril_servos(cfg: BenchConfig, sril_gains: list[ServoGains]) -> list[tuple[ServoGains, ServoGains]]:
    """(servos of the training observations, servos run on) of the SRIL rows: re-simulated demos are trained
    and run on each setting; recorded demos keep the raw demos' (stock) observations, one checkpoint run on
    every setting."""
    if cfg.resimulate:
        return [(g, g) for g in sril_gains]
    return [(RECORDED_GAINS, g) for g in sril_gains]


def _checkpoint_tag(preset: str, method: str, gains: ServoGains) -> str:
    """The run-folder tag of a ``preset`` checkpoint on the ``method``/``gains`` accelerated demos."""
    # only SRIL's SPAM/stock names predate the tags: an ACT net on SPAM is act_spam_s0
    tag = _sril_tag(method, gains)
    return tag if preset == "sril" else tag or method


def _pretrain(cfg: BenchConfig, all_gains: list[ServoGains], sril_gains: list[ServoGains]) -> None:
    """Train every checkpoint the bench needs, ``cfg.train_jobs`` at a time, before any evaluation; the
    checkpoints on entropy-accelerated demos after the others (their demos need the proxy checkpoint)."""
    baselines = dict.fromkeys(ROWS[v][0] for v in cfg.variants if v not in ACCELERATED)
    accelerated = dict.fromkeys(ROWS[v][0] for v in cfg.variants if v in ACCELERATED)
    for entropy in (False, True):
        jobs = []
        for task in cfg.tasks:
            if _task_evaluated(cfg, task, all_gains, sril_gains):
                continue
            raw = _raw_dataset(cfg, task)
            proxy = CheckpointJob(task, "act", cfg.train_seeds[0], raw)
            if not entropy:
                jobs += [CheckpointJob(task, p, s, raw) for s in cfg.train_seeds for p in baselines]
                jobs += [proxy] if accelerated and any(map(is_entropy, cfg.downsample)) else []
            for method in cfg.downsample if accelerated else ():
                if is_entropy(method) != entropy:
                    continue
                for gains in dict.fromkeys(data for data, _ in _sril_servos(cfg, sril_gains)):
                    data = _accelerated_dataset(cfg, task, raw, method, gains,
                                                checkpoint_dir(cfg, proxy) if entropy else None)
                    jobs += [CheckpointJob(task, p, s, data, _checkpoint_tag(p, method, gains))
                             for s in cfg.train_seeds for p in accelerated]
        train_checkpoints(cfg, list(dict.fromkeys(jobs)), cfg.train_jobs)


def _offload_kwargs(cfg: BenchConfig, task: str, mode: str, run: Path, gains: ServoGains) -> dict:
    if mode != "sril":
        return {}
    explicit = {**cfg.offload, **cfg.task_offload.get(task, {})}
    if not cfg.calibrate:
        return explicit
    from sril_trl.evaluation.calibrate import with_calibration

    return with_calibration(explicit, run, task, gains)


def _calibration_differs(cfg: BenchConfig, task: str, run: Path, gains: ServoGains) -> list[str]:
    """How ``run``'s saved calibration for ``gains`` was made otherwise than the bench asks (empty: as asked,
    or none saved)."""
    from sril_trl.evaluation.calibrate import calibration_differs, load_calibration

    if load_calibration(run, task, gains) is None:
        return []
    return calibration_differs(run, gains, episodes=cfg.calibrate_episodes, cots=cfg.calibrate_cots,
                               max_steps=store.episode_limit(task, cfg.max_steps))


def _calibrate(cfg: BenchConfig, task: str, run: Path, gains: ServoGains) -> None:
    """Calibrate ``run`` for ``gains`` unless it was, with the bench's calibration episodes, COTs and limit."""
    from sril_trl.evaluation.calibrate import calibrate, load_calibration
    from sril_trl.modules import load_policy

    if load_calibration(run, task, gains) is not None:
        differs = _calibration_differs(cfg, task, run, gains)
        if not differs:
            return
        logger.info("%s on %s was calibrated with %s: calibrating again", run, gains.name, ", ".join(differs))
    calibrate(load_policy(run, task=task), task, run=run, cots=cfg.calibrate_cots,
              episodes=cfg.calibrate_episodes, gains=gains, workers=cfg.workers, max_steps=cfg.max_steps)


def _settings(cfg: BenchConfig, task: str, variant: str, run: Path, gains: ServoGains) -> dict:
    """The settings an evaluation of the bench is cached with (:func:`~sril_trl.evaluation.store.eval_settings`)."""
    mode = ROWS[variant][1]
    return store.eval_settings(run, task=task, episodes=cfg.episodes, eval_seed=cfg.eval_seed, max_steps=cfg.max_steps,
                               gains=gains, mode=mode, offload={**cfg.offload, **cfg.task_offload.get(task, {})},
                               calibration=cfg.calibrate)


def _ran_with_calibration(cfg: BenchConfig, task: str, mode: str, run: Path, gains: ServoGains, report: dict) -> bool:
    """Whether a cached offloading ``report`` ran with the COT and MCOD that ``run``'s calibration holds now
    (a checkpoint calibrated again since is evaluated again); True for other rows, or with no calibration here."""
    wanted = _offload_kwargs(cfg, task, mode, run, gains)
    ran = report.get("offload") or {}
    return all(ran.get(k) == wanted[k] for k in ("cot", "mcod") if k in wanted)


def _evaluate_row(cfg, task, variant, seed, run, gains, result_file) -> dict:
    from sril_trl.evaluation.api import evaluate
    from sril_trl.modules import load_policy

    mode = ROWS[variant][1]
    settings = _settings(cfg, task, variant, run, gains)
    policy = load_policy(run, task=task)
    cached = store.cached_report(result_file, settings, legacy=True, stale="evaluate",
                                 weights=distributed.fingerprint(policy))
    if cached is not None and _ran_with_calibration(cfg, task, mode, run, gains, cached):
        return cached
    report = evaluate(policy, task, mode, episodes=cfg.episodes, seed=cfg.eval_seed, gains=gains,
                      max_steps=cfg.max_steps, workers=cfg.workers, **_offload_kwargs(cfg, task, mode, run, gains))
    report["checkpoint"] = str(run)
    store.save_report(result_file, report, settings)
    return report


def run_bench(cfg: BenchConfig, command: str = "") -> dict:
    """Run (or resume) the benchmark; returns the summary written to ``<root>/<name>/summary.json``.

    The results folder and the cache folder are locked while it runs (``<folder>.lock``): a second bench of
    the same name is refused.
    """
    all_gains, sril_gains = check_config(cfg)
    with store.results_lock(cfg.out, cfg.work):
        return _run_bench(cfg, all_gains, sril_gains, command)


def _run_bench(cfg: BenchConfig, all_gains: list[ServoGains], sril_gains: list[ServoGains], command: str) -> dict:
    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.train_jobs > 1:
        _pretrain(cfg, all_gains, sril_gains)
    rows = []
    baselines = [v for v in cfg.variants if v not in ACCELERATED]
    srils = [v for v in cfg.variants if v in ACCELERATED]
    for task in cfg.tasks:
        done = _finished_rows(cfg, task, all_gains, sril_gains)
        if done is not None:
            rows += done
            continue
        raw = _raw_dataset(cfg, task)
        for seed in cfg.train_seeds:
            runs = {}
            for variant in baselines:
                preset = ROWS[variant][0]
                runs.setdefault(preset, train_checkpoint(cfg, CheckpointJob(task, preset, seed, raw)))
                for gains in all_gains:
                    report = _evaluate_row(cfg, task, variant, seed, runs[preset], gains,
                                           _result_file(cfg, task, variant, seed, "none", gains))
                    rows.append(_row(task, variant, seed, "none", gains, report, RECORDED_GAINS))
            for method in cfg.downsample if srils else ():
                proxy = None
                if is_entropy(method):  # DemoSpeedup's proxy: a policy trained on the raw demos
                    proxy = train_checkpoint(cfg, CheckpointJob(task, "act", cfg.train_seeds[0], raw))
                for data_gains, gains in _sril_servos(cfg, sril_gains):
                    data = _accelerated_dataset(cfg, task, raw, method, data_gains, proxy)
                    accelerated = {}  # preset -> its checkpoint on these demos
                    for variant in srils:
                        preset = ROWS[variant][0]
                        if preset not in accelerated:
                            accelerated[preset] = train_checkpoint(cfg, CheckpointJob(
                                task, preset, seed, data, _checkpoint_tag(preset, method, data_gains)))
                            if cfg.calibrate and any(ROWS[v] == (preset, "sril") for v in srils):
                                _calibrate(cfg, task, accelerated[preset], gains)
                        report = _evaluate_row(cfg, task, variant, seed, accelerated[preset], gains,
                                               _result_file(cfg, task, variant, seed, method, gains, data_gains))
                        rows.append(_row(task, variant, seed, method, gains, report, data_gains, cfg.resimulate))
    previous = cfg.out / "summary.json"
    summary = store.merge_other_tasks(run_summary(command, cfg, rows),
                                      json.loads(previous.read_text()) if previous.is_file() else None,
                                      defaults=config_defaults())
    write_reports(summary, cfg.out)
    return summary


def _result_file(cfg: BenchConfig, task: str, variant: str, seed: int, method: str, gains: ServoGains,
                 data_gains: ServoGains | None = None) -> Path:
    """The evaluation JSON of one row (``method`` "none": a baseline on the raw demos); ``data_gains``: the
    servos of the training observations when they differ from ``gains`` (recorded demos run on other servos:
    ``..._stock_on-high_s0.json``)."""
    if method == "none":
        tag = "" if gains.is_stock else f"_{_tag(gains.name)}"
        return cfg.out / "evals" / task / f"{variant}{tag}_s{seed}.json"
    data_gains = gains if data_gains is None else data_gains
    tag = _sril_tag(method, data_gains)
    if data_gains != gains:
        tag = f"{tag or method}_on-{_tag(gains.name)}"
    return cfg.out / "evals" / task / (f"{variant}_{tag}_s{seed}.json" if tag else f"{variant}_s{seed}.json")


def _planned_rows(cfg: BenchConfig, task: str, all_gains: list[ServoGains], sril_gains: list[ServoGains]):
    """(variant, seed, downsample, gains, training data's servos) of every row of ``task``, in the order the
    bench runs them."""
    baselines = [v for v in cfg.variants if v not in ACCELERATED]
    srils = [v for v in cfg.variants if v in ACCELERATED]
    for seed in cfg.train_seeds:
        yield from ((v, seed, "none", g, RECORDED_GAINS) for v in baselines for g in all_gains)
        yield from ((v, seed, m, g, data) for m in (cfg.downsample if srils else ())
                    for data, g in _sril_servos(cfg, sril_gains) for v in srils)


def _row_checkpoint(cfg: BenchConfig, task: str, variant: str, seed: int, method: str, data_gains: ServoGains) -> Path:
    """The run folder of a row's checkpoint (what :func:`train_checkpoint` returns for it)."""
    preset = ROWS[variant][0]
    tag = "" if method == "none" else _checkpoint_tag(preset, method, data_gains)
    return checkpoint_dir(cfg, CheckpointJob(task, preset, seed, cfg.work / "data" / task, tag))


def _cached_rows(cfg: BenchConfig, task: str, all_gains, sril_gains) -> list[tuple[tuple, dict | None]]:
    """Every planned row of ``task`` with its cached evaluation (None: not evaluated yet, or an offloading row
    whose checkpoint was calibrated otherwise than asked); a cached evaluation made with other settings is
    refused here, before anything is trained."""
    out, weights = [], {}
    for row in _planned_rows(cfg, task, all_gains, sril_gains):
        variant, seed, method, gains, data_gains = row
        run = _row_checkpoint(cfg, task, variant, seed, method, data_gains)
        if run not in weights:
            weights[run] = _trained_weights(run)
        report = store.cached_report(_result_file(cfg, task, *row), _settings(cfg, task, variant, run, gains),
                                     legacy=True, stale="evaluate", weights=weights[run])
        mode = ROWS[variant][1]
        if report is not None and cfg.calibrate and mode == "sril" and (
                _calibration_differs(cfg, task, run, gains)
                or not _ran_with_calibration(cfg, task, mode, run, gains, report)):
            report = None  # its checkpoint is calibrated again first, or was since this report
        out.append((row, report))
    return out


def _trained_weights(run: Path) -> str | None:
    """The :func:`~sril_trl.distributed.fingerprint` of a finished training's checkpoint (None: none there,
    e.g. a fresh clone reading committed results, or a training still running)."""
    from sril_trl.modules import load_policy

    return distributed.fingerprint(load_policy(run)) if (Path(run) / "done.json").exists() else None


def _task_evaluated(cfg: BenchConfig, task: str, all_gains, sril_gains) -> bool:
    """Whether every row of ``task`` has its evaluation JSON (then nothing is recorded or trained for it)."""
    return all(report is not None for _, report in _cached_rows(cfg, task, all_gains, sril_gains))


def _finished_rows(cfg: BenchConfig, task: str, all_gains, sril_gains) -> list[dict] | None:
    """The rows of ``task`` read back from its evaluation JSONs when every one of them is there (even if the
    cache folder is gone); ``None`` otherwise."""
    cached = _cached_rows(cfg, task, all_gains, sril_gains)
    if any(report is None for _, report in cached):
        return None
    logger.info("%s: every evaluation is in %s; nothing to train", task, cfg.out / "evals" / task)
    return [_row(task, *row[:4], report, row[4], cfg.resimulate) for row, report in cached]


def _row(task, variant, seed, downsample, gains, report, data_gains: ServoGains, resimulated: bool = False) -> dict:
    """A summary row; ``train_data`` says what the checkpoint was trained on ("raw": the raw demos; "recorded":
    accelerated demos with their recorded observations; "resimulated": accelerated demos replayed on
    ``train_gains``), ``train_gains`` the servos those observations come from, ``gains`` the servos run on,
    ``mujoco`` the simulator's version the evaluation recorded (None: one from before reports recorded it)."""
    data = "raw" if downsample == "none" else "resimulated" if resimulated else "recorded"
    row = {"task": task, "variant": variant, "train_seed": seed, "downsample": downsample, "gains": gains.name,
           "train_data": data, "train_gains": data_gains.name, "offload": report["offload"],
           "mujoco": (report.get("software") or {}).get("mujoco"), **report["summary"]}
    logger.info("%s %s [%s, %s] seed %d: success %.0f%%, steps %s, calls %s", task, variant, downsample,
                gains.name, seed, 100 * row["success_rate"], num(row["steps_mean"], "{:.1f}"),
                num(row["policy_calls_mean"], "{:.1f}"))
    return row


def write_reports(summary: dict, out: Path) -> None:
    """Write the bench's ``summary.json``, ``table.md`` and ``speed.png`` to ``out``."""
    store.write_summary(summary, out, bench_table, bench_plot, "speed.png")
