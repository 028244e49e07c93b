"""What cognitive offloading costs in success, over every committed bench run: each SRIL row beside the same
checkpoint executed without offloading (W/O SIL: a policy call every step, the same ensemble), on the same
servos and the same reported evaluation episodes.

A calibrated COT is chosen on 20 validation episodes to lose at most 2 points against every-step inference, so
on the reported seeds a single pair moves by the noise of two 50-episode rates; this pools every pair so that
one row's loss can be read against the rest. Merged summaries (``sril table1`` and ``glance`` outputs, whose
rows carry a ``source``) are left out: their rows are copies of the benches'. Nothing is trained or evaluated;
writes ``table.md`` (its first paragraph also as ``pooled.md``) and ``differences.png`` to ``--out``.

    python benchmarks/offload_cost.py
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
#: (the row with offloading, the same checkpoint without it)
PAIRS = (("sril_act", "sril_act_no_sil"), ("sril", "sril_no_sil"))


def offload_pairs(summaries: dict[str, dict]) -> list[dict]:
    """Every (offloading, W/O SIL) pair of rows sharing bench, task, method, servos, training data and seed.

    Examples:
        >>> rows = [{"task": "t", "variant": v, "downsample": "stride3", "gains": "firm", "train_seed": 0,
        ...          "episodes": 50, "successes": s, "policy_calls_mean": c, "steps_mean": 100.0,
        ...          "offload": {"cot": 0.7}} for v, s, c in (("sril_act", 40, 20.0), ("sril_act_no_sil", 44, 100.0))]
        >>> [(p["with"], p["without"], p["difference"], p["calls_fraction"]) for p in
        ...  offload_pairs({"b": {"config": {"steps": 3000}, "rows": rows}})]
        [(40, 44, -0.08, 0.2)]
    """
    out = []
    for bench, summary in sorted(summaries.items()):
        if "config" not in summary or any("source" in r for r in summary["rows"]):
            continue

        def key(r):
            return (r["task"], r.get("downsample"), r.get("gains"), r.get("train_data"), r.get("train_gains"),
                    r.get("train_seed"))

        rows = {(r["variant"],) + key(r): r for r in summary["rows"] if "successes" in r}
        for (variant, *rest), r in rows.items():
            base = next((rows.get((b, *rest)) for v, b in PAIRS if v == variant), None)
            if base is None or base["episodes"] != r["episodes"]:
                continue
            n = r["episodes"]
            calls = r.get("policy_calls_mean")
            steps = r.get("steps_mean")
            out.append({
                "bench": bench, "steps": summary["config"].get("steps"), "task": r["task"], "variant": variant,
                "method": r.get("downsample"), "gains": r.get("gains"), "train_data": r.get("train_data"),
                "seed": r.get("train_seed"), "episodes": n, "cot": (r.get("offload") or {}).get("cot"),
                "with": r["successes"], "without": base["successes"],
                "difference": round((r["successes"] - base["successes"]) / n, 6),
                "calls_fraction": round(calls / steps, 6) if calls and steps else None,
            })
    return out


def pooled(pairs: list[dict]) -> dict:
    """The mean difference over pairs with a normal 95% interval, and how many pairs lost or gained > 5 points.

    Examples:
        >>> p = pooled([{"difference": d} for d in (-0.08, 0.0, 0.02, 0.1)])  # sd 0.074: 1.96 * 0.074 / 2 = 0.072
        >>> (p["n"], round(p["mean"], 3), p["lost"], p["gained"], [round(x, 3) for x in p["ci95"]])
        (4, 0.01, 1, 1, [-0.062, 0.082])
    """
    d = [p["difference"] for p in pairs]
    mean = statistics.fmean(d) if d else float("nan")
    half = 1.96 * statistics.stdev(d) / math.sqrt(len(d)) if len(d) > 1 else float("nan")
    return {"n": len(d), "mean": mean, "ci95": (mean - half, mean + half),
            "median": statistics.median(d) if d else float("nan"),
            "lost": sum(x < -0.05 - 1e-9 for x in d), "gained": sum(x > 0.05 + 1e-9 for x in d),
            "min": min(d, default=float("nan")), "max": max(d, default=float("nan"))}


def _pts(x: float) -> str:
    return f"{100 * x:+.0f}"


def offload_table(pairs: list[dict]) -> str:
    """The pooled figures, then one line per pair (largest loss first)."""
    p = pooled(pairs)
    lines = [f"{p['n']} pairs (the same checkpoint, servos and reported episodes with and without offloading): "
             f"mean difference {100 * p['mean']:+.1f} points (95% CI {100 * p['ci95'][0]:+.1f} to "
             f"{100 * p['ci95'][1]:+.1f}), median {_pts(p['median'])}, from {_pts(p['min'])} to {_pts(p['max'])}; "
             f"{p['lost']} pairs lost more than 5 points, {p['gained']} gained more than 5.", "",
             "| bench | training steps | task | row | method | servos | train data | seed | COT | calls / step "
             "| W/O SIL | with offloading | difference |",
             "|---|---:|---|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in sorted(pairs, key=lambda r: (r["difference"], r["bench"], r["task"], str(r["seed"]))):
        frac = "-" if r["calls_fraction"] is None else f"{r['calls_fraction']:.2f}"
        lines.append(f"| `{r['bench']}` | {r['steps']} | {r['task']} | {r['variant']} | {r['method']} | {r['gains']} "
                     f"| {r['train_data'] or '-'} | {r['seed']} | {r['cot']} | {frac} | {r['without']}/{r['episodes']} "
                     f"| {r['with']}/{r['episodes']} | {_pts(r['difference'])} |")
    return "\n".join(lines) + "\n"


def offload_plot(pairs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    points = [(r["calls_fraction"], 100 * r["difference"]) for r in pairs if r["calls_fraction"] is not None]
    ax.scatter([x for x, _ in points], [y for _, y in points], s=14, alpha=0.7)
    ax.axhline(0, color="black", lw=0.8)
    ax.axhline(100 * pooled(pairs)["mean"], color="tab:red", lw=1, ls="--", label="mean over pairs")
    ax.set_xlabel("policy calls per step with offloading")
    ax.set_ylabel("success with - without offloading (points)")
    ax.set_title("What offloading costs, same checkpoint and episodes (reported seeds)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--out", type=Path, default=RESULTS / "offload_cost")
    args = parser.parse_args(argv)
    summaries = {p.parent.name: json.loads(p.read_text()) for p in sorted(args.results.glob("*/summary.json"))}
    pairs = offload_pairs(summaries)
    if not pairs:
        print(f"offload_cost: no pair of rows with and without offloading under {args.results}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    table = offload_table(pairs)
    (args.out / "table.md").write_text(table)
    (args.out / "pooled.md").write_text(table.split("\n\n")[0] + "\n")
    offload_plot(pairs, args.out / "differences.png")
    print(table.split("\n\n")[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
