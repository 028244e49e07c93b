"""The README's fast-execution tables from ``sril bench`` summaries: per task, every row with what its
checkpoint was trained on, its stage columns pooled over training seeds, the success's 95% Wilson interval,
the per-seed success, steps, robot time against ACT (TE) on the stock servos (over the row's own training
seeds), policy calls and the ``sril``-mode rows' COT per seed. Several summaries are laid side by side (their
rows in the order given; a row key that two summaries share is taken from the first).

    python benchmarks/fast_table.py benchmarks/results/fast_actnet/summary.json
    python benchmarks/fast_table.py benchmarks/results/fast_actnet/summary.json benchmarks/results/recorded/summary.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from sril_trl.evaluation.rows import row_key, row_name, with_train_data
from sril_trl.evaluation.table1 import pooled_cells

ACT_TE = ("act_te", "none", "stock")


def _mean(values):
    values = [v for v in values if v is not None and v == v]
    return sum(values) / len(values) if values else None


def trained_on(row: dict) -> str:
    """What a row's checkpoint was trained on, e.g. "stride3 recorded (stock)", "stride3 re-simulated (high)"."""
    if row.get("downsample", "none") == "none":
        return f"raw demos ({row.get('train_gains', 'stock')})"
    data = {"recorded": "recorded", "resimulated": "re-simulated"}[row["train_data"]]
    return f"{row['downsample']} {data} ({row['train_gains']})"


def load_rows(paths) -> list[dict]:
    """The rows of the summaries at ``paths``; rows of summaries older than the ``train_data`` fields get them
    from their bench's config (re-simulated demos are trained on the servos they run on)."""
    rows, seen = [], set()
    for path in paths:
        summary = json.loads(Path(path).read_text())
        resimulated = bool(summary.get("config", {}).get("resimulate"))
        for row in summary["rows"]:
            row = with_train_data(row, resimulated)
            key = (row["task"], *row_key(row), row["train_seed"])
            if key not in seen:
                seen.add(key)
                rows.append(row)
    return rows


def act_time(act_rows: list[dict], seeds: set) -> float | None:
    """ACT (TE, stock)'s robot time over the training ``seeds`` of the row it is set against (None when
    ``act_rows`` lack one of them): a row of two seeds meets ACT (TE)'s same two when a third was added later.

    Examples:
        >>> act = [{"task": "t", "variant": "act_te", "train_seed": s, "episodes": 50, "robot_time_s": t,
        ...         "stage_rates": {"a": 1.0, "b": 1.0}} for s, t in ((0, 4.0), (1, 5.0), (2, 9.0))]
        >>> act_time(act, {0, 1}), act_time(act, {0, 1, 2}), act_time(act, {3})
        (4.5, 6.0, None)
    """
    picked = [r for r in act_rows if r["train_seed"] in seeds]
    if {r["train_seed"] for r in picked} != set(seeds):
        return None
    return (pooled_cells(picked, picked[0]["task"], ACT_TE) or {}).get("robot_time_s")


def task_table(rows: list[dict], task: str) -> str:
    rows = [r for r in rows if r["task"] == task]
    keys = list(dict.fromkeys(row_key(r) for r in rows))
    act = [r for r in rows if row_key(r) == ACT_TE]
    first, second = rows[0]["stage_rates"]
    lines = [f"**{task}**", "",
             f"| row | trained on | {first} | {second} (success) | 95% CI | per seed | steps | robot time "
             "| vs ACT (TE, stock) | policy calls | COT |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for key in keys:
        picked = sorted((r for r in rows if row_key(r) == key), key=lambda r: r["train_seed"])
        cell = pooled_cells(picked, task, key)
        low, high = cell["ci95"][second]
        robot, calls = cell["robot_time_s"], cell["policy_calls_mean"]
        ref = act_time(act, {r["train_seed"] for r in picked})
        steps = _mean([r["steps_mean"] for r in picked])
        per_seed = "/".join(f"{100 * r['success_rate']:.0f}" for r in picked)
        cot = "/".join(f"{r['offload']['cot']:g}" for r in picked) if picked[0]["offload"].get("mode") == "sril" else "-"
        lines.append(
            f"| {row_name(key, keys)} | {trained_on(picked[0])} | {100 * cell['rates'][first]:.0f}% | {100 * cell['rates'][second]:.0f}% | "
            f"{100 * low:.0f}-{100 * high:.0f}% | {per_seed} | "
            f"{'-' if steps is None else f'{steps:.0f}'} | {'-' if robot is None else f'{robot:.2f} s'} | "
            f"{'-' if robot is None or ref is None else f'{robot / ref:.2f}x'} | "
            f"{'-' if calls is None else f'{calls:.0f}'} | {cot} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("summary", type=Path, nargs="+")
    args = parser.parse_args()
    rows = load_rows(args.summary)
    print("\n\n".join(task_table(rows, t) for t in dict.fromkeys(r["task"] for r in rows)))


if __name__ == "__main__":
    main()
