"""Success under shorter episode limits, read from evaluations made under a longer one (issue 29.0).

An evaluation ends an episode at its first success or at its step limit, and an episode's steps do not
depend on the limit (the env, the policy and the seed decide them). So an episode run under a limit L that
succeeded at step s <= l would have succeeded under any limit l < L too, and one that did not succeed by
step l would have failed: the rows of every shorter limit are exact functions of the long evaluation's
episodes. This prints them side by side, per evaluation file and pooled, with 95% (Wilson) intervals.

    python benchmarks/limit_rows.py benchmarks/results/insertion_limit/evals/bimanual_insertion/act_te_s*.json \\
        --limits 400,650
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def success_at(episodes: list[dict], limit: int) -> tuple[int, int]:
    """(successes within ``limit`` steps, episodes)."""
    return sum(bool(e["success"]) and e["control_steps"] <= limit for e in episodes), len(episodes)


def rows(reports: dict[str, dict], limits: list[int]) -> list[dict]:
    """One row per limit: successes per report and pooled; a limit above a report's own is refused."""
    from sril_trl.evaluation.metrics import wilson_interval

    out = []
    for limit in limits:
        for name, report in reports.items():
            own = report.get("max_steps")
            if own is not None and limit > own:
                raise ValueError(f"{name} ran under a limit of {own} steps; it cannot give the row of {limit}")
        counts = {name: success_at(r["episodes"], limit) for name, r in reports.items()}
        wins, n = sum(c[0] for c in counts.values()), sum(c[1] for c in counts.values())
        steps = [e["control_steps"] for r in reports.values() for e in r["episodes"]
                 if e["success"] and e["control_steps"] <= limit]
        out.append({"limit": limit, "successes": wins, "episodes": n, "success_rate": wins / n,
                    "success_ci95": list(wilson_interval(wins, n)),
                    "steps_mean": sum(steps) / len(steps) if steps else None,
                    "per_report": {name: c[0] / c[1] for name, c in counts.items()}})
    return out


def markdown(table: list[dict]) -> str:
    names = list(table[0]["per_report"])
    lines = ["| limit (steps) | success | 95% CI | per evaluation | steps (successes) |", "|---:|---:|---:|---:|---:|"]
    for r in table:
        lo, hi = r["success_ci95"]
        per = "/".join(f"{100 * r['per_report'][n]:.0f}" for n in names)
        steps = "-" if r["steps_mean"] is None else f"{r['steps_mean']:.0f}"
        lines.append(f"| {r['limit']} | {r['success_rate']:.0%} | {lo:.0%}-{hi:.0%} | {per} | {steps} |")
    return "\n".join(lines) + f"\n\n(per evaluation: {', '.join(names)})\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("evals", nargs="+", type=Path, help="evaluation JSONs (sril bench / sril eval reports)")
    p.add_argument("--limits", required=True, help="comma-separated step limits, each at most the evaluations' own")
    args = p.parse_args(argv)
    reports = {path.stem: json.loads(path.read_text()) for path in args.evals}
    try:
        table = rows(reports, sorted(int(v) for v in args.limits.split(",")))
    except ValueError as err:
        sys.stderr.write(f"limit_rows: {err}\n")
        return 2
    sys.stdout.write(markdown(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
