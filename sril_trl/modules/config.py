"""Typed policy configs: one dataclass per preset, checked when it is made (``__post_init__``).

:class:`PolicyConfig` holds the settings every preset shares (observation mode, chunk size, transformer
sizes, backbone, cameras, ...); :class:`SRILConfig`, :class:`ACTConfig` (+ ``latent_dim``, ``kl_weight``)
and :class:`DiffusionConfig` (+ the noise schedule and sampler; 4 decoder layers) are registered by preset
name (:func:`register_policy_config`, :data:`POLICY_CONFIGS`). Every policy default lives here, in a
field with its help text (``field(metadata={"help": ...})``, which the CLI flags are derived from:
:mod:`sril_trl.cli.config_args`). This module builds no network (``make_policy`` does).

Settings of another preset: a user who passes one (``policy_config("sril", kl_weight=5)``) gets a
``ValueError`` naming the preset it belongs to, unless its value is that preset's default: the checkpoint
config (``policy.config``, :meth:`PolicyConfig.checkpoint_dict`) records ACT's ``latent_dim`` and
``kl_weight`` for every preset, so ``make_policy(**policy.config)`` rebuilds any policy.
:meth:`PolicyConfig.from_dict` (a stored config: checkpoints, ``load_policy``) drops them whatever
their value (older versions recorded whatever was passed; they never changed the other presets).

Examples:
    >>> cfg = policy_config("act", chunk_size=5, d_model=32, nheads=4)
    >>> type(cfg).__name__, cfg.preset, cfg.kl_weight, cfg.resolved().ff_dim
    ('ACTConfig', 'act', 10.0, 128)
    >>> PolicyConfig.from_dict(cfg.to_dict()) == cfg
    True
    >>> DiffusionConfig().dec_layers, SRILConfig().dec_layers, PolicyConfig().chunk_size
    (4, 1, 100)
    >>> policy_config("sril", latent_dim=8)
    Traceback (most recent call last):
    ...
    ValueError: latent_dim=8 is a setting of the 'act' preset; preset 'sril' has no such setting
    >>> SRILConfig(d_model=30, nheads=4)
    Traceback (most recent call last):
    ...
    ValueError: d_model (30) must be divisible by nheads (4)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Mapping

from sril_trl.modules.backbone import RESNET_LAYERS

__all__ = [
    "PRESETS", "OBS_MODES", "BACKBONE_NORMS", "SAMPLERS", "BETA_SCHEDULES", "DEFAULT_INFERENCE_STEPS",
    "PAPER_CONFIG", "POLICY_CONFIGS", "PolicyConfig", "SRILConfig", "ACTConfig", "DiffusionConfig",
    "register_policy_config", "policy_config", "preset_settings", "config_class", "check_diffusion_settings",
    "field_default",
]

PRESETS = ("sril", "act", "diffusion")
OBS_MODES = ("state", "pixels")
BACKBONE_NORMS = ("auto", "frozen", "batch")
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
SAMPLERS = ("ddim", "ddpm")
#: inference steps when not given (either sampler): a chain of 10 steps T // 10 apart
DEFAULT_INFERENCE_STEPS = 10

#: the paper's sizes (ResNet34, d_model 512, 480x640 images, K = 100; ACT's feed-forward 3200).
#: ACT ran 7 decoder layers but used only the first one's output, so 1 is the same function.
PAPER_CONFIG = dict(
    obs="pixels",
    chunk_size=100,
    d_model=512,
    nheads=8,
    enc_layers=4,
    dec_layers=1,
    ff_dim=3200,
    backbone="resnet34",
    image_size=(480, 640),
)

#: preset name -> its config class (:func:`register_policy_config`)
POLICY_CONFIGS: dict[str, type[PolicyConfig]] = {}

#: the keys of a checkpoint config (``policy.config``) after ``preset``, in the order older versions wrote
#: them (ACT's latent_dim and kl_weight for every preset); a config class's own further fields follow
_CHECKPOINT_KEYS = ("obs", "chunk_size", "d_model", "nheads", "enc_layers", "dec_layers", "ff_dim", "dropout",
                    "backbone", "backbone_norm", "cameras", "image_size", "latent_dim", "kl_weight",
                    "env_state_dim", "task")


def setting(default: Any, help: str, **cli: Any):
    """A config field with its help text; ``cli`` adds what the flag needs beyond the annotation
    (``choices``, ``metavar``, ``default_text``: the default as the help shows it)."""
    return field(default=default, metadata={"help": help, **cli})


def field_default(cls: type, name: str) -> Any:
    """The default of field ``name`` of dataclass ``cls``.

    Examples:
        >>> field_default(DiffusionConfig, "dec_layers"), field_default(ACTConfig, "kl_weight")
        (4, 10.0)
    """
    return cls.__dataclass_fields__[name].default


def _check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True, kw_only=True)
class PolicyConfig:
    """The settings every preset shares (``make_policy(cfg, stats=...)`` builds the policy).

    The preset configs (:class:`SRILConfig`, :class:`ACTConfig`, :class:`DiffusionConfig`) add theirs;
    this base class itself names no preset (``preset`` is ``None``) and holds the shared defaults.
    ``None`` in ``ff_dim``, ``env_state_dim`` and ``backbone_norm="auto"`` mean "derived"
    (:meth:`resolved`). Each field's help is in its ``metadata["help"]``.
    """

    preset: ClassVar[str | None] = None
    #: fields that must be ints >= 1
    _POSITIVE: ClassVar[tuple[str, ...]] = ("chunk_size", "d_model", "nheads", "enc_layers", "dec_layers")

    obs: str = setting("state", "observation mode: state (qpos/qvel/eeft/env_state, no images) or pixels "
                       "(images of the cameras)", choices=OBS_MODES)
    chunk_size: int = setting(100, "K, actions per chunk")
    d_model: int = setting(256, "transformer width")
    nheads: int = setting(8, "attention heads")
    enc_layers: int = setting(4, "encoder layers")
    dec_layers: int = setting(1, "decoder layers")
    ff_dim: int | None = setting(None, "feed-forward width", default_text="4 x d-model")
    dropout: float = setting(0.1, "dropout of the transformer layers, in [0, 1)")
    backbone: str = setting("resnet18", "ResNet backbone (pixels)", choices=tuple(RESNET_LAYERS))
    backbone_norm: str = setting("auto", "backbone normalization: frozen (FrozenBatchNorm), batch (BatchNorm2d) "
                                 "or auto (frozen with a pretrained backbone, else batch)", choices=BACKBONE_NORMS)
    cameras: tuple[str, ...] = setting(("top",), "cameras (pixels)")
    image_size: tuple[int, int] = setting((120, 160), "(H, W) the backbone sees (pixels; images of another size "
                                          "are resized, bilinear and antialiased)", metavar="HxW")
    env_state_dim: int | None = setting(None, "size of ('observation', 'env_state') (state mode)",
                                        default_text="the stats', else 7")
    pretrained_backbone: str | None = setting(None, "local torchvision ResNet state dict (.pt; never downloaded)")
    task: str | None = setting(None, "the task the policy is trained for (checked by load_policy(..., task=...))")

    def __post_init__(self) -> None:
        _check_choice("obs", self.obs, OBS_MODES)
        _check_choice("backbone", self.backbone, tuple(RESNET_LAYERS))
        _check_choice("backbone_norm", self.backbone_norm, BACKBONE_NORMS)
        if self.dec_layers is None:  # older callers' "the preset's default"
            self._set("dec_layers", field_default(type(self), "dec_layers"))
        for name in self._POSITIVE:
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if self.d_model % self.nheads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by nheads ({self.nheads})")
        if self.obs == "pixels" and self.d_model % 4:
            raise ValueError(f"d_model must be divisible by 4 in pixel mode (2D sine embedding), got {self.d_model}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        self._check_preset()
        image_size = tuple(int(s) for s in self.image_size)
        if len(image_size) != 2 or min(image_size) < 16:
            raise ValueError(f"image_size must be (H, W) with H, W >= 16, got {image_size}")
        self._set("image_size", image_size)
        self._set("cameras", tuple(self.cameras))
        if self.obs == "pixels" and not self.cameras:
            raise ValueError("cameras must name at least one camera when obs='pixels'")
        if self.env_state_dim is not None:
            self._set("env_state_dim", int(self.env_state_dim))

    def _set(self, name: str, value) -> None:
        object.__setattr__(self, name, value)

    def _check_preset(self) -> None:
        """The preset's own checks (after the shared ones)."""

    def _resolve_preset(self) -> dict:
        """The preset's derived settings made explicit (see :meth:`resolved`)."""
        return {}

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, settings: Mapping[str, Any], *, stored: bool = False, caller: str | None = None) -> PolicyConfig:
        """``cls(**settings)`` where ``settings`` may hold another preset's settings: dropped when ``stored`` (a
        checkpoint's config) or when equal to that preset's default, else a ``ValueError`` naming the preset. An
        unknown name is a ``TypeError`` (``caller() got an unexpected keyword argument ...``)."""
        own = {f.name for f in fields(cls)}
        kept = {}
        for name, value in settings.items():
            if name in own:
                kept[name] = value
                continue
            owner = next((c for c in POLICY_CONFIGS.values() if name in c.__dataclass_fields__), None)
            if owner is None:
                raise TypeError(f"{caller or cls.__name__ + '()'} got an unexpected keyword argument {name!r}")
            if not stored and value != field_default(owner, name):
                raise ValueError(f"{name}={value!r} is a setting of the {owner.preset!r} preset; preset "
                                 f"{cls.preset!r} has no such setting")
        return cls(**kept)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicyConfig:
        """The config of a dict (:meth:`to_dict`, or a checkpoint's ``config``: another preset's settings in it
        are dropped); its ``"preset"`` picks the class (default: this class's, else ``"sril"``).

        Examples:
            >>> cfg = PolicyConfig.from_dict({"preset": "sril", "chunk_size": 5, "latent_dim": 8})
            >>> type(cfg).__name__, cfg.chunk_size
            ('SRILConfig', 5)
        """
        d = dict(d)
        target = config_class(d.pop("preset", cls.preset or "sril"))
        if cls.preset is not None and target is not cls:
            raise ValueError(f"{cls.__name__}.from_dict: the dict is preset {target.preset!r}, not {cls.preset!r}")
        return target.build(d, stored=True, caller=f"{target.__name__}.from_dict()")

    def replace(self, **changes) -> PolicyConfig:
        """A copy with ``changes`` (another preset's settings as in :meth:`build`), checked again."""
        return type(self).build({**self.settings(), **changes}, caller=f"{type(self).__name__}.replace()")

    # ------------------------------------------------------------------ views
    def settings(self) -> dict:
        """The fields as keyword arguments (``type(cfg)(**cfg.settings()) == cfg``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def to_dict(self) -> dict:
        """``{"preset": ..., **fields}`` with lists for tuples (JSON); :meth:`from_dict` reads it back."""
        return {"preset": self.preset, **{k: list(v) if isinstance(v, tuple) else v for k, v in self.settings().items()}}

    def resolved(self) -> PolicyConfig:
        """The config with its derived settings made explicit: ``ff_dim`` (``4 * d_model`` when unset or 0),
        ``backbone_norm`` (``auto``: ``frozen`` with a pretrained backbone, else ``batch``), ``env_state_dim``
        (7, one free-joint object) and the preset's (diffusion: ``inference_steps``)."""
        changes = {}
        if not self.ff_dim:
            changes["ff_dim"] = 4 * self.d_model
        if self.backbone_norm == "auto":
            changes["backbone_norm"] = "frozen" if self.pretrained_backbone is not None else "batch"
        if self.env_state_dim is None:
            changes["env_state_dim"] = 7
        changes.update(self._resolve_preset())
        return dataclasses.replace(self, **changes) if changes else self

    def checkpoint_dict(self) -> dict:
        """``policy.config``, the checkpoint's ``config``: the resolved settings in the order (and with the keys)
        checkpoints have always had, ACT's ``latent_dim``/``kl_weight`` included for every preset;
        ``pretrained_backbone`` is left out (its weights are in the state dict).

        Examples:
            >>> list(SRILConfig().checkpoint_dict())[-5:], SRILConfig().checkpoint_dict()["kl_weight"]
            (['env_state_dim', 'task', 'hidden_inputs', 'loss', 'cvae'], 10.0)
        """
        cfg = self.resolved()
        out = {"preset": self.preset}
        for name in _CHECKPOINT_KEYS:
            value = getattr(cfg, name) if hasattr(cfg, name) else field_default(ACTConfig, name)
            out[name] = list(value) if isinstance(value, tuple) else value
        for f in fields(cfg):
            if f.name not in out and f.name != "pretrained_backbone":
                out[f.name] = getattr(cfg, f.name)
        return out


def register_policy_config(name: str):
    """Class decorator: ``cls`` is the config of preset ``name`` (``cls.preset``, :data:`POLICY_CONFIGS`)."""
    _check_choice("preset", name, PRESETS)

    def register(cls: type[PolicyConfig]) -> type[PolicyConfig]:
        cls.preset = name
        POLICY_CONFIGS[name] = cls
        return cls

    return register


def config_class(preset: str) -> type[PolicyConfig]:
    """The config class of ``preset`` (``ValueError`` for an unknown one)."""
    _check_choice("preset", preset, PRESETS)
    if preset not in POLICY_CONFIGS:
        raise ValueError(f"preset {preset!r} has no registered config")
    return POLICY_CONFIGS[preset]


def preset_settings(preset: str, settings: Mapping[str, Any]) -> dict:
    """``settings`` less the other presets' settings that ``preset`` lacks (a dict meant for several presets,
    such as a bench's shared one, or a stored one); names no preset has are kept (the config refuses them).

    Examples:
        >>> preset_settings("sril", {"nheads": 4, "kl_weight": 5.0, "sampler": "ddim"})
        {'nheads': 4}
    """
    own = config_class(preset).__dataclass_fields__
    return {k: v for k, v in settings.items()
            if k in own or not any(k in c.__dataclass_fields__ for c in POLICY_CONFIGS.values())}


def policy_config(preset: str = "sril", **settings) -> PolicyConfig:
    """The checked config of ``preset`` with ``settings`` (another preset's: see the module's docstring).

    Examples:
        >>> policy_config("diffusion", d_model=32, nheads=4).resolved().inference_steps
        10
    """
    return config_class(preset).build(settings, caller="policy_config()")


#: the inputs of the ``sril`` network that ``SRILConfig.hidden_inputs`` can hide
HIDEABLE_INPUTS = ("qvel", "eeft", "last_action")
#: the chunk losses of the ``sril`` preset
SRIL_LOSSES = ("mse", "l1")


@register_policy_config("sril")
@dataclass(frozen=True, kw_only=True)
class SRILConfig(PolicyConfig):
    """The ``sril`` preset (pattern-augmented: 28-dim chunks of positions and velocities, masked MSE).

    ``hidden_inputs``, ``loss`` and ``cvae`` change one factor of it at a time (the paper's network against
    ACT's): a hidden input is zeroed after normalization, so the network sees a constant where it was;
    ``loss="l1"`` is ACT's std-scaled L1 in place of the paper's MSE (eq. 12); ``cvae=True`` adds ACT's CVAE, a
    latent token whose posterior an encoder over [CLS, qpos, target chunk] gives in training (z = 0 at
    inference) and its KL term, with ACT's ``latent_dim`` (32) and ``kl_weight`` (10).

    Examples:
        >>> SRILConfig(hidden_inputs=["last_action"], loss="l1").hidden_inputs
        ('last_action',)
        >>> SRILConfig(hidden_inputs=("qpos",))
        Traceback (most recent call last):
        ...
        ValueError: hidden_inputs: 'qpos' is not an input the sril network can hide; expected some of ('qvel', 'eeft', 'last_action')
    """

    hidden_inputs: tuple[str, ...] = setting((), "sril preset: inputs the network does not see (zeroed after "
                                             "normalization), some of qvel, eeft, last_action", default_text="none",
                                             metavar="INPUT")
    loss: str = setting("mse", "sril preset: chunk loss, mse (the paper's eq. 12) or l1 (ACT's)", choices=SRIL_LOSSES)
    cvae: bool = setting(False, "sril preset: add ACT's CVAE (a latent token, its posterior encoder in training, "
                         "z = 0 at inference; KL weight 10)")

    def _check_preset(self) -> None:
        hidden = tuple(self.hidden_inputs)
        for name in hidden:
            if name not in HIDEABLE_INPUTS:
                raise ValueError(f"hidden_inputs: {name!r} is not an input the sril network can hide; expected some "
                                 f"of {HIDEABLE_INPUTS}")
        if len(set(hidden)) != len(hidden):
            raise ValueError(f"hidden_inputs must be distinct, got {list(hidden)}")
        self._set("hidden_inputs", hidden)
        _check_choice("loss", self.loss, SRIL_LOSSES)
        if not isinstance(self.cvae, bool):
            raise ValueError(f"cvae must be True or False, got {self.cvae!r}")


@register_policy_config("act")
@dataclass(frozen=True, kw_only=True)
class ACTConfig(PolicyConfig):
    """The ``act`` preset (ACT: 14-dim chunks, CVAE, masked L1 + ``kl_weight`` KL)."""

    _POSITIVE: ClassVar[tuple[str, ...]] = PolicyConfig._POSITIVE + ("latent_dim",)

    latent_dim: int = setting(32, "ACT's CVAE latent size")
    kl_weight: float = setting(10.0, "act preset KL weight")

    def _check_preset(self) -> None:
        if self.kl_weight < 0:
            raise ValueError(f"kl_weight must be >= 0, got {self.kl_weight}")


def check_diffusion_settings(*, d_model: int, diffusion_steps: int, inference_steps: int | None, sampler: str,
                             beta_schedule: str, clip_sample: float | None) -> dict:
    """The checked, resolved diffusion settings (``inference_steps`` default, ``clip_sample`` a float)."""
    _check_choice("sampler", sampler, SAMPLERS)
    _check_choice("beta_schedule", beta_schedule, BETA_SCHEDULES)
    if not _is_int(diffusion_steps) or diffusion_steps < 2:
        raise ValueError(f"diffusion_steps must be an int >= 2, got {diffusion_steps!r}")
    if inference_steps is None:
        inference_steps = min(DEFAULT_INFERENCE_STEPS, diffusion_steps)
    if not _is_int(inference_steps) or not 1 <= inference_steps <= diffusion_steps:
        raise ValueError(
            f"inference_steps must be an int in [1, diffusion_steps={diffusion_steps}], got {inference_steps!r}"
        )
    if clip_sample is not None:
        if isinstance(clip_sample, bool) or not isinstance(clip_sample, (int, float)) or not clip_sample > 0:
            raise ValueError(f"clip_sample must be a float > 0 or None, got {clip_sample!r}")
        clip_sample = float(clip_sample)
    if d_model % 2:
        raise ValueError(f"d_model must be even for preset='diffusion' (sinusoidal timestep embedding), got {d_model}")
    return dict(diffusion_steps=diffusion_steps, inference_steps=inference_steps, sampler=sampler,
                beta_schedule=beta_schedule, clip_sample=clip_sample)


@register_policy_config("diffusion")
@dataclass(frozen=True, kw_only=True)
class DiffusionConfig(PolicyConfig):
    """The ``diffusion`` preset (Diffusion Policy: the ``sril`` observation encoder, a transformer denoiser of
    ``dec_layers`` pre-norm layers; :mod:`sril_trl.modules.diffusion`)."""

    dec_layers: int = setting(4, "decoder layers")
    diffusion_steps: int = setting(100, "training timesteps T of the DDPM forward process (Chi et al.: 100)")
    inference_steps: int | None = setting(
        None, "diffusion preset: denoising steps per policy call, in [1, T]; T runs the full DDPM chain (timesteps "
        "T // S apart, from 0)", default_text=f"{DEFAULT_INFERENCE_STEPS}")
    sampler: str = setting("ddpm", "diffusion preset: reverse-chain sampler: ddpm (ancestral, each step samples the "
                           "DDPM posterior) or ddim (deterministic, eta = 0)", choices=SAMPLERS)
    beta_schedule: str = setting("squaredcos_cap_v2", "noise schedule: squaredcos_cap_v2 (cosine, Chi et al.'s) or "
                                 "linear (DDPM's 1e-4 .. 0.02)", choices=BETA_SCHEDULES)
    clip_sample: float | None = setting(
        6.0, "clip of the predicted clean chunk at each step, in normalized (std) units (the recorded demos reach "
        "|z| = 5.0); None disables it")

    def _check_preset(self) -> None:
        self._set("clip_sample", self._diffusion()["clip_sample"])

    def _diffusion(self) -> dict:
        return check_diffusion_settings(
            d_model=self.d_model, diffusion_steps=self.diffusion_steps, inference_steps=self.inference_steps,
            sampler=self.sampler, beta_schedule=self.beta_schedule, clip_sample=self.clip_sample)

    def _resolve_preset(self) -> dict:
        return {"inference_steps": self._diffusion()["inference_steps"]} if self.inference_steps is None else {}
