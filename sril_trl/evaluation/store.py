"""The results folder of ``sril bench`` and ``sril latency-sweep``: its lock, its result cache, its summary.

Both pipelines cache every evaluation as one JSON under ``<root>/<name>/evals/<task>/`` (so an interrupted
run resumes), hold the folder's lock while they run (:func:`results_lock`, one
:func:`~sril_trl.files.lock.output_lock` per folder) and end with the same :func:`write_summary`
(``summary.json`` from :func:`run_summary`, ``table.md`` and a plot).

The cache rule (:func:`cached_report`): an evaluation JSON carries the settings that made it
(``"sweep_settings"``, from :func:`eval_settings`: checkpoint, episodes, first seed, the episode's step limit
(the task's own when none is given: the number, so that a changed task limit is a different setting), servos,
the offloading rows' SRILOffload kwargs and whether they use the checkpoint's calibration, the sync
timeline of a delayed sync evaluation); it is reused only when they equal the settings asked for, never
because it exists, and when the checkpoint now at its path has the weights it ran (``"weights_sha256"``, when
both are known: a checkpoint trained again, e.g. on another machine, must reproduce them). Otherwise the
latency sweep stops with a :class:`StaleResultError` naming the file and both settings, and the bench
evaluates the row again (logging what differs), overwriting the file. One exception keeps committed results
readable: a bench evaluation written before the settings were recorded (``legacy=True``,
the bench's names) has none; it is accepted when what it records itself agrees (its episodes, first seed and
servos and step limit; not its checkpoint path, since benches share their baselines' evaluations). A cache that
recorded the task's default limit as ``None``, or a report without a limit (both from before the limit itself
was recorded), is read with the limit the task had then (:data:`LIMITS_WHEN_NULL`).

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from sril_trl.evaluation.store import StaleResultError, cached_report, eval_settings, save_report
    >>> path = Path(tempfile.mkdtemp()) / "evals" / "act_te_s0.json"
    >>> asked = eval_settings("runs/act_s0", task="transfer_cube", episodes=2, eval_seed=100, max_steps=None,
    ...                       gains=None, mode="act_te", offload={"cot": 0.8}, calibration=True)
    >>> asked["offload"], asked["calibration"], asked["max_steps"]  # only the offloading rows offload
    ({}, False, 400)
    >>> cached_report(path, asked) is None  # nothing cached yet
    True
    >>> save_report(path, {"seeds": [100, 101], "episodes": [{}, {}]}, asked)
    >>> cached_report(path, asked)["seeds"]
    [100, 101]
    >>> cached_report(path, {**asked, "episodes": 3})
    Traceback (most recent call last):
    ...
    sril_trl.evaluation.store.StaleResultError: ...act_te_s0.json was made with other settings (...); use another --name or remove it
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import platform
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Iterator

import torch

from sril_trl.data.demos import atomic_write_json
from sril_trl.files.lock import output_lock
from sril_trl.errors import UserError
from sril_trl.transforms.latency import SYNC_TIMELINE
from sril_trl.versions import software_versions

__all__ = ["SETTINGS_KEY", "WEIGHTS_KEY", "LIMITS_WHEN_NULL", "StaleResultError", "episode_limit", "eval_settings",
           "cached_report", "differences", "save_report", "results_lock", "run_summary", "write_summary"]

logger = logging.getLogger(__name__)

#: where an evaluation JSON keeps its settings (the name dates from the latency sweep, which recorded them first)
SETTINGS_KEY = "sweep_settings"
#: where an evaluation report keeps the fingerprint of the weights it ran
#: (:func:`~sril_trl.evaluation.rollout.evaluate`)
WEIGHTS_KEY = "weights_sha256"


#: each task's step limit while the caches recorded "the task's default" as ``max_steps: None`` (until
#: 2026-12-18); a null read from a cache means this, whatever the task's limit is now
LIMITS_WHEN_NULL = {"transfer_cube": 400, "bimanual_insertion": 400, "bimanual_extraction": 400,
                    "bimanual_stack": 500, "transfer_restore": 500, "bimanual_restore": 600,
                    "conveyor_handover": 650}


class StaleResultError(UserError, ValueError):
    """A cached evaluation was made with other settings than the ones asked for."""


def episode_limit(task: str, max_steps: int | None) -> int:
    """The step limit an evaluation of ``task`` runs under: ``max_steps``, else the task's own."""
    from sril_trl.envs.tasks import get_task

    return int(max_steps) if max_steps is not None else int(get_task(task).max_steps)


def eval_settings(checkpoint, *, task: str, episodes: int, eval_seed: int, max_steps: int | None, gains,
                  mode: str, offload: dict, calibration: bool, execution: str = "sync", delay=0) -> dict:
    """What decides an evaluation's result besides its row (variant, execution, delay): checked on reuse.
    ``max_steps``: the limit asked for (None: the task's, recorded as its number); ``gains``: the servos run
    on (a :class:`~sril_trl.envs.control.ServoGains`, or None for the checkpoint's own); ``offload`` and
    ``calibration`` count for the offloading mode (``"sril"``) only."""
    settings = {"checkpoint": str(checkpoint), "episodes": episodes, "eval_seed": eval_seed,
                "max_steps": episode_limit(task, max_steps), "gains": None if gains is None else gains.name,
                "offload": dict(offload) if mode == "sril" else {},
                "calibration": calibration and mode == "sril"}
    if execution == "sync" and delay != 0:  # refuses a result of the old sync, which skipped the waited steps
        settings["sync"] = SYNC_TIMELINE
    return settings


def _recorded_facts(report: dict, settings: dict) -> tuple[dict, dict]:
    """(what a settings-less report records of ``settings``, what ``settings`` asks for): the episodes, the
    first seed (when recorded) and the servos (when recorded and asked for)."""
    recorded = {"episodes": len(report.get("episodes", ()))}
    wanted = {"episodes": settings["episodes"]}
    if report.get("seeds"):
        recorded["eval_seed"], wanted["eval_seed"] = report["seeds"][0], settings["eval_seed"]
    if report.get("gains") and settings.get("gains") is not None:
        recorded["gains"], wanted["gains"] = report["gains"].get("name"), settings["gains"]
    limit = report.get("max_steps")
    if limit is None and "task" in report:  # written before reports recorded it: the task's limit of that time
        limit = LIMITS_WHEN_NULL.get(report["task"])
    if limit is not None and settings.get("max_steps") is not None:
        recorded["max_steps"], wanted["max_steps"] = limit, settings["max_steps"]
    return recorded, wanted


def _null_limit(stored: dict, report: dict) -> dict:
    """``stored`` with a ``max_steps`` of None (the task's default, as caches wrote it until 2026-12-18) replaced
    by that default's number then (:data:`LIMITS_WHEN_NULL`)."""
    if "max_steps" not in stored or stored["max_steps"] is not None or "task" not in report:
        return stored
    task = report["task"]
    return {**stored, "max_steps": LIMITS_WHEN_NULL.get(task) or episode_limit(task, None)}


def differences(stored: dict | None, settings: dict) -> str:
    """What differs between the ``stored`` settings and the ``settings`` asked for, key by key.

    Examples:
        >>> differences({"episodes": 50, "gains": "high"}, {"episodes": 20, "gains": "high", "max_steps": 9})
        'episodes: 50 -> 20, max_steps: (none) -> 9'
    """
    stored = stored or {}
    keys = [k for k in dict.fromkeys([*stored, *settings]) if stored.get(k, ...) != settings.get(k, ...)]
    show = lambda d, k: repr(d[k]) if k in d else "(none)"  # noqa: E731
    return ", ".join(f"{k}: {show(stored, k)} -> {show(settings, k)}" for k in keys)


def cached_report(path: Path, settings: dict, *, legacy: bool = False, stale: str = "raise",
                  weights: str | None = None) -> dict | None:
    """The evaluation cached at ``path`` if it was made with ``settings`` (None: not cached yet).

    A cached evaluation made with other settings (or, without recorded settings, when ``legacy`` is False or
    what it records disagrees) is never returned: ``stale="raise"`` (the latency sweep) raises, ``"evaluate"``
    (the bench) logs what differs and returns None, so that the caller evaluates it again and overwrites it.
    ``weights``: the :func:`~sril_trl.distributed.fingerprint` of the checkpoint now at the settings' path (None:
    not checked, e.g. no checkpoint there); a report that recorded other weights (``"weights_sha256"``: the
    checkpoint was retrained or replaced since) is stale in the same way. A report that recorded none (written
    before evaluations recorded it) is accepted.

    Raises:
        StaleResultError: it was made with other settings and ``stale`` is ``"raise"``.
        ValueError: it is not valid JSON.
    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        report = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err}); remove it to evaluate again") from None
    stored = report.get(SETTINGS_KEY)
    if stored is not None:
        stored = _null_limit(stored, report)
    if stored is None and legacy:
        recorded, wanted = _recorded_facts(report, settings)
        stored, settings = (recorded, wanted) if recorded != wanted else (settings, settings)
    recorded_weights = report.get(WEIGHTS_KEY)
    if weights is not None and recorded_weights is not None and recorded_weights != weights:
        stored, settings = {**(stored or {}), "weights": recorded_weights[:12]}, {**settings, "weights": weights[:12]}
    if stored != settings and stale == "evaluate":
        logger.warning("%s was made with other settings (%s); evaluating it again", path, differences(stored, settings))
        return None
    if stored != settings:
        raise StaleResultError(
            f"{path} was made with other settings ({stored}, now {settings}); use another --name or remove it"
        )
    return report


def save_report(path: Path, report: dict, settings: dict) -> None:
    """Cache ``report`` at ``path`` with the ``settings`` that made it."""
    report[SETTINGS_KEY] = settings
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(report, path)


@contextlib.contextmanager
def results_lock(*folders) -> Iterator[None]:
    """Hold the :func:`~sril_trl.files.lock.output_lock` of each folder (``<folder>.lock``; a folder named twice
    is locked once): a second run writing to any of them is refused."""
    with contextlib.ExitStack() as stack:
        for folder in dict.fromkeys(Path(f).resolve() for f in folders):
            stack.enter_context(output_lock(folder))
        yield


def run_summary(command: str, cfg, rows: list[dict]) -> dict:
    """A results summary: the command, the machine, the software's versions
    (:func:`~sril_trl.versions.software_versions`), the config dataclass ``cfg`` and the ``rows``."""
    return {
        "command": command,
        "machine": f"{platform.machine()} {platform.system()}, {os.cpu_count()} cores, torch {torch.__version__}, "
                   f"mujoco {software_versions()['mujoco']}",
        "software": software_versions(),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "rows": rows,
    }


#: config fields that say where and how a bench ran, not what it measured: a summary of other tasks made with
#: other values of these is still the same benchmark
EXECUTION_FIELDS = ("tasks", "workers", "train_jobs", "root", "cache")
#: config fields that only add rows, each labelled with its value (a downsample method's rows name it, a row its
#: servos and its training seed): a run that adds one for its tasks is still the same benchmark as the summary
#: of the other tasks, and a run of a task with other training seeds keeps that task's rows of the seeds it did
#: not run
ROW_FIELDS = ("downsample", "gains", "sril_gains", "train_seeds")
#: config fields that decide only how each checkpoint's COT is chosen on validation seeds: a run that changes
#: them for its tasks is still the same benchmark, and ``other_tasks_from`` records the values of the tasks
#: whose rows it keeps
CALIBRATION_FIELDS = ("calibrate_episodes", "calibrate_cots")


def merge_other_tasks(summary: dict, previous: dict | None, defaults: dict | None = None) -> dict:
    """``summary`` with the rows of ``previous`` (the folder's last summary) that it did not run again: those of
    the tasks it did not run, and those of its tasks' training seeds it did not run, when both are the same
    benchmark (configs equal but for :data:`EXECUTION_FIELDS`, :data:`ROW_FIELDS` and
    :data:`CALIBRATION_FIELDS`), so a bench run one task (or one training seed) at a time keeps every row. The
    merged summary's ``config["tasks"]`` lists every task, ``config["downsample"]``, ``["gains"]``,
    ``["sril_gains"]`` and ``["train_seeds"]`` every value of the two (each row names its own), and
    ``"other_tasks_from"`` the earlier commands whose rows it keeps: ``"tasks"``, with ``"train_seeds"`` where
    the entry holds only some of a task's seeds, and ``"settings"``: the calibration settings of those rows
    where they are not the merged config's. A previous summary of another configuration is replaced, with a
    warning naming the fields that differ and the tasks whose rows go. A setting that one of the two configs
    lacks (a summary written before the setting existed) counts as its value in ``defaults``.

    Examples:
        >>> old = {"command": "bench --tasks a", "config": {"tasks": ["a"], "steps": 3}, "rows": [{"task": "a"}]}
        >>> new = {"command": "bench --tasks b", "config": {"tasks": ["b"], "steps": 3}, "rows": [{"task": "b"}]}
        >>> merged = merge_other_tasks(new, old)
        >>> [r["task"] for r in merged["rows"]], merged["config"]["tasks"], merged["other_tasks_from"]
        (['a', 'b'], ['a', 'b'], [{'command': 'bench --tasks a', 'tasks': ['a']}])
        >>> newer = {**new, "config": {**new["config"], "phase": {}}}  # a setting added since ``old``
        >>> [r["task"] for r in merge_other_tasks(newer, old, defaults={"phase": {}})["rows"]]
        ['a', 'b']
        >>> calibrated = {**new, "config": {**new["config"], "calibrate_episodes": 50}}  # b calibrated on 50
        >>> at_20 = {**old, "config": {**old["config"], "calibrate_episodes": 20}}
        >>> merge_other_tasks(calibrated, at_20)["other_tasks_from"]
        [{'command': 'bench --tasks a', 'tasks': ['a'], 'settings': {'calibrate_episodes': 20}}]
        >>> more = {**new, "config": {**new["config"], "downsample": ["stride3", "gripper2-5"]}}  # a method for b
        >>> merge_other_tasks(more, {**old, "config": {**old["config"], "downsample": ["stride3"]}})["config"]
        {'tasks': ['a', 'b'], 'steps': 3, 'downsample': ['stride3', 'gripper2-5']}
        >>> two = {"command": "bench --tasks a --train-seeds 0,1", "config": {"tasks": ["a"], "train_seeds": [0, 1]},
        ...        "rows": [{"task": "a", "train_seed": 0}, {"task": "a", "train_seed": 1}]}
        >>> third = {"command": "bench --tasks a --train-seeds 2", "config": {"tasks": ["a"], "train_seeds": [2]},
        ...          "rows": [{"task": "a", "train_seed": 2}]}  # a third training seed for task a
        >>> merged = merge_other_tasks(third, two)
        >>> [r["train_seed"] for r in merged["rows"]], merged["config"]["train_seeds"]
        ([0, 1, 2], [0, 1, 2])
        >>> merged["other_tasks_from"]  # the rows of seeds 0 and 1 came from the first command
        [{'command': 'bench --tasks a --train-seeds 0,1', 'tasks': ['a'], 'train_seeds': [0, 1]}]
    """
    if not previous or not previous.get("rows"):
        return summary
    tasks = list(summary["config"]["tasks"])
    seeds = summary["config"].get("train_seeds")

    def run_again(row: dict) -> bool:
        return row.get("task") in tasks and (seeds is None or row.get("train_seed") is None
                                             or row["train_seed"] in seeds)

    kept = [r for r in previous["rows"] if not run_again(r)]
    if not kept:
        return summary
    other_tasks = list(dict.fromkeys(r["task"] for r in kept))
    defaults = defaults or {}
    new_config, old_config = summary["config"], previous.get("config", {})
    value = lambda config, k: config.get(k, defaults.get(k))  # noqa: E731
    differ = sorted(k for k in set(new_config) | set(old_config)
                    if k not in EXECUTION_FIELDS + ROW_FIELDS + CALIBRATION_FIELDS
                    and value(new_config, k) != value(old_config, k))
    if differ:
        logger.warning("the previous summary.json (tasks %s) was made with other settings (%s): its rows are "
                       "replaced; rerun those tasks with this configuration to keep them", other_tasks,
                       ", ".join(differ))
        return summary
    # where each kept row came from: the first earlier entry that holds it, else the previous run's own command
    earlier_entries = previous.get("other_tasks_from", [])
    own = {"command": previous.get("command", ""), "tasks": other_tasks}

    def source(row: dict) -> dict:
        return next((e for e in earlier_entries if row["task"] in e["tasks"]
                     and ("train_seeds" not in e or row.get("train_seed") in e["train_seeds"])), own)

    held = {id(src): (src, {}) for src in [*earlier_entries, own]}  # in order: source -> {task: its seeds}
    for row in kept:
        held[id(source(row))][1].setdefault(row["task"], set()).add(row.get("train_seed"))
    sources_of = {t: {"this run"} for t in tasks}  # a task's seeds are named where its rows have several sources
    for src, by_task in held.values():
        for task in by_task:
            sources_of.setdefault(task, set()).add(id(src))
    entries = {}
    for src, by_task in held.values():
        # the calibration settings of these rows, where they are not the merged config's
        made = {k: src.get("settings", {}).get(k, value(old_config, k)) for k in CALIBRATION_FIELDS}
        differs = {k: v for k, v in made.items() if v != value(new_config, k)}
        for task, task_seeds in by_task.items():
            named = sorted(task_seeds) if len(sources_of[task]) > 1 and None not in task_seeds else None
            key = (src["command"], json.dumps(differs, sort_keys=True), json.dumps(named))
            entry = entries.setdefault(key, {"command": src["command"], "tasks": [],
                                             **({"train_seeds": named} if named else {}),
                                             **({"settings": differs} if differs else {})})
            entry["tasks"].append(task)
    logger.info("summary.json keeps the rows of %s from the previous run", ", ".join(
        f"{', '.join(e['tasks'])}" + (f" (training seeds {', '.join(map(str, e['train_seeds']))})"
                                      if "train_seeds" in e else "") for e in entries.values()))
    order = [t for t in previous["config"].get("tasks", []) if t in other_tasks] + tasks
    rows_from = {k: list(dict.fromkeys([*(old_config.get(k) or []), *(new_config.get(k) or [])]))
                 for k in ROW_FIELDS if k in new_config or k in old_config}
    return {**summary, "config": {**summary["config"], "tasks": list(dict.fromkeys(order + other_tasks)), **rows_from},
            "rows": sorted(kept + summary["rows"], key=lambda r: (order.index(r["task"]) if r["task"] in order
                                                                  else len(order), r.get("train_seed") or 0)),
            "other_tasks_from": list(entries.values())}


def simulator_note(summary: dict) -> str:
    """One line naming the rows whose evaluations ran on another MuJoCo than the summary's machine, per task and
    version ("not recorded": an evaluation from before reports recorded it); ``""`` when every row ran on it or
    the summary records no version. A summary's machine is its last run's, and a cached evaluation outlives an
    install, so a row keeps its own.

    Examples:
        >>> rows = [{"task": "a", "mujoco": "4.2.0"}, {"task": "b", "mujoco": "4.1.0"}, {"task": "b"}]
        >>> simulator_note({"software": {"mujoco": "4.2.0"}, "rows": rows})
        'Evaluated on another simulator than this machine (mujoco 4.2.0): b (1 row on mujoco 4.1.0, 1 not recorded)'
        >>> simulator_note({"software": {"mujoco": "4.2.0"}, "rows": rows[:1]})
        ''
    """
    here = (summary.get("software") or {}).get("mujoco")
    if here is None:  # a summary from before summaries recorded versions: nothing to compare with
        return ""
    other: dict[str, dict[str, int]] = {}
    for row in summary["rows"]:
        version = row.get("mujoco")
        if version != here:
            counts = other.setdefault(row["task"], {})
            counts[version or ""] = counts.get(version or "", 0) + 1
    if not other:
        return ""

    def count(version: str, n: int) -> str:
        return f"{n} not recorded" if not version else f"{n} row{'s' if n > 1 else ''} on mujoco {version}"

    return (f"Evaluated on another simulator than this machine (mujoco {here}): " + "; ".join(
        f"{task} ({', '.join(count(v, n) for v, n in sorted(c.items(), reverse=True))})" for task, c in other.items()))


def write_summary(summary: dict, out: Path, table: Callable[[dict], str],
                  plot: Callable[[dict, Path], object] | None = None, plot_name: str = "") -> None:
    """Write ``out/summary.json``, ``out/table.md`` (the command, the machine and its :func:`simulator_note`, then
    ``table(summary)``) and, with ``plot``, ``out/<plot_name>`` (a plot that fails is a warning: it must not lose
    the results)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(summary, out / "summary.json")
    header = f"Command: `{summary['command']}`\n\n"
    for earlier in summary.get("other_tasks_from", []):
        settings = ", ".join(f"{k} {v}" for k, v in earlier.get("settings", {}).items())
        seeds = earlier.get("train_seeds")
        header += f"Rows of {', '.join(earlier['tasks'])}"
        header += f" (training seeds {', '.join(map(str, seeds))})" if seeds else ""
        header += f" from: `{earlier['command']}`"
        header += f" ({settings})\n\n" if settings else "\n\n"
    header += f"Machine: {summary['machine']}\n\n"
    note = simulator_note(summary)
    header += f"{note}\n\n" if note else ""
    (out / "table.md").write_text(header + table(summary) + "\n")
    if plot is None:
        return
    try:
        plot(summary, out / plot_name)
    except Exception as err:  # noqa: BLE001 - a plot must not lose the results
        logger.warning("could not plot: %s", err)
