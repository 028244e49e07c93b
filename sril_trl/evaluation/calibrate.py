"""Pick SRILOffload's COT (and MCOD) for one checkpoint on validation seeds.

The choice: among the (COT, MCOD) pairs tried, the one with the fewest policy calls per episode whose
validation success stays within ``tolerance`` (default 2 points) of the same checkpoint executed with
``act_te`` (every-step inference, never offloading) on the same validation episodes. COT = 1 never
offloads (COR <= 1), so it is always admissible and a choice always exists. Validation seeds start at
:data:`VALIDATION_SEED` (200000), apart from the reported evaluation seeds (100000..), so no reported
figure is tuned on its own episodes.

The result is written to ``RUN/calibration.json`` (``RUN/calibration_<servos>.json`` for a second servo setting,
:func:`calibration_path`); :func:`load_calibration` reads it back for the same task and servos, and ``sril eval``
/ ``sril bench`` use it for the ``sril`` variant unless told otherwise.

Examples:
    >>> from sril_trl.evaluation.calibrate import choose
    >>> reference = {"success_rate": 0.90}
    >>> sweep = [{"cot": 0.9, "mcod": 10, "success_rate": 0.90, "policy_calls_mean": 40.0},
    ...          {"cot": 0.7, "mcod": 10, "success_rate": 0.89, "policy_calls_mean": 25.0},
    ...          {"cot": 0.5, "mcod": 10, "success_rate": 0.80, "policy_calls_mean": 12.0}]
    >>> choose(sweep, reference, tolerance=0.02)["cot"]
    0.7
"""
from __future__ import annotations

import json
import logging
import re
import time
from pathlib import Path
from typing import Sequence

from sril_trl.data.demos import atomic_write_json
from sril_trl.evaluation.api import evaluate
from sril_trl.evaluation.rollout import policy_gains

__all__ = ["VALIDATION_SEED", "DEFAULT_COTS", "CALIBRATION_FILE", "choose", "calibrate", "calibration_path",
           "calibration_differs", "load_calibration", "with_calibration"]

logger = logging.getLogger(__name__)

VALIDATION_SEED = 200_000
DEFAULT_COTS = (1.0, 0.95, 0.9, 0.8, 0.7, 0.6, 0.5)
CALIBRATION_FILE = "calibration.json"


def choose(sweep: Sequence[dict], reference: dict, tolerance: float = 0.02) -> dict:
    """The admissible entry of ``sweep`` (success >= reference - tolerance) with the fewest policy calls
    (ties: the higher COT, then the shorter MCOD); ``None`` when none is admissible."""
    floor = reference["success_rate"] - tolerance - 1e-9
    ok = [s for s in sweep if s["success_rate"] >= floor and s["policy_calls_mean"] is not None]
    if not ok:
        return None
    return min(ok, key=lambda s: (s["policy_calls_mean"], -s["cot"], s["mcod"]))


def calibrate(
    policy,
    task: str,
    *,
    run: str | Path | None = None,
    cots: Sequence[float] = DEFAULT_COTS,
    mcods: Sequence[int] = (10,),
    episodes: int = 20,
    seed: int = VALIDATION_SEED,
    tolerance: float = 0.02,
    gains=None,
    progress: bool = False,
    workers: int = 1,
    max_steps: int | None = None,
) -> dict:
    """Sweep (COT, MCOD) on validation episodes; returns (and, with ``run``, writes) the calibration.

    ``policy_calls_mean`` is averaged over all episodes here (not only successful ones), so a setting
    cannot look cheap by failing early. ``workers``: local processes per evaluation (``evaluate(..., workers)``).
    ``max_steps``: the episodes' step limit (default: the task's), recorded in the calibration.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if 1.0 not in [float(c) for c in cots]:
        cots = (1.0, *cots)  # never offloads: always admissible
    gains = policy_gains(policy, gains)
    common = dict(episodes=episodes, seed=seed, gains=gains, progress=progress, workers=workers, max_steps=max_steps)
    start = time.perf_counter()
    ref = evaluate(policy, task, "act_te", **common)
    reference = {"success_rate": ref["summary"]["success_rate"], "policy_calls_mean": _calls(ref)}
    sweep = []
    for mcod in mcods:
        for cot in cots:
            report = evaluate(policy, task, "sril", cot=float(cot), mcod=int(mcod), **common)
            sweep.append({"cot": float(cot), "mcod": int(mcod), "success_rate": report["summary"]["success_rate"],
                          "policy_calls_mean": _calls(report), "steps_mean": report["summary"]["steps_mean"]})
            logger.info("calibrate %s cot %.2f mcod %d: success %.0f%%, %.1f calls", task, cot, mcod,
                        100 * sweep[-1]["success_rate"], sweep[-1]["policy_calls_mean"])
    best = choose(sweep, reference, tolerance)
    result = {
        "task": task,
        "gains": gains.to_dict(),
        "cot": best["cot"],
        "mcod": best["mcod"],
        "chosen": best,
        "reference_act_te": reference,
        "sweep": sweep,
        "episodes": episodes,
        "seeds": [seed, seed + episodes - 1],
        "max_steps": ref.get("max_steps"),
        "tolerance": tolerance,
        "wall_s": time.perf_counter() - start,
    }
    if run is not None:
        atomic_write_json(result, calibration_path(run, gains))
    return result


def calibration_path(run: str | Path, gains=None) -> Path:
    """Where the calibration of ``run`` for the servos ``gains`` (default stock) lives: ``RUN/calibration.json``
    unless that file holds another servo setting's (a checkpoint run on several servos, e.g. one trained on
    recorded demos), then ``RUN/calibration_<servos>.json``."""
    from sril_trl.envs import ServoGains

    path = Path(run)
    folder = path if path.is_dir() or not path.suffix else path.parent
    main = folder / CALIBRATION_FILE
    gains = ServoGains.resolve(gains)
    if main.exists():
        try:
            if json.loads(main.read_text()).get("gains") != gains.to_dict():
                return folder / f"calibration_{re.sub(r'[^A-Za-z0-9.]+', '-', gains.name)}.json"
        except json.JSONDecodeError as err:
            raise ValueError(f"{main}: not valid JSON ({err})") from None
    return main


def _calls(report: dict) -> float:
    eps = report["episodes"]
    return sum(e["policy_calls"] for e in eps) / len(eps)


def load_calibration(run: str | Path, task: str, gains=None) -> dict | None:
    """``{"cot", "mcod"}`` from ``RUN/calibration.json`` when it was made for ``task`` and these servos
    (default stock), else ``None``."""
    path = calibration_path(run, gains)
    if not path.exists():
        return None
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    from sril_trl.envs import ServoGains

    if saved.get("task") != task or saved.get("gains") != ServoGains.resolve(gains).to_dict():
        logger.info("%s was calibrated for %s / %s; not used for %s", path, saved.get("task"),
                    saved.get("gains"), task)
        return None
    return {"cot": saved["cot"], "mcod": saved["mcod"]}


def calibration_differs(run: str | Path, gains=None, *, episodes: int, cots: Sequence[float],
                        seed: int = VALIDATION_SEED, max_steps: int | None = None) -> list[str]:
    """How the saved calibration of ``run`` for ``gains`` was made otherwise than asked: a list such as
    ``["episodes 20 (asked: 50)"]``, empty when it was made with these ``episodes``, ``cots`` (COT 1.0 counts as
    always tried), first ``seed`` and episode limit ``max_steps`` (``None``: not checked), or when none is saved.
    A setting the file does not record (written before it was recorded) is not checked.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> from sril_trl.envs import ServoGains
        >>> from sril_trl.evaluation.calibrate import calibration_differs
        >>> run = Path(tempfile.mkdtemp())
        >>> saved = {"task": "transfer_cube", "gains": ServoGains.resolve("stock").to_dict(), "cot": 0.7, "mcod": 10,
        ...          "episodes": 20, "seeds": [200000, 200019], "max_steps": 400, "sweep": [{"cot": 1.0}, {"cot": 0.7}]}
        >>> _ = (run / "calibration.json").write_text(json.dumps(saved))
        >>> calibration_differs(run, episodes=20, cots=[0.7], max_steps=400)
        []
        >>> calibration_differs(run, episodes=50, cots=[0.7, 0.5])
        ['episodes 20 (asked: 50)', 'COTs [0.7, 1.0] (asked: [0.5, 0.7, 1.0])']
    """
    path = calibration_path(run, gains)
    if not path.exists():
        return []
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    made = {"episodes": saved.get("episodes"), "COTs": sorted({float(e["cot"]) for e in saved.get("sweep", [])}),
            "first seed": (saved.get("seeds") or [None])[0], "episode limit": saved.get("max_steps")}
    asked = {"episodes": episodes, "COTs": sorted({1.0, *map(float, cots)}), "first seed": seed,
             "episode limit": max_steps}
    return [f"{name} {made[name]} (asked: {value})" for name, value in asked.items()
            if value is not None and made[name] not in (None, [], value)]  # None, []: not recorded then


def with_calibration(offload: dict, run: str | Path, task: str, gains=None) -> dict:
    """``offload`` (SRILOffload kwargs) completed by ``RUN/calibration.json``'s COT and MCOD, unless it already
    sets either of them (an explicit setting wins) or no calibration for ``task`` and these servos exists."""
    if {"cot", "mcod"} & set(offload):
        return dict(offload)
    calibrated = load_calibration(run, task, gains)
    if calibrated:
        logger.info("using %s's calibration: cot %s, mcod %s", run, calibrated["cot"], calibrated["mcod"])
    return {**(calibrated or {}), **offload}
