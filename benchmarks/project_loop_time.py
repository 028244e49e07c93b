"""Loop time of each Table I row if every policy call took a given latency (a projection).

From a bench ``summary.json`` (measured control steps and policy calls per successful episode), the
loop time of a 50 Hz robot that waits for inference is ``calls * max(DT, L) + (steps - calls) * DT``
for a per-call latency ``L``. Use it with latencies measured by ``benchmarks/policy_latency.py`` (e.g.
the paper-size pixel policy on this CPU) to see what offloading is worth when inference is slow; the
rows' measured loop times are in the bench's own table.

    python benchmarks/project_loop_time.py benchmarks/results/table1/summary.json --latency-ms 3,20,50,250
"""
from __future__ import annotations

import argparse
import json

from sril_trl.evaluation.rows import row_key, row_name

DT = 0.02


def project(steps: float, calls: float, latency_s: float) -> float:
    return calls * max(DT, latency_s) + (steps - calls) * DT


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("summary")
    parser.add_argument("--latency-ms", default="3,20,50,250")
    args = parser.parse_args(argv)
    rows = json.load(open(args.summary))["rows"]
    latencies = [float(x) / 1000 for x in args.latency_ms.split(",")]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    keys = list(dict.fromkeys(row_key(r) for r in rows))
    print("| task | row | steps | calls | " + " | ".join(f"loop @ {1000 * l:.0f} ms/call" for l in latencies) + " |")
    print("|---|---|---:|---:|" + "---:|" * len(latencies))
    for task in tasks:
        table = {}
        for key in keys:
            picked = [r for r in rows if r["task"] == task and row_key(r) == key and r["steps_mean"] is not None]
            if picked:
                steps = sum(r["steps_mean"] for r in picked) / len(picked)
                calls = sum(r["policy_calls_mean"] for r in picked) / len(picked)
                table[key] = (steps, calls, [project(steps, calls, l) for l in latencies])
        ref = table.get(("act_te", "none", "stock"))  # the reference: ACT (TE) on the stock servos
        for key, (steps, calls, loops) in table.items():
            cells = [f"{x:.2f} s" + (f" ({r / x:.2f}x)" if ref else "") for x, r in zip(loops, ref[2] if ref else loops)]
            print(f"| {task} | {row_name(key, keys)} | {steps:.0f} | {calls:.0f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
