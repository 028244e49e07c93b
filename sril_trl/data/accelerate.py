"""Accelerated demo datasets: one of the acceleration transforms applied to a dataset on disk.

Methods by name (:func:`make_accelerator`): ``"spam"`` (SPAM, paper eq. 4-8, with ``spam`` parameters),
``"spamP"`` (SPAM with its ``fm`` solved so that it keeps ~P% of the steps, e.g. ``"spam33"``), ``"strideN"``
(every N-th target, e.g. ``"stride3"``; a fractional one, ``"stride2.5"``, alternates gaps of 3 and 2),
``"phaseP-C"`` (stride P in precise phases and C in casual ones, labelled by SPAM's intention,
:class:`~sril_trl.transforms.phase.PhaseDownsample`, with ``phase`` parameters; e.g. ``"phase2-4"``;
``"phase2-6q25"``: the quietest 25% of each episode's steps precise), ``"gripperP-C"`` (stride P over each
grasp and release and the 40 steps before it, C elsewhere, labelled by the gripper commands,
:class:`~sril_trl.transforms.gripper_phase.GripperPhaseDownsample`; ``"gripper2-5l25"``: 25 steps before),
``"entropy"`` (entropy-guided, in the
manner of DemoSpeedup, with an ACT proxy checkpoint trained on the raw demos; ``"entropyP-C"``: its precise
and casual strides P and C, e.g. ``"entropy2-6"``), ``"idle"`` (pause removal,
:class:`~sril_trl.transforms.idle.IdleRemoval`, with ``idle`` parameters), and stages joined by ``+``
(``"idle+stride3"``: pauses removed first, then every third remaining step,
:class:`~sril_trl.transforms.idle.ChainDownsample`). :func:`downsample_dataset` writes the
result as a new dataset, optionally re-simulated on chosen servos (the observations a faster execution
really produces, replays that fail dropped), with the method, its parameters, the kept fraction and the
servos in ``meta.json``.

Examples:
    >>> from sril_trl.data.accelerate import make_accelerator
    >>> make_accelerator("stride3")
    StrideDownsample(stride=3, fd=50.0)
    >>> make_accelerator("spam", spam={"fm": 5.0}).fm
    5.0
    >>> make_accelerator("idle+stride3").params()["stages"][1]
    {'method': 'stride', 'fd': 50.0, 'stride': 3}
    >>> make_accelerator("fast")
    Traceback (most recent call last):
    ...
    ValueError: unknown demo acceleration 'fast'; expected 'spam', 'spamP' (P in 1..99: SPAM keeping ~P% of the steps), 'strideN' (N >= 1, e.g. 3 or 2.5), 'phaseP-C' or 'phaseP-CqQ' (P, C >= 1; Q in 1..99: % of steps precise), 'gripperP-C' or 'gripperP-ClL' (P, C >= 1; L steps before each grasp and release), 'entropy' or 'entropyP-C', 'idle' or stages joined by '+' (e.g. 'idle+stride3')
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import torch

from sril_trl.keys import ENV_STATE
from sril_trl.transforms.downsample import EpisodeDownsample, StrideDownsample
from sril_trl.transforms.entropy import EntropyDownsample
from sril_trl.transforms.spam import SPAMDownsample

__all__ = ["make_accelerator", "act_proxy_sampler", "downsample_dataset", "is_entropy", "ACCELERATION_METHODS"]

logger = logging.getLogger(__name__)

ACCELERATION_METHODS = ("spam", "spamP", "strideN", "phaseP-C", "gripperP-C", "entropy", "entropyP-C", "idle", "idle+strideN")


def is_entropy(method: str) -> bool:
    """Whether ``method`` is entropy-guided (``entropy``, ``entropyP-C``): it needs a proxy checkpoint."""
    return re.fullmatch(r"entropy(\d+-\d+)?", method) is not None


def act_proxy_sampler(proxy, samples: int = 16, seed: int = 0):
    """A sampler for :class:`EntropyDownsample`: ``samples`` first actions per step from an ACT checkpoint
    (a run dir or a loaded ``act`` policy) decoding CVAE prior latents."""
    if isinstance(proxy, (str, Path)):
        from sril_trl.modules import load_policy

        proxy = load_policy(proxy)
    if getattr(proxy, "preset", None) != "act":
        raise ValueError(f"the entropy proxy must be an 'act' checkpoint, got preset {getattr(proxy, 'preset', None)!r}")
    generator = torch.Generator().manual_seed(seed)

    def sample(steps):
        return proxy.sample_chunks(steps, samples, generator)[..., 0, : proxy.action_dim]

    return sample


def make_accelerator(method: str, *, spam: dict | None = None, proxy=None, entropy: dict | None = None,
                     samples: int = 16, seed: int = 0, idle: dict | None = None,
                     phase: dict | None = None) -> EpisodeDownsample:
    """The (unfitted) transform of ``method``; ``proxy``: the ACT run (or policy) of ``"entropy"``; ``idle``:
    :class:`~sril_trl.transforms.idle.IdleRemoval` parameters; ``phase``: the other
    :class:`~sril_trl.transforms.phase.PhaseDownsample` parameters of ``"phaseP-C"``."""
    if isinstance(method, str) and "+" in method:
        from sril_trl.transforms.idle import ChainDownsample

        stages = method.split("+")
        if "" in stages or any("+" in s for s in stages):
            raise ValueError(f"unknown demo acceleration {method!r}; {_EXPECTED}")
        return ChainDownsample(*(make_accelerator(s, spam=spam, proxy=proxy, entropy=entropy, samples=samples,
                                                  seed=seed, idle=idle, phase=phase) for s in stages))
    if method == "idle":
        from sril_trl.transforms.idle import IdleRemoval

        return IdleRemoval(**(idle or {}))
    if method == "spam":
        return SPAMDownsample(**(spam or {}))
    match = re.fullmatch(r"spam(\d+)", method)
    if match and 1 <= int(match.group(1)) <= 99:  # SPAM at a chosen compression: spam33 keeps ~33% of the steps
        return SPAMDownsample(**{**(spam or {}), "kept_fraction": int(match.group(1)) / 100})
    match = re.fullmatch(r"stride(\d+(?:\.\d+)?)", method)
    if match and float(match.group(1)) >= 1:  # stride2.5: the steps nearest to 0, 2.5, 5, ...
        stride = float(match.group(1))
        return StrideDownsample(int(stride) if stride.is_integer() else stride)
    match = re.fullmatch(r"phase(\d+)-(\d+)(?:q(\d+))?", method)
    if match and min(int(match.group(1)), int(match.group(2))) >= 1 and (
            match.group(3) is None or 1 <= int(match.group(3)) <= 99):
        from sril_trl.transforms.phase import PhaseDownsample

        quantile = {} if match.group(3) is None else {"quantile": int(match.group(3)) / 100}  # phase2-6q25
        return PhaseDownsample(int(match.group(1)), int(match.group(2)), **{**(phase or {}), **quantile})
    match = re.fullmatch(r"gripper(\d+)-(\d+)(?:l(\d+))?", method)
    if match and min(int(match.group(1)), int(match.group(2))) >= 1:
        from sril_trl.transforms.gripper_phase import GripperPhaseDownsample

        lead = {} if match.group(3) is None else {"lead": int(match.group(3))}  # gripper2-5l25
        return GripperPhaseDownsample(int(match.group(1)), int(match.group(2)), **lead)
    match = re.fullmatch(r"entropy(?:(\d+)-(\d+))?", method)
    if match and (match.group(1) is None or min(int(match.group(1)), int(match.group(2))) >= 1):
        if proxy is None:
            raise ValueError("entropy-guided acceleration needs a proxy ACT checkpoint (proxy=RUN, --proxy RUN)")
        speeds = {} if match.group(1) is None else {"precise_speed": int(match.group(1)),
                                                    "casual_speed": int(match.group(2))}
        sampler = act_proxy_sampler(proxy, samples=samples, seed=seed)
        return EntropyDownsample(sampler, **{**(entropy or {}), **speeds})
    raise ValueError(f"unknown demo acceleration {method!r}; {_EXPECTED}")


_EXPECTED = ("expected 'spam', 'spamP' (P in 1..99: SPAM keeping ~P% of the steps), 'strideN' (N >= 1, e.g. 3 "
             "or 2.5), 'phaseP-C' or 'phaseP-CqQ' (P, C >= 1; Q in 1..99: % of steps precise), 'gripperP-C' or "
             "'gripperP-ClL' (P, C >= 1; L steps before each grasp and release), 'entropy' or "
             "'entropyP-C', 'idle' or stages joined by '+' (e.g. 'idle+stride3')")


def downsample_dataset(
    data_dir: Path, out: Path, method: EpisodeDownsample, *, plot: Path | None = None, overwrite: bool = False,
    resimulate: bool = False, gains=None,
) -> dict:
    """Fit ``method`` on the dataset ``data_dir``, write the downsampled dataset ``out``; the summary.

    ``resimulate``: replace each downsampled episode by the simulator's replay of its kept targets on the
    servos ``gains`` (default: the dataset's own), dropping those that no longer succeed
    (:func:`sril_trl.data.resimulate.resimulate_demos`); that needs the demos' object state, which a real-robot
    dataset lacks. Without it the output keeps the recorded observations of the kept steps (joint positions,
    velocities and gripper forces as the source's servos measured them at the demonstrator's speed; only the
    previous command and the velocity target follow the kept targets), which is what a policy trained on
    real-robot recordings gets. The output's ``meta.json`` keeps the source's and adds ``"downsample"``
    (method, parameters, kept counts; ``"spam"`` too for SPAM, as before), ``"gains"`` (the servos its
    observations come from) and ``"observations"``: ``{"source": "recorded" | "resimulated", "servos": name}``.
    """
    if Path(out).resolve() == Path(data_dir).resolve():
        raise ValueError("the output dataset must differ from the source (--out equals --data)")
    from sril_trl.files.lock import output_lock

    with output_lock(out):
        return _downsample(Path(data_dir), Path(out), method, plot=plot, overwrite=overwrite,
                           resimulate=resimulate, gains=gains)


def _downsample(data_dir: Path, out: Path, method: EpisodeDownsample, *, plot, overwrite, resimulate, gains) -> dict:
    from sril_trl.data import load_demos, load_meta, save_demos
    from sril_trl.envs import ServoGains

    if Path(out).exists() and not overwrite:  # before any work
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    data = load_demos(data_dir)[:]
    data = data.exclude("index")  # storage indices of a source buffer, meaningless in the output
    meta = dict(load_meta(data_dir))
    if resimulate and data.get(ENV_STATE, None) is None:
        raise ValueError(
            f"cannot re-simulate {data_dir}: it has no object state ({'.'.join(ENV_STATE)}), which a replay "
            "starts from (a real-robot or plain LeRobot dataset has none); train on its recorded observations "
            "instead (leave out --resimulate)"
        )
    method.fit(data)
    summary = method.summary(data)
    for ep in summary["episodes"]:
        logger.info("episode %d: kept %d / %d steps (%.1f%%)",
                    ep["episode"], ep["kept"], ep["original"], 100 * ep["ratio"])
    logger.info("overall: kept %d / %d steps (%.1f%%) over %d episodes", summary["kept"],
                summary["original"], 100 * summary["kept_ratio"], len(summary["episodes"]))
    record = {"params": method.params(), **summary}
    meta["downsample"] = record
    if isinstance(method, SPAMDownsample):
        meta["spam"] = record
    meta["source"] = str(data_dir)
    source_gains = ServoGains.resolve(meta.get("gains"))
    gains = source_gains if gains is None else ServoGains.resolve(gains)
    if not resimulate and gains != source_gains:
        raise ValueError(
            f"the observations of {data_dir} come from {source_gains.name!r} servos; downsampling them for "
            f"{gains.name!r} servos needs resimulate=True (--resimulate)"
        )
    downsampled = method.downsample(data)
    if resimulate:
        from sril_trl.data.resimulate import resimulate_demos

        downsampled, report = resimulate_demos(
            downsampled, meta["task"], obs=meta.get("obs", "state"), cameras=meta.get("cameras") or ("top",),
            image_size=tuple(meta.get("image_size", (480, 640))), progress=True, gains=gains,
        )
        record["resimulated"] = report
        logger.info("resimulated: %d / %d downsampled episodes still succeed", report["kept"], report["episodes"])
    meta["gains"] = gains.to_dict()
    # where the observations come from: the source's recording (kept as recorded), or a replay on ``gains``
    meta["observations"] = (
        {"source": "resimulated", "servos": gains.name} if resimulate
        else dict(meta.get("observations") or {"source": "recorded", "servos": source_gains.name})
    )
    save_demos(downsampled, out, meta, overwrite=overwrite)
    logger.info("wrote %s", out)
    if plot is not None and summary["episodes"] and isinstance(method, SPAMDownsample):
        first = summary["episodes"][0]["episode"]
        episode = data[(data.get(method.episode_key).reshape(-1) == first)]
        method.plot(episode, plot, title=f"SPAM: episode {first} of {data_dir}")
        logger.info("saved %s", plot)
    return summary
