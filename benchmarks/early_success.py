"""Scan the committed evaluation reports for successes that came implausibly early (issue 28, item 11).

A 20-step ACT policy once "succeeded" on transfer cube at control step 2: a finger touched the cube while
it was still falling from its spawn height. The env now counts no stage before every object has rested
on its support (``AlohaEnv(published_stages=False)``, the default); this script checks whether any
committed result holds such an episode. It reads the JSON reports only (no simulation).

What the reports keep per episode: ``success``, ``max_stage`` and ``control_steps`` (no per-step
stages). Evaluations end an episode at its first success (``terminate_on_success``), so the
``control_steps`` of a successful episode is its success step. Two criteria per task:

* *early*: success step < ``--fraction`` (default 0.25) x the scripted expert's mean first-success step
  (:data:`EXPERT_SUCCESS_STEP`), i.e. faster than the expert's own demo compressed 4x (the stride-4
  demo replays succeed at 74-137 steps: README, "Can the robot follow accelerated demos?");
* *before rest*: success step <= :data:`REST_STEPS`, the latest control step at which an object of
  the scripted episodes first rests on its support (the ACT tasks' objects land at step 4-5; the other
  tasks' start on theirs): what the published rules could count and the guard now refuses.

Only the files git tracks are read (the committed results; ``--untracked`` adds the others, e.g. a
benchmark still writing its folder).

    python benchmarks/early_success.py
    python benchmarks/early_success.py --fraction 0.3 --json /tmp/early.json
"""
from __future__ import annotations

import argparse
import json
import subprocess
from collections import defaultdict
from pathlib import Path

#: mean control step of the scripted expert's first success (joint replay, seeds 0-9; ``python
#: benchmarks/expert_success.py --tasks all --episodes 10`` reports the same quantity)
EXPERT_SUCCESS_STEP = {
    "transfer_cube": 219.8,
    "bimanual_insertion": 343.0,
    "bimanual_extraction": 306.9,
    "bimanual_stack": 403.9,
    "transfer_restore": 447.5,
    "bimanual_restore": 545.0,
    "conveyor_handover": 536.0,
}
#: the latest control step at which an object of the scripted episodes (seeds 0-9, every task) first
#: touched its support: a success at or before it may have been counted on a falling object
REST_STEPS = 5

RESULTS = Path(__file__).resolve().parent / "results"


def episode_reports(path: Path) -> tuple[str | None, list[dict]] | None:
    """(task, per-episode records) of an evaluation report, or None for any other JSON."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    episodes = data.get("episodes") if isinstance(data, dict) else None
    if not isinstance(episodes, list) or not episodes or not isinstance(episodes[0], dict):
        return None
    if not {"success", "control_steps"} <= set(episodes[0]):
        return None
    return data.get("task"), episodes


def tracked(results: Path) -> set[Path] | None:
    """The files under ``results`` that git tracks; None when git cannot tell (then every file counts)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "."], cwd=results, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return {(results / name).resolve() for name in out.decode().split("\0") if name}


def scan(results: Path = RESULTS, fraction: float = 0.25, untracked: bool = False) -> dict:
    """Per results folder and task: successes, the earliest success and the early ones."""
    keep = None if untracked else tracked(results)
    folders = sorted(p for p in results.iterdir() if p.is_dir())
    rows, early, no_reports = [], [], []
    for folder in folders:
        per_task: dict[str, dict] = defaultdict(lambda: {"reports": 0, "successes": 0, "min": None})
        for path in sorted(folder.rglob("*.json")):
            if keep is not None and path.resolve() not in keep:
                continue
            found = episode_reports(path)
            if found is None:
                continue
            task, episodes = found
            entry = per_task[task]
            entry["reports"] += 1
            rel = str(path.relative_to(folder))
            threshold = fraction * EXPERT_SUCCESS_STEP[task] if task in EXPERT_SUCCESS_STEP else None
            for ep in episodes:
                if not ep.get("success"):
                    continue
                step = int(ep["control_steps"])
                entry["successes"] += 1
                if entry["min"] is None or step < entry["min"][0]:
                    entry["min"] = (step, rel, ep.get("seed"))
                if (threshold is not None and step < threshold) or step <= REST_STEPS:
                    early.append({"folder": folder.name, "file": rel, "task": task, "seed": ep.get("seed"),
                                  "success_step": step, "max_stage": ep.get("max_stage")})
        if not per_task and (keep is None or any(p.is_relative_to(folder.resolve()) for p in keep)):
            no_reports.append(folder.name)
        for task, entry in sorted(per_task.items(), key=lambda kv: str(kv[0])):
            expert = EXPERT_SUCCESS_STEP.get(task)
            mine = [e for e in early if e["folder"] == folder.name and e["task"] == task]
            rows.append({
                "folder": folder.name, "task": task, "reports": entry["reports"], "successes": entry["successes"],
                "min_success_step": entry["min"][0] if entry["min"] else None,
                "min_file": entry["min"][1] if entry["min"] else None,
                "min_seed": entry["min"][2] if entry["min"] else None,
                "threshold": None if expert is None else fraction * expert,
                "early": sum(e["success_step"] < fraction * expert for e in mine) if expert else None,
                "before_rest": sum(e["success_step"] <= REST_STEPS for e in mine),
            })
    return {"fraction": fraction, "rest_steps": REST_STEPS, "rows": rows, "early": early,
            "folders_without_episode_reports": no_reports}


def markdown(result: dict) -> str:
    frac = result["fraction"]
    lines = [
        f"early = success step < {frac:g} x the expert's mean first-success step; before rest = success "
        f"step <= {result['rest_steps']}",
        "",
        "| folder | task | reports | successes | earliest success: step (file, seed) | early threshold "
        "| early | before rest |",
        "|---|---|---:|---:|---|---:|---:|---:|",
    ]
    for r in result["rows"]:
        earliest = "-"
        if r["min_success_step"] is not None:
            earliest = f"{r['min_success_step']} ({r['min_file']}, {r['min_seed']})"
        thr = "-" if r["threshold"] is None else f"{r['threshold']:.0f}"
        lines.append(f"| {r['folder']} | {r['task']} | {r['reports']} | {r['successes']} | {earliest} | {thr} | "
                     f"{'-' if r['early'] is None else r['early']} | {r['before_rest']} |")
    total = sum(r["successes"] for r in result["rows"])
    lines += ["", f"{total} successful episodes in {sum(r['reports'] for r in result['rows'])} reports; "
              f"{len(result['early'])} early, {sum(r['before_rest'] for r in result['rows'])} before rest."]
    if result["early"]:
        lines += ["", "| folder | file | task | seed | success step | max stage |", "|---|---|---|---:|---:|---:|"]
        for e in sorted(result["early"], key=lambda e: (e["folder"], e["task"], e["success_step"], e["file"])):
            lines.append(f"| {e['folder']} | {e['file']} | {e['task']} | {e['seed']} | {e['success_step']} | "
                         f"{e['max_stage']} |")
    if result["folders_without_episode_reports"]:
        lines += ["", "Folders without per-episode reports: " + ", ".join(result["folders_without_episode_reports"])]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS, help="the results folder (default: committed)")
    parser.add_argument("--fraction", type=float, default=0.25,
                        help="early = success before this fraction of the expert's mean success step")
    parser.add_argument("--untracked", action="store_true", help="also read the files git does not track")
    parser.add_argument("--json", type=Path, default=None, help="also write the scan as JSON here")
    args = parser.parse_args(argv)
    result = scan(args.results, args.fraction, untracked=args.untracked)
    print(markdown(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
