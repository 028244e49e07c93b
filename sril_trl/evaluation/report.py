"""The reports of the bench and the latency sweep: their tables and plots (the paper's layout: :mod:`table1`).

:func:`bench_table` is the bench's ``table.md`` (Table I layout: two stage columns and the cost time per task,
with the speed columns, means over training seeds), :func:`bench_plot` its ``speed.png``;
:func:`latency_table` and :func:`latency_plot` are the latency sweep's (success, stages and costs against the
inference delay, :func:`mean_rows` over training seeds). They read summaries only
(:func:`~sril_trl.evaluation.store.run_summary`); the pipelines write them with
:func:`~sril_trl.evaluation.store.write_summary`.

Examples:
    >>> from sril_trl.evaluation.report import bench_table
    >>> row = {"task": "transfer_cube", "variant": "act_te", "train_seed": 0, "downsample": "none",
    ...        "gains": "stock", "success_rate": 0.5, "steps_mean": 400.0, "robot_time_s": 8.0, "loop_time_s": 9.0,
    ...        "wall_s": 3.0, "policy_calls_mean": 400.0, "rendered_frames_mean": 0.0, "episodes": 2,
    ...        "stage_rates": {"Lift": 1.0, "Transfer": 0.5}}
    >>> print(bench_table({"rows": [row]}).splitlines()[4])
    | ACT | 100.0% | 50.0% | 9.00s | 400 | 8.00s | 400 | 3.00 | 1.00x / 1.00x | - |
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from sril_trl.evaluation.rows import ROW_NAMES, row_key, row_name
from sril_trl.transforms.latency import MEASURED

__all__ = ["bench_table", "bench_plot", "mean_rows", "latency_table", "latency_plot", "MEAN_FIELDS"]

#: the latency-sweep summary fields averaged over training seeds in its table
MEAN_FIELDS = ("success_rate", "steps_mean", "robot_time_s", "loop_time_s", "policy_calls_mean", "held_steps_mean",
               "delay_mean")


# ------------------------------------------------------------------------------------------------ bench
def _mean_over_seeds(rows: list[dict], task: str, key: tuple[str, str, str]) -> dict | None:
    picked = [r for r in rows if r["task"] == task and row_key(r) == key]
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


def num(x, fmt: str = "{:.2f}") -> str:
    """``x`` formatted with ``fmt``, ``-`` when undefined (None or NaN)."""
    return fmt.format(x) if _defined(x) else "-"


def bench_table(summary: dict) -> str:
    """Table I layout (two stage columns + cost time per task) and the speed columns, means over seeds.

    Speed-ups are against ACT (TE) on the stock servos (the reference) and, where the row runs on other
    servos, against ACT (TE) on the same servos (so that the controller alone is not credited)."""
    rows = summary["rows"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    keys = list(dict.fromkeys(row_key(r) for r in rows))
    lines = []
    for task in tasks:
        cols = list(next(r for r in rows if r["task"] == task)["stage_rates"])
        ref = _mean_over_seeds(rows, task, ("act_te", "none", "stock"))
        lines += [
            f"### {task}",
            "",
            f"| Policy | {cols[0]} | {cols[1]} | Cost time (loop) | steps | robot time | policy calls "
            f"| wall s | speed-up vs ACT (loop / robot time) | vs ACT on the same servos (robot time) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for key in keys:
            m = _mean_over_seeds(rows, task, key)
            if m is None:
                continue
            same = _mean_over_seeds(rows, task, ("act_te", "none", key[2]))
            lines.append(
                f"| {row_name(key, keys)} | {_pct(m['stage_rates'][cols[0]])} | "
                f"{_pct(m['stage_rates'][cols[1]])} | {num(m['loop_time_s'])}s | {num(m['steps_mean'], '{:.0f}')} | "
                f"{num(m['robot_time_s'])}s | {num(m['policy_calls_mean'], '{:.0f}')} | {num(m['wall_s'])} | "
                f"{_ratio(ref, m, 'loop_time_s')} / {_ratio(ref, m, 'robot_time_s')} | "
                f"{_ratio(same, m, 'robot_time_s') if key[2] != 'stock' else '-'} |"
            )
        n = _mean_over_seeds(rows, task, keys[0]) or {"episodes": 0, "seeds": 0}
        lines += ["", f"({n['episodes']} episodes per row over {n['seeds']} training seed(s); times are "
                      f"means over successful episodes.)", ""]
    return "\n".join(lines)


def _ratio(ref: dict | None, m: dict, field: str) -> str:
    if ref is None or not (_defined(ref[field]) and _defined(m[field])):
        return "-"
    return f"{ref[field] / m[field]:.2f}x"


def bench_plot(summary: dict, path: Path) -> None:
    """The bench's ``speed.png``: success rate and loop time to success per task, one bar per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    keys = list(dict.fromkeys(row_key(r) for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5 + 0.25 * max(0, len(keys) - 6)))
    width = 0.8 / max(len(keys), 1)
    for j, key in enumerate(keys):
        ms = [_mean_over_seeds(rows, t, key) or {} for t in tasks]
        xs = [i + j * width for i in range(len(tasks))]
        axes[0].bar(xs, [m.get("success_rate") or 0 for m in ms], width, label=row_name(key, keys))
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


# ---------------------------------------------------------------------------------------------- latency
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


def latency_table(summary: dict) -> str:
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


def latency_plot(summary: dict, path: Path) -> Path:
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
