"""The paper's Table I, transcribed, and our Table I bench results laid out beside it.

:data:`PAPER_TABLE_I` is Table I ("Simulation Results") of *Subconscious Robotic Imitation Learning*
as printed: six tasks x five policies, each cell the two stage columns (fractions) and the cost time
(seconds, mean over successful trials of the time from the first inference to completion). The paper's
policies ran on an i9-13900 CPU + RTX 3080Ti with ResNet34 pixel inputs, so its cost times include
rendering and inference latency; ours are loop times (see :mod:`sril_trl.evaluation.metrics`).

:func:`paper_layout_table` lays out the rows of one or more ``sril bench`` summaries in the paper's
layout (three tasks per block, the paper's task order), every cell as ``ours (paper)``, with the
speed-up of each row against ACT (TE) in the same run (ours) and in the paper (paper);
:func:`interval_table` lists each cell's 95% Wilson interval; :func:`mean_speedup` is the mean
over tasks of the per-task speed-up (the paper's headline).

Examples:
    >>> from sril_trl.evaluation.table1 import PAPER_TABLE_I, paper_cells, mean_speedup
    >>> len(paper_cells())
    30
    >>> PAPER_TABLE_I["transfer_cube"]["sril"]
    (0.9434, 0.9434, 4.51)
    >>> ratios = {t: PAPER_TABLE_I[t]["act_te"][2] / PAPER_TABLE_I[t]["sril"][2] for t in PAPER_TABLE_I}
    >>> round(mean_speedup(ratios), 2)
    2.49
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Sequence

from sril_trl.data.demos import atomic_write_json
from sril_trl.evaluation.rows import ROW_NAMES, row_key, row_name
from sril_trl.evaluation.metrics import wilson_interval

__all__ = ["PAPER_TASKS", "PAPER_VARIANTS", "PAPER_TABLE_I", "paper_cells", "merge_rows", "pooled_cells",
           "paper_layout_table", "interval_table", "mean_speedup", "write_table1"]

#: the paper's task order: (task, paper task number, paper name, its two stage columns)
PAPER_TASKS = (
    ("transfer_cube", 1, "Cube Transfer", ("Lift", "Transfer")),
    ("bimanual_extraction", 2, "Bimanual Extraction", ("Grasp", "Extract")),
    ("bimanual_stack", 3, "Bimanual Stack", ("Pick", "Stack")),
    ("bimanual_insertion", 4, "Bimanual Insertion", ("Lift", "Insert")),
    ("transfer_restore", 5, "Transfer and Restore", ("Transfer", "Restore")),
    ("bimanual_restore", 6, "Bimanual Restore", ("Restore", "Homing")),
)
#: the paper's rows, as bench variants (Diffusion Policy executes open-loop chunks)
PAPER_VARIANTS = ("diffusion", "act_chunk", "act_te", "sril_no_sil", "sril")

#: task -> variant -> (first stage column, second stage column, cost time s), as printed in the paper
PAPER_TABLE_I: dict[str, dict[str, tuple[float, float, float]]] = {
    "transfer_cube": {
        "diffusion": (0.2525, 0.1020, 20.15), "act_chunk": (0.9434, 0.9259, 9.99),
        "act_te": (0.9434, 0.9433, 12.46), "sril_no_sil": (0.9615, 0.9615, 8.77), "sril": (0.9434, 0.9434, 4.51),
    },
    "bimanual_extraction": {
        "diffusion": (0.4166, 0.4545, 24.76), "act_chunk": (0.9804, 0.8929, 10.88),
        "act_te": (0.9804, 0.9433, 14.85), "sril_no_sil": (0.9804, 0.9804, 10.79), "sril": (0.9804, 0.9804, 4.76),
    },
    "bimanual_stack": {
        "diffusion": (0.2381, 0.1369, 39.24), "act_chunk": (0.9434, 0.9091, 24.55),
        "act_te": (0.9259, 0.9259, 33.20), "sril_no_sil": (0.9259, 0.9259, 24.84), "sril": (0.9434, 0.9434, 12.26),
    },
    "bimanual_insertion": {
        "diffusion": (0.1563, 0.0241, 23.78), "act_chunk": (0.8636, 0.4545, 15.82),
        "act_te": (0.8977, 0.2841, 20.57), "sril_no_sil": (0.9213, 0.5618, 13.44), "sril": (0.9221, 0.6494, 9.33),
    },
    "transfer_restore": {
        "diffusion": (0.2325, 0.0398, 29.76), "act_chunk": (0.4242, 0.3788, 24.29),
        "act_te": (0.5376, 0.5376, 31.70), "sril_no_sil": (0.5464, 0.5464, 26.18), "sril": (0.5521, 0.5208, 14.47),
    },
    "bimanual_restore": {
        "diffusion": (0.0476, 0.0000, 26.42), "act_chunk": (0.4824, 0.4385, 20.47),
        "act_te": (0.5957, 0.5319, 23.96), "sril_no_sil": (0.5714, 0.5556, 23.43), "sril": (0.5755, 0.5376, 12.11),
    },
}


def paper_cells() -> list[tuple[str, str, tuple[float, float, float]]]:
    """The transcription as (task, variant, cell) in the paper's order: 6 tasks x 5 policies."""
    return [(task, v, PAPER_TABLE_I[task][v]) for task, *_ in PAPER_TASKS for v in PAPER_VARIANTS]


def merge_rows(summaries: Iterable[dict]) -> list[dict]:
    """All rows of several bench summaries, each with ``source`` (the index of its summary: speed-ups are
    taken against the ACT (TE) row of the same run) and ``shown``: of the rows that share (task, variant,
    acceleration, servos, training seed) the first summary's is shown, the others only serve as their own
    run's reference."""
    seen: set[tuple] = set()
    rows = []
    for source, summary in enumerate(summaries):
        for row in summary["rows"]:
            key = (row["task"], *row_key(row), row["train_seed"])
            rows.append({**row, "source": source, "shown": key not in seen})
            seen.add(key)
    return rows


def pooled_cells(rows: Sequence[dict], task: str, key: tuple[str, str, str]) -> dict | None:
    """One table cell from the rows of (task, key) pooled over training seeds: the stage-column and
    success counts (with 95% Wilson intervals), the mean loop and robot times over seeds."""
    picked = [r for r in rows if r["task"] == task and row_key(r) == key and r.get("shown", True)]
    if not picked:
        return None
    n = sum(r["episodes"] for r in picked)
    columns = list(picked[0]["stage_rates"])
    counts = {c: round(sum(r["stage_rates"][c] * r["episodes"] for r in picked)) for c in columns}

    def mean(field):
        values = [r[field] for r in picked if r.get(field) is not None and r[field] == r[field]]
        return sum(values) / len(values) if values else None

    return {
        "episodes": n, "seeds": len(picked), "columns": columns,
        "rates": {c: counts[c] / n for c in columns},
        "ci95": {c: wilson_interval(counts[c], n) for c in columns},
        "loop_time_s": mean("loop_time_s"), "robot_time_s": mean("robot_time_s"),
        "policy_calls_mean": mean("policy_calls_mean"),
    }


def mean_speedup(ratios: dict) -> float | None:
    """The arithmetic mean of per-task speed-ups (the paper's headline figure), ignoring missing tasks."""
    values = [r for r in ratios.values() if r is not None]
    return sum(values) / len(values) if values else None


def _speedup(rows: Sequence[dict], task: str, key: tuple[str, str, str], cell: dict | None) -> float | None:
    """ACT (TE)'s loop time over the row's, ACT (TE) from the same summary as the row."""
    if not cell or not cell["loop_time_s"]:
        return None
    source = next(r.get("source") for r in rows if r["task"] == task and row_key(r) == key and r.get("shown", True))
    same_run = [{**r, "shown": True} for r in rows if r.get("source") == source]
    ref = pooled_cells(same_run, task, ("act_te", "none", "stock"))
    return ref["loop_time_s"] / cell["loop_time_s"] if ref and ref["loop_time_s"] else None


def _row_keys(extra: Sequence[tuple[str, str, str]]) -> list[tuple[str, str, str]]:
    """The paper's five rows as bench row keys (SRIL on SPAM, stock servos), then ``extra``."""
    return [(v, "spam" if v.startswith("sril") else "none", "stock") for v in PAPER_VARIANTS] + list(extra)


def _row_names(keys, extra) -> dict:
    """The paper's row names for its rows, the bench's (with acceleration and servos) for the others."""
    return {k: ROW_NAMES[k[0]] if _faithful(k) else row_name(k, list(extra)) for k in keys}


def _faithful(key: tuple[str, str, str]) -> bool:
    variant, downsample, gains = key
    return variant in PAPER_VARIANTS and gains == "stock" and downsample in ("none", "spam")


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _secs(x) -> str:
    return "-" if x is None else f"{x:.2f}s"


def paper_layout_table(rows: Sequence[dict], extra: Sequence[tuple[str, str, str]] = ()) -> str:
    """Markdown: the paper's Table I layout, each cell ``ours (paper)``, tasks in the paper's order
    (three per block), the paper's five rows, then the ``extra`` row keys (e.g. a fast-execution SRIL,
    paper cell ``-``). Cost time is our loop time; the speed-up is against ACT (TE) of the same run
    (ours) and of the paper (paper). Tasks without any of our rows are left out; a missing cell is
    ``-``. Ends with the mean speed-up of SRIL over the tasks that have both rows."""
    tasks = [t for t in PAPER_TASKS if any(r["task"] == t[0] for r in rows)]
    keys = _row_keys(extra)
    names = _row_names(keys, extra)
    lines: list[str] = []
    ours_speedup: dict[tuple, dict] = {k: {} for k in keys}
    paper_speedup: dict[str, float] = {}
    for start in range(0, len(tasks), 3):
        block = tasks[start:start + 3]
        head = ["Policy"]
        for task, number, title, (a, b) in block:
            head += [f"{number}: {title} {a}", b, "Cost time", "speed-up"]
        lines += ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
        for key in keys:
            cells = [names[key]]
            for task, *_ in block:
                ours = pooled_cells(rows, task, key)
                paper = PAPER_TABLE_I[task].get(key[0]) if _faithful(key) else None
                ratio = _speedup(rows, task, key, ours)
                paper_ratio = PAPER_TABLE_I[task]["act_te"][2] / paper[2] if paper else None
                ours_speedup[key][task] = ratio
                if key == ("sril", "spam", "stock"):
                    paper_speedup[task] = paper_ratio
                for i in range(2):
                    mine = _pct(ours["rates"][ours["columns"][i]]) if ours else "-"
                    cells.append(f"{mine} ({_pct(paper[i])})" if paper else mine)
                mine = _secs(ours["loop_time_s"]) if ours else "-"
                cells.append(f"{mine} ({_secs(paper[2])})" if paper else mine)
                mine = f"{ratio:.2f}x" if ratio else "-"
                cells.append(f"{mine} ({paper_ratio:.2f}x)" if paper_ratio else mine)
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    for key in [("sril", "spam", "stock"), *extra]:
        measured = {t: r for t, r in ours_speedup[key].items() if r is not None}
        if measured:
            paper_mean = mean_speedup({t: paper_speedup.get(t) for t in measured})
            lines.append(f"Mean speed-up vs ACT of {names[key]} over {len(measured)} task(s): "
                         f"{mean_speedup(measured):.2f}x (paper's SRIL, same tasks: {paper_mean:.2f}x).")
    return "\n".join(lines)


def interval_table(rows: Sequence[dict], extra: Sequence[tuple[str, str, str]] = ()) -> str:
    """Markdown: one line per (task, row) with both stage columns' 95% Wilson intervals, episodes and
    training seeds, in the paper's order."""
    keys = _row_keys(extra)
    names = _row_names(keys, extra)
    lines = ["| task | policy | first column | 95% CI | second column | 95% CI | episodes | seeds |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for task, *_ in PAPER_TASKS:
        for key in keys:
            cell = pooled_cells(rows, task, key)
            if cell is None:
                continue
            a, b = cell["columns"]
            ci = {c: "-".join(f"{100 * x:.0f}%" for x in cell["ci95"][c]) for c in (a, b)}
            lines.append(f"| {task} | {names[key]} | "
                         f"{a} {_pct(cell['rates'][a])} | {ci[a]} | {b} {_pct(cell['rates'][b])} | {ci[b]} | "
                         f"{cell['episodes']} | {cell['seeds']} |")
    return "\n".join(lines)


def write_table1(summaries: Sequence[str], out, extra: Sequence[tuple[str, str, str]] = ()) -> str:
    """Merge the bench summaries at ``summaries`` (paths, first wins), write ``out/table.md`` (the paper
    layout, then the 95% intervals) and ``out/summary.json`` (the merged rows and their sources); returns
    the paper-layout table."""
    loaded = []
    for path in summaries:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no bench summary at {path}")
        loaded.append(json.loads(path.read_text()))
    rows = merge_rows(loaded)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = paper_layout_table(rows, extra)
    sources = "\n".join(f"{i}. `{p}`: `{s.get('command', '')}`" for i, (p, s) in enumerate(zip(summaries, loaded)))
    (out / "table.md").write_text(
        f"Each cell: ours (paper). Sources (a row is taken from the first that has it; speed-ups against the "
        f"ACT (TE) row of the row's own source):\n\n{sources}\n\n{table}\n\n95% Wilson intervals:\n\n"
        f"{interval_table(rows, extra)}\n")
    atomic_write_json({"sources": [str(p) for p in summaries], "rows": rows}, out / "summary.json")
    return table
