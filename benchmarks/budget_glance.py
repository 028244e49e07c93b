"""The six tasks at their chosen training budgets, at a glance: ACT (TE) against the paper's ACT, and the fast
row (SRIL's executor with ACT's network on every-3rd-target demos re-simulated on stiff servos) against ACT (TE).

Each task's rows come from the bench run that trained it at its chosen budget (`benchmarks/learning_curve.py`):
30000 steps for stack and the two restore tasks (the restore tasks' curves peak there; stack's is level from
10000 to 30000 on validation seeds, and its 10000-step rows, `budget10k`, are reported beside; its third training seed
is `stack_seed2`'s, pooled, and bimanual restore's `restore_seed2`'s), 10000 for
insertion (its curve doubles from 3000 to 10000), and the bench's 3000 steps for transfer cube and extraction,
where ACT (TE) is already at or above the paper's ACT. Both bars of the issue are checked per task: ACT (TE) within 10 points of
the paper's ACT, and the fast row at >= ACT (TE) - 3 points in <= 0.35x of ACT (TE, stock)'s robot time. Writes
``table.md`` and ``glance.png`` to ``--out``; nothing is trained or evaluated.

``--recorded`` checks issue 27's two bars instead, on the rows trained on *recorded* accelerated demos (no
re-simulation): SRIL (ACT net) on the stock servos at >= ACT (TE) - 3 points in <= 0.5x of ACT (TE, stock)'s robot
time, and on stiffer servos at the same success in <= 0.35x. ACT (TE) and the recorded rows come from two bench runs
on the same raw demos and evaluation seeds, at the same training budget, ACT (TE) pooled over each recorded row's
training seeds (both checked); written to
``benchmarks/results/recorded_glance/``.

    python benchmarks/budget_glance.py
    python benchmarks/budget_glance.py --source bimanual_stack=budget10k
    python benchmarks/budget_glance.py --recorded

A source written ``A+B`` pools the rows of two bench runs of one protocol that trained other seeds (e.g. a third
training seed run later under another name): every setting but the seeds, the tasks, the rows each adds (its
variants, methods and servos) and whether it re-simulated its demos must be equal, no (task, row, seed) may be in
both, and a row both hold must be trained on the same data (recorded or re-simulated, on the same servos).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sril_trl.envs.control import parse_gains
from sril_trl.evaluation.store import EXECUTION_FIELDS, ROW_FIELDS
from sril_trl.evaluation.rows import row_key, with_train_data
from sril_trl.evaluation.table1 import PAPER_TABLE_I, PAPER_TASKS, pooled_cells

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
ACT_TE = ("act_te", "none", "stock")
#: task -> (results folder, the fast row's key): the runs at each task's chosen budget
SOURCES = {
    "transfer_cube": ("fast_actnet", ("sril_act", "stride3", "high")),
    "bimanual_extraction": ("fast_new", ("sril_act", "stride3", "firm")),
    "bimanual_stack": ("budget30k+stack_seed2", ("sril_act", "stride3", "firm")),  # a third training seed
    "bimanual_insertion": ("budget10k", ("sril_act", "stride3", "high")),
    "transfer_restore": ("budget30k", ("sril_act", "stride3", "firm")),
    "bimanual_restore": ("budget30k+restore_seed2", ("sril_act", "stride3", "firm")),  # a third training seed
}
#: the bars: ACT (TE) within this of the paper's ACT; the fast row within this of ACT (TE), at most this ratio
PAPER_GAP, SUCCESS_GAP, TIME_RATIO = 0.10, 0.03, 0.35
#: issue 27's time bars for rows trained on recorded demos: on the servos that recorded them, and on stiffer ones
STOCK_RATIO = 0.5
#: the stock servos with the clipped command boost chosen on insertion's validation seeds (docs/results_fast.md)
BOOSTED = "stock,boost=1,boost_clip=0.03,boost_gripper=1"

#: task -> (ACT (TE)'s results folder, [(the recorded row's folder, its key[, its own ACT (TE) folder]), ...]), at
#: each task's chosen budget: 30000 steps for stack and the restore tasks, 10000 for insertion, the bench's 3000 for
#: the other two
RECORDED_SOURCES = {
    "transfer_cube": ("fast_actnet+tc_seed2", [("recorded", ("sril_act", "stride3", "stock")),
                                               ("recorded", ("sril_act", "stride3 recorded", "high")),
                                               ("recorded_stride2", ("sril_act", "stride2", "stock")),
                                               ("recorded_stride25+tc_seed2", ("sril_act", "stride2.5", "stock")),
                                               # the clipped command boost, beside its own ACT (TE) and stock row
                                               ("tc_boost", ("sril_act", "stride3", "stock"), "tc_boost"),
                                               ("tc_boost", ("sril_act", "stride3 recorded", BOOSTED), "tc_boost"),
                                               ("tc25_boost", ("sril_act", "stride2.5", "stock"), "tc25_boost"),
                                               ("tc25_boost", ("sril_act", "stride2.5 recorded", BOOSTED), "tc25_boost")]),
    "bimanual_extraction": ("fast_new", [("recorded_new", ("sril_act", "stride3", "stock")),
                                         ("recorded_new", ("sril_act", "stride3 recorded", "firm"))]),
    "bimanual_stack": ("budget30k+stack_seed2", [("recorded30k", ("sril_act", "stride3", "stock")),
                                                 ("recorded30k", ("sril_act", "stride3 recorded", "firm")),
                                                 ("recorded30k_stride25", ("sril_act", "stride2.5", "stock"))]),
    "bimanual_insertion": ("budget10k", [("recorded10k", ("sril_act", "stride3", "stock")),
                                         ("recorded10k", ("sril_act", "stride3 recorded", "high")),
                                         ("recorded10k_stride2", ("sril_act", "stride2", "stock")),
                                         ("ins_boost", ("sril_act", "stride3", "stock"), "ins_boost"),
                                         ("ins_boost", ("sril_act", "stride3 recorded", BOOSTED), "ins_boost")]),
    # budget30k's ACT (TE) and recorded30k's demos come from the MuJoCo 4.1.0 install; the rows trained on demos
    # recorded afresh on 4.2.0 meet ACT (TE) trained again on those (budget30k_tr_rerun)
    "transfer_restore": ("budget30k", [("recorded30k", ("sril_act", "stride3", "stock")),
                                       ("recorded30k", ("sril_act", "stride3 recorded", "firm")),
                                       ("recorded30k_stride25", ("sril_act", "stride2.5", "stock"), "budget30k_tr_rerun"),
                                       ("recorded30k_tr_stiff", ("sril_act", "stride3 recorded", "high"),
                                        "budget30k_tr_rerun"),
                                       ("tr_stride_stiff", ("sril_act", "stride4 recorded", "firm"),
                                        "budget30k_tr_rerun")]),
    "bimanual_restore": ("budget30k", [("recorded30k", ("sril_act", "stride3", "stock")),
                                       ("recorded30k", ("sril_act", "stride3 recorded", "firm"))]),
}


#: config fields two pooled runs may differ in: where and how they ran, the rows each adds (its seeds and variants
#: among them), its name, and whether its accelerated demos were re-simulated (each row records what it was trained
#: on, and a row of two runs must be trained on the same)
POOL_FREE_FIELDS = EXECUTION_FIELDS + ROW_FIELDS + ("name", "variants", "resimulate")


def pool_summaries(parts: dict[str, dict]) -> dict:
    """One summary of bench runs (name -> summary.json) that differ only in :data:`POOL_FREE_FIELDS`: their rows
    together, the first's config with every training seed; ``ValueError`` names a setting that differs or a row
    that two of them hold.

    Examples:
        >>> def bench(seeds, steps=30000):
        ...     return {"config": {"steps": steps, "train_seeds": seeds},
        ...             "rows": [{"task": "t", "variant": "v", "train_seed": s} for s in seeds]}
        >>> a, b = bench([0, 1]), bench([2])
        >>> pooled = pool_summaries({"a": a, "b": b})
        >>> pooled["config"]["train_seeds"], [r["train_seed"] for r in pooled["rows"]]
        ([0, 1, 2], [0, 1, 2])
        >>> pool_summaries({"a": a, "c": bench([2], steps=10000)})
        Traceback (most recent call last):
        ...
        ValueError: a and c differ in steps (30000 vs 10000): they are not one protocol to pool
    """
    first, base = next(iter(parts.items()))
    rows, seen, trained = [], {}, {}
    for name, summary in parts.items():
        for k in sorted(set(base["config"]) | set(summary["config"])):
            if k not in POOL_FREE_FIELDS and base["config"].get(k) != summary["config"].get(k):
                raise ValueError(f"{first} and {name} differ in {k} ({base['config'].get(k)!r} vs "
                                 f"{summary['config'].get(k)!r}): they are not one protocol to pool")
        for r in summary["rows"]:
            r = with_train_data(r, bool(summary["config"].get("resimulate")))
            key = (r["task"], r["variant"], r.get("downsample"), r.get("gains"), r.get("train_seed"))
            if key in seen:
                raise ValueError(f"{seen[key]} and {name} both hold {key}: a pool takes each seed from one run")
            seen[key] = name
            data = (r["train_data"], r["train_gains"])
            other = trained.setdefault((r["task"], *row_key(r)), (name, data))
            if other[1] != data:
                raise ValueError(f"{other[0]}'s and {name}'s {row_key(r)} rows of {r['task']} were trained on "
                                 f"{other[1][0]} ({other[1][1]}) and {data[0]} ({data[1]}) demos: not one row to pool")
            rows.append(r)
    configs = [summary["config"] for summary in parts.values()]
    seeds = sorted({s for config in configs for s in config.get("train_seeds", [])})
    added = {k: list(dict.fromkeys(v for config in configs for v in config.get(k) or [])) for k in
             ROW_FIELDS + ("variants",) if any(k in config for config in configs)}  # every row-adding value
    resimulate = {bool(config.get("resimulate")) for config in configs}
    return {"config": {**base["config"], **added, "train_seeds": seeds,
                       "resimulate": resimulate.pop() if len(resimulate) == 1 else None},  # else: per row
            "rows": rows, "pooled_from": list(parts)}


def load_summaries(results: Path, folders) -> dict[str, dict]:
    """folder -> summary.json for the ``folders`` under ``results`` that exist; ``A+B`` is :func:`pool_summaries`
    of ``A`` and ``B`` when both exist."""
    out = {}
    for folder in dict.fromkeys(folders):
        paths = [results / part / "summary.json" for part in folder.split("+")]
        if all(p.is_file() for p in paths):
            parts = {p.parent.name: json.loads(p.read_text()) for p in paths}
            out[folder] = pool_summaries(parts) if len(parts) > 1 else parts[folder]
    return out


def glance_rows(summaries: dict[str, dict], sources: dict = SOURCES) -> list[dict]:
    """One row per task of ``sources`` whose results folder is in ``summaries`` (folder -> summary.json)."""
    out = []
    for task, _, name, _ in PAPER_TASKS:
        if task not in sources or sources[task][0] not in summaries:
            continue
        folder, fast_key = sources[task]
        summary = summaries[folder]
        if not any(r["task"] == task for r in summary["rows"]):
            continue  # named in glance_table's footer
        act, fast = (pooled_cells(summary["rows"], task, key) for key in (ACT_TE, fast_key))
        if act is None or fast is None:
            raise ValueError(f"{folder}/summary.json has no {'ACT (TE)' if act is None else fast_key} row of {task}")
        success = act["columns"][-1]
        paper = PAPER_TABLE_I[task]["act_te"][1]
        ratio = fast["robot_time_s"] / act["robot_time_s"]
        out.append({
            "task": task, "name": name, "source": folder, "steps": summary["config"]["steps"],
            "fast": fast_key, "seeds": min(act["seeds"], fast["seeds"]), "episodes": act["episodes"],
            "act": act["rates"][success], "act_ci": act["ci95"][success], "paper": paper,
            "fast_success": fast["rates"][success], "fast_ci": fast["ci95"][success],
            "act_time": act["robot_time_s"], "fast_time": fast["robot_time_s"], "ratio": ratio,
            "baseline_met": act["rates"][success] >= paper - PAPER_GAP - 1e-9,
            "fast_met": fast["rates"][success] >= act["rates"][success] - SUCCESS_GAP - 1e-9
            and ratio <= TIME_RATIO + 1e-9,
        })
    return out


def recorded_rows(summaries: dict[str, dict], sources: dict = RECORDED_SOURCES) -> list[dict]:
    """One row per recorded-data row of ``sources`` found in ``summaries``, against its task's ACT (TE, stock).

    An entry ``(folder, key)`` is set against the task's ACT (TE) folder, ``(folder, key, act_folder)`` against
    ``act_folder``'s (a row whose demos were recorded on another install than that ACT (TE)'s). ACT (TE) is pooled
    over the training seeds of the recorded row it is set against, so a row with a third seed meets ACT (TE)'s
    three seeds and a two-seed row the same two. Raises ``ValueError`` when a recorded row's folder holds the task
    but not that row, when ACT (TE)'s folder lacks ACT (TE) or one of the row's seeds, or when the two were
    trained for different numbers of steps.
    """
    out = []
    for task, _, name, _ in PAPER_TASKS:
        if task not in sources:
            continue
        task_act, entries = sources[task]
        for folder, key, *own_act in entries:
            act_folder = own_act[0] if own_act else task_act
            summary = summaries.get(folder)
            if act_folder not in summaries or summary is None or not any(r["task"] == task for r in summary["rows"]):
                continue  # named in recorded_table's footer
            act_rows = [r for r in summaries[act_folder]["rows"] if r["task"] == task]
            if pooled_cells(act_rows, task, ACT_TE) is None:
                raise ValueError(f"{act_folder}/summary.json has no ACT (TE) row of {task}")
            fast = pooled_cells(summary["rows"], task, key)
            if fast is None:
                raise ValueError(f"{folder}/summary.json has no {key} row of {task}")
            seeds = {r.get("train_seed") for r in summary["rows"] if r["task"] == task and row_key(r) == key}
            act = pooled_cells([r for r in act_rows if r.get("train_seed") in seeds], task, ACT_TE)
            if act is None or act["seeds"] < len(seeds):
                raise ValueError(f"{task}: {folder}'s {key[1]} row has training seeds {sorted(seeds)} and "
                                 f"{act_folder}'s ACT (TE) not all of them; a ratio needs the same seeds")
            success = act["columns"][-1]
            steps = summary["config"]["steps"], summaries[act_folder]["config"]["steps"]
            if steps[0] != steps[1]:
                raise ValueError(f"{task}: {folder} trained {steps[0]} steps and {act_folder} {steps[1]} steps; "
                                 "a ratio needs one budget")
            bar = STOCK_RATIO if on_stock_servos(key[2]) else TIME_RATIO
            ratio = fast["robot_time_s"] / act["robot_time_s"]
            out.append({
                "task": task, "name": name, "steps": steps[0], "act_source": act_folder, "source": folder,
                "fast": key, "bar": bar, "episodes": fast["episodes"], "seeds": fast["seeds"],
                "act": act["rates"][success], "act_ci": act["ci95"][success],
                "fast_success": fast["rates"][success], "fast_ci": fast["ci95"][success],
                "act_time": act["robot_time_s"], "fast_time": fast["robot_time_s"], "ratio": ratio,
                "fast_met": fast["rates"][success] >= act["rates"][success] - SUCCESS_GAP - 1e-9
                and ratio <= bar + 1e-9,
            })
    return out


def recorded_table(rows: list[dict], sources: dict = RECORDED_SOURCES) -> str:
    """The markdown table of :func:`recorded_rows`, with the per-servo task counts of issue 27's targets."""
    lines = ["| task | training steps | ACT (TE, stock) | 95% CI | recorded row | servos | success | 95% CI "
             "| robot time (row / ACT (TE)) | ratio | bar | met | results |",
             "|---|---:|---:|---:|---|---|---:|---:|---:|---:|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['steps']} | {_pct(r['act'])} | {_interval(r['act_ci'])} | "
            f"{_method(r['fast'])} recorded | {r['fast'][2]} | {_pct(r['fast_success'])} | "
            f"{_interval(r['fast_ci'])} | {r['fast_time']:.2f} s / {r['act_time']:.2f} s | "
            f"{r['ratio']:.2f}x | >= ACT - 3 at <= {r['bar']:.2f}x | {'yes' if r['fast_met'] else 'no'} | "
            f"`{r['source']}` / `{r['act_source']}` ({r['seeds']} x {r['episodes'] // max(r['seeds'], 1)} episodes) |")
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    lines.append("")
    for servos, label in ((True, "stock servos (<= 0.5x)"), (False, "stiffer servos (<= 0.35x)")):
        mine = [r for r in rows if on_stock_servos(r["fast"][2]) == servos]
        stride3 = {r["task"] for r in mine if r["fast_met"] and _method(r["fast"]) == "stride3"}
        anyrow = {r["task"] for r in mine if r["fast_met"]}
        lines.append(f"On the {label}: met on {len(stride3)} of {len(tasks)} tasks by the stride3 row, on "
                     f"{len(anyrow)} by any recorded row listed.")
    lines.append("Success is the second stage's, pooled over the training seeds; robot time is the mean over "
                 "successful episodes; ACT (TE) and the recorded rows share demos, evaluation seeds and budget.")
    missing = [f"{task} (`{entry[0]}`)" for task, (_, entries) in sources.items() for entry in entries
               if not any(r["task"] == task and r["source"] == entry[0] and r["fast"] == entry[1] for r in rows)]
    if missing:
        lines.append(f"Not in the results yet: {', '.join(dict.fromkeys(missing))}.")
    return "\n".join(lines) + "\n"


def on_stock_servos(gains: str) -> bool:
    """Whether a row's servos are the stock ones, its commands boosted in software or not (a boost changes
    the commands, not the servos: issue 27's stock-servo bar applies).

    Examples:
        >>> on_stock_servos("stock"), on_stock_servos("stock,boost=1,boost_clip=0.03,boost_gripper=1"), on_stock_servos("firm")
        (True, True, False)
    """
    return parse_gains(gains).servos.is_stock


def _method(key: tuple[str, str, str]) -> str:
    """The acceleration method of a row key (``"stride3 recorded"`` -> ``"stride3"``)."""
    return key[1].removesuffix(" recorded")


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _interval(ci: tuple[float, float]) -> str:
    return f"{_pct(ci[0])}-{_pct(ci[1])}"


def glance_table(rows: list[dict], sources: dict = SOURCES) -> str:
    """The markdown table of :func:`glance_rows`; the tasks of ``sources`` without rows are named under it."""
    lines = ["| task | training steps | ACT (TE) | 95% CI | paper's ACT | ACT within 10 points | fast row | 95% CI "
             "| robot time (fast / ACT (TE)) | ratio | fast row >= ACT - 3 at <= 0.35x | results |",
             "|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['steps']} | {_pct(r['act'])} | {_interval(r['act_ci'])} | "
            f"{_pct(r['paper'])} | {'yes' if r['baseline_met'] else 'no'} | {_pct(r['fast_success'])} | "
            f"{_interval(r['fast_ci'])} | {r['fast_time']:.2f} s / {r['act_time']:.2f} s | "
            f"{r['ratio']:.2f}x | {'yes' if r['fast_met'] else 'no'} | `{r['source']}` ({r['fast'][1]}, "
            f"{r['fast'][2]}; {r['seeds']} x {r['episodes'] // max(r['seeds'], 1)} episodes) |")
    met = sum(r["fast_met"] for r in rows)
    lines += ["", f"The fast row meets its bar on {met} of {len(rows)} tasks; ACT (TE) is within 10 points of the "
              f"paper's ACT (or above it) on {sum(r['baseline_met'] for r in rows)} of {len(rows)}. Success is the "
              "second stage's, pooled over the training seeds; robot time is the mean over successful episodes."]
    shown = {r["task"] for r in rows}
    missing = [f"{task} (`{folder}`)" for task, (folder, _) in sources.items() if task not in shown]
    if missing:
        lines.append(f"Not in the results yet: {', '.join(missing)}.")
    return "\n".join(lines) + "\n"


def glance_plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.2))
    x = range(len(rows))
    for offset, key, ci, label, colour in ((-0.2, "act", "act_ci", "ACT (TE), stock servos", "tab:gray"),
                                           (0.2, "fast_success", "fast_ci", "SRIL (ACT net), fast row", "tab:blue")):
        values = [100 * r[key] for r in rows]
        errors = [[max(0.0, 100 * (r[key] - r[ci][0])) for r in rows], [max(0.0, 100 * (r[ci][1] - r[key])) for r in rows]]
        left.bar([i + offset for i in x], values, 0.4, yerr=errors, capsize=3, label=label, color=colour)
    left.scatter(list(x), [100 * r["paper"] for r in rows], marker="_", s=600, color="black", zorder=3,
                 label="the paper's ACT")
    left.set_ylabel("success (%)")
    left.set_ylim(0, 125)
    left.set_yticks(range(0, 101, 20))
    right.bar([i - 0.2 for i in x], [r["act_time"] for r in rows], 0.4, color="tab:gray", label="ACT (TE)")
    right.bar([i + 0.2 for i in x], [r["fast_time"] for r in rows], 0.4, color="tab:blue", label="fast row")
    for i, r in enumerate(rows):
        right.annotate(f"{r['ratio']:.2f}x", (i + 0.2, r["fast_time"]), ha="center", va="bottom", fontsize=8)
    right.set_ylabel("robot time to success (s)")
    right.set_ylim(0, 1.25 * max(r["act_time"] for r in rows))
    for ax in (left, right):
        ax.set_xticks(list(x), [f"{r['name'].replace(' ', chr(10), 1)}\n({r['steps'] // 1000}k steps)" for r in rows],
                      fontsize=8)
        ax.legend(fontsize=8, ncol=3, loc="upper center")
    fig.suptitle("The six tasks at their chosen training budgets (reported seeds)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--out", type=Path, default=RESULTS / "budget_glance")
    parser.add_argument("--source", action="append", default=[], metavar="TASK=FOLDER",
                        help="take TASK's rows from another results folder (its fast row key unchanged)")
    parser.add_argument("--recorded", action="store_true",
                        help="issue 27's bars on the rows trained on recorded demos (to results/recorded_glance)")
    args = parser.parse_args(argv)
    if args.recorded:
        return _main_recorded(args)
    sources = dict(SOURCES)
    for item in args.source:
        task, _, folder = item.partition("=")
        if task not in sources or not folder:
            print(f"budget_glance: --source {item!r} must be TASK=FOLDER with TASK one of {', '.join(sources)}",
                  file=sys.stderr)
            return 2
        sources[task] = (folder, sources[task][1])
    try:
        summaries = load_summaries(args.results, (f for f, _ in sources.values()))
        rows = glance_rows(summaries, sources)
    except ValueError as err:
        print(f"budget_glance: {err}", file=sys.stderr)
        return 2
    if not rows:
        print(f"budget_glance: no task's rows under {args.results}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(glance_table(rows, sources))
    glance_plot(rows, args.out / "glance.png")
    print(glance_table(rows, sources))
    return 0


def _main_recorded(args) -> int:
    out = args.out if args.out != RESULTS / "budget_glance" else args.results / "recorded_glance"
    folders = sorted({f for act, entries in RECORDED_SOURCES.values()
                      for f in [act] + [e[0] for e in entries] + [e[2] for e in entries if len(e) > 2]})
    try:
        summaries = load_summaries(args.results, folders)
        rows = recorded_rows(summaries)
    except ValueError as err:
        print(f"budget_glance: {err}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(recorded_table(rows))
    print(recorded_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
