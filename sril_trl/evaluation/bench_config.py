"""What ``sril bench`` runs: :class:`BenchConfig` (every field a flag) and :func:`check_config`, which fails a
config that cannot work before anything is recorded or trained. Running it is :mod:`~sril_trl.evaluation.bench`'s.

Examples:
    >>> cfg = BenchConfig(name="b", policy={"nheads": 4, "enc_layers": 2})
    >>> cfg.out.as_posix(), cfg.policy_config("act").enc_layers
    ('benchmarks/results/b', 2)
    >>> check_config(BenchConfig(gains=["stock"], sril_gains=["high"]))
    Traceback (most recent call last):
    ...
    ValueError: BenchConfig.sril_gains must be some of BenchConfig.gains (the baselines run on each)
"""
from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Sequence

from sril_trl import launcher
from sril_trl.data.accelerate import is_entropy
from sril_trl.envs.control import ServoGains, parse_gains
from sril_trl.evaluation.bench_checkpoints import DIFFUSION_OVERRIDES
from sril_trl.evaluation.rows import ROWS
from sril_trl.modules.config import PolicyConfig, config_class, field_default, preset_settings

__all__ = ["BenchConfig", "check_config", "config_defaults"]

#: the BenchConfig fields that are policy settings (their defaults are PolicyConfig's)
POLICY_FIELDS = ("obs", "chunk_size", "d_model", "cameras", "image_size")


@dataclass
class BenchConfig:
    """What ``sril bench`` runs (every field has a flag).

    ``policy``: the policy settings every preset shares beyond ``obs``, ``chunk_size``, ``d_model``,
    ``cameras`` and ``image_size`` (``make_policy`` kwargs; a preset's own, e.g. ``kl_weight``, go to that
    preset only), or a :class:`~sril_trl.modules.config.PolicyConfig` holding them all: it then sets those five
    fields and becomes the dict of its settings that differ from PolicyConfig's defaults (what ``summary.json``
    records). :meth:`policy_config` is one preset's checked config.
    """

    name: str = "bench"
    tasks: Sequence[str] = ("transfer_cube",)
    variants: Sequence[str] = ("act_chunk", "act_te", "sril_no_sil", "sril")
    obs: str = field_default(PolicyConfig, "obs")
    train_seeds: Sequence[int] = (0,)
    demos: int = 50
    demo_seed: int = 0
    episodes: int = 50
    eval_seed: int = 100_000
    #: evaluation episode length (default: the task's; shorter only for smoke runs)
    max_steps: int | None = None
    steps: int = 2000
    batch_size: int = 8
    lr: float = 1e-4
    chunk_size: int = field_default(PolicyConfig, "chunk_size")
    d_model: int = field_default(PolicyConfig, "d_model")
    policy: dict | PolicyConfig = field(default_factory=dict)
    #: TrainConfig overrides for the diffusion checkpoint, e.g. {"steps": 18000, "batch_size": 32,
    #: "policy": {"dec_layers": 4}} ("policy" is merged into ``policy``)
    diffusion: dict = field(default_factory=dict)
    spam: dict = field(default_factory=dict)
    resimulate: bool = False
    #: demo accelerations of the SRIL checkpoints ("spam", "spamP", "strideN", "phaseP-C", "gripperP-C", "entropy", "entropyP-C")
    downsample: Sequence[str] = ("spam",)
    #: servo settings (preset names or "arm=..,damping=.." strings); the baselines run under each
    gains: Sequence[str] = ("stock",)
    #: the servo settings of the SRIL checkpoints (default: all of ``gains``)
    sril_gains: Sequence[str] | None = None
    #: pick the sril row's COT/MCOD on validation seeds (sril calibrate)
    calibrate: bool = False
    calibrate_episodes: int = 20
    calibrate_cots: Sequence[float] = (1.0, 0.95, 0.9, 0.8, 0.7, 0.6, 0.5)
    offload: dict = field(default_factory=dict)
    task_offload: dict = field(default_factory=dict)
    root: str = "benchmarks/results"
    cache: str = "runs/bench"
    #: local processes sharing the episodes of every evaluation (evaluate(..., workers=N))
    workers: int = 1
    #: checkpoints trained side by side, each in its own process (1: one after the other)
    train_jobs: int = 1
    cameras: Sequence[str] = field_default(PolicyConfig, "cameras")
    image_size: Sequence[int] = field_default(PolicyConfig, "image_size")

    def __post_init__(self) -> None:
        if isinstance(self.policy, PolicyConfig):  # the typed form: written as the dict form
            shared = self.policy
            for name in POLICY_FIELDS:
                setattr(self, name, getattr(shared, name))
            defaults = PolicyConfig()
            self.policy = {k: list(v) if isinstance(v, tuple) else v for k, v in shared.settings().items()
                           if k not in POLICY_FIELDS and v != getattr(defaults, k)}

    def policy_config(self, preset: str) -> PolicyConfig:
        """The checked config of ``preset``'s checkpoints: the shared settings (``diffusion``: with
        :attr:`diffusion`'s overrides), less the other presets' settings."""
        overrides = dict(self.diffusion) if preset == "diffusion" else {}
        settings = {"obs": self.obs, "chunk_size": overrides.get("chunk_size", self.chunk_size),
                    "d_model": overrides.get("d_model", self.d_model), **self.policy, **overrides.get("policy", {})}
        if self.obs == "pixels":
            settings.update(cameras=tuple(self.cameras), image_size=tuple(self.image_size))
        return config_class(preset).build(preset_settings(preset, settings), caller="make_policy()")

    @property
    def out(self) -> Path:
        return Path(self.root) / self.name

    @property
    def work(self) -> Path:
        return Path(self.cache) / self.name


def config_defaults() -> dict:
    """Every :class:`BenchConfig` setting's default (what a summary written before the setting existed ran with)."""
    return {f.name: f.default_factory() if f.default_factory is not MISSING else f.default
            for f in fields(BenchConfig) if f.default is not MISSING or f.default_factory is not MISSING}


def _parse_gains(values) -> list[ServoGains]:
    return [parse_gains(g) if isinstance(g, str) else ServoGains.resolve(g) for g in values]


def check_config(cfg: BenchConfig) -> tuple[list[ServoGains], list[ServoGains]]:
    """Fail before anything runs on a config that cannot work; returns the parsed servo settings (all
    rows', SRIL rows')."""
    from sril_trl.data.accelerate import make_accelerator

    unknown = set(cfg.variants) - set(ROWS)
    if unknown:
        raise ValueError(f"unknown variants {sorted(unknown)}; expected some of {list(ROWS)}")
    launcher.check_local_processes(cfg.train_jobs, "cpu", "train_jobs")
    unknown = set(cfg.diffusion) - set(DIFFUSION_OVERRIDES)
    if unknown:
        raise ValueError(f"BenchConfig.diffusion: unknown training settings {sorted(unknown)}")
    gains = _parse_gains(cfg.gains)
    sril_gains = gains if cfg.sril_gains is None else _parse_gains(cfg.sril_gains)
    if not gains or not sril_gains:
        raise ValueError("BenchConfig.gains: give at least one servo setting (e.g. stock)")
    if any(g not in gains for g in sril_gains):
        raise ValueError("BenchConfig.sril_gains must be some of BenchConfig.gains (the baselines run on each)")
    for method in cfg.downsample:
        if not is_entropy(method):
            make_accelerator(method, spam=cfg.spam)
    if any(map(is_entropy, cfg.downsample)) and "act" not in {ROWS[v][0] for v in cfg.variants}:
        raise ValueError("the entropy acceleration's proxy is the bench's ACT checkpoint: include an ACT row")
    try:  # a typo in --policy fails here, not after the demos are recorded
        for preset in dict.fromkeys(["sril"] + [ROWS[v][0] for v in cfg.variants]):
            cfg.policy_config(preset)
    except TypeError as err:
        raise ValueError(f"BenchConfig.policy: {err}") from None
    return gains, sril_gains
