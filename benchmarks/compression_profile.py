"""Where each demo acceleration spends its compression: before or after the task succeeds (issue 25.1).

Two methods that keep the same fraction of a demo's steps can shorten the part that matters (up to the
demo's first success, what robot time to success measures) by different amounts: SPAM's strides follow
the motion intention, so a quiet tail after the success may keep more steps than a busy approach. For each
method on a dataset this prints the kept fraction of the whole demos, of the steps up to and including each
demo's first success and of the steps after it, and the longest gap between two kept steps (the largest
jump the servos must follow in one control period); SPAM methods are fitted on the dataset as the bench
fits them. Steps are the recorded ones (before any re-simulation).

    python benchmarks/compression_profile.py --data runs/bench/matched/data/transfer_cube \\
        --methods stride3,spam33,stride4,spam25,phase2-6q25 --out benchmarks/results/matched/compression.md
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def episode_profile(kept: np.ndarray, length: int, success_step: int) -> dict:
    """The kept fractions of one demo of ``length`` steps whose first success is at step ``success_step``
    (``next`` success of that step: steps ``0..success_step`` lead to it), and its longest kept gap."""
    kept = np.asarray(kept)
    before = int((kept <= success_step).sum())
    after_steps = length - success_step - 1
    return {"kept": len(kept) / length, "before": before / (success_step + 1),
            "after": (len(kept) - before) / after_steps if after_steps else float("nan"),
            "max_gap": int(np.diff(kept).max()) if len(kept) > 1 else 0}


def profile(data, method: str) -> dict:
    """Mean :func:`episode_profile` over the demos of the flat tensordict ``data`` (the longest gap: the max)."""
    from sril_trl.data.accelerate import make_accelerator

    accel = make_accelerator(method).fit(data)
    rows = []
    for episode in data["episode"].unique().tolist():
        demo = data[data["episode"] == episode]
        success = demo["next", "success"].reshape(-1)
        if not success.any():
            raise ValueError(f"demo {episode} never succeeds: its time to success is undefined")
        rows.append(episode_profile(accel.indices(demo).numpy(), len(demo), int(success.float().argmax())))
    return {"method": method, "kept": float(np.mean([r["kept"] for r in rows])),
            "before": float(np.mean([r["before"] for r in rows])),
            "after": float(np.nanmean([r["after"] for r in rows])),
            "max_gap": max(r["max_gap"] for r in rows), "demos": len(rows)}


def markdown(task: str, rows: list[dict]) -> str:
    lines = [f"**{task}** ({rows[0]['demos']} demos)", "",
             "| method | kept | kept up to the success | kept after it | longest gap (steps) |",
             "|---|---:|---:|---:|---:|"]
    lines += [f"| {r['method']} | {r['kept']:.1%} | {r['before']:.1%} | {r['after']:.1%} | {r['max_gap']} |"
              for r in rows]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, action="append", required=True, help="a recorded demo dataset (repeatable)")
    p.add_argument("--methods", default="stride3,spam33,stride4,spam25")
    p.add_argument("--out", type=Path, default=None, help="also write the tables to this markdown file")
    args = p.parse_args(argv)
    from sril_trl.data import load_demos, load_meta

    tables = []
    try:
        for path in args.data:
            data = load_demos(path)
            data = data[:] if hasattr(data, "storage") else data
            task = load_meta(path).get("task", path.name)
            tables.append(markdown(task, [profile(data, m) for m in args.methods.split(",")]))
    except (ValueError, FileNotFoundError) as err:
        print(f"compression_profile: {err}", file=sys.stderr)
        return 2
    text = "\n".join(tables)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(f"Command: `python benchmarks/compression_profile.py {' '.join(argv or sys.argv[1:])}`\n\n"
                            + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
