"""Chunking transformer policies (paper eq. 9-12): the ``sril`` and ``act`` presets.

(The ``diffusion`` preset, a Diffusion Policy baseline, reuses the ``sril`` observation encoder; its
denoiser is this decoder with pre-norm GELU layers over the noisy actions: :mod:`sril_trl.modules.diffusion`.)

A :class:`ChunkPolicy` is a TensorDictModule reading observation keys and writing the action chunk
``("vla_action", "chunk")`` ``[*B, K, C]`` in physical units (normalization is inside the module).

* ``sril`` ("pattern-augmented", C = 28 = 14 positions + 14 velocities): tokens = one MLP token of
  the state concat(qpos, qvel, eeft) (30), one token of the previous action ``last_action``, then the
  image tokens (``obs="pixels"``) or one ``env_state`` token (``obs="state"``); a transformer encoder;
  a decoder with K learned queries (one pass per chunk, non-autoregressive). Trained with masked MSE.
* ``act`` (the ACT baseline, C = 14): tokens = CVAE latent z, qpos, then image tokens or
  ``env_state``; during training a CVAE encoder over [CLS, qpos, action chunk] gives mu/log_var and a
  sampled z; in eval mode z = 0. Trained with masked L1 + kl_weight * KL.

In ``obs="state"`` mode the object poses ``env_state`` stand in for the images (fast CPU runs).
torchrl's :class:`~torchrl.modules.models.ACTModel` is not used: its decoder memory is fixed to
[obs token, z token] (no image tokens, no observation encoder, no padding mask in its CVAE).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from sril_trl.modules import make_policy
    >>> policy = make_policy("sril", obs="state", chunk_size=5, d_model=32, nheads=4,
    ...                      enc_layers=1, env_state_dim=7).eval()
    >>> td = TensorDict({"observation": {"qpos": torch.zeros(2, 14), "qvel": torch.zeros(2, 14),
    ...     "eeft": torch.zeros(2, 2), "env_state": torch.zeros(2, 7),
    ...     "last_action": torch.zeros(2, 14)}}, batch_size=[2])
    >>> policy(td)["vla_action", "chunk"].shape
    torch.Size([2, 5, 28])
"""
from __future__ import annotations

import dataclasses
import logging
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

from sril_trl import keys
from sril_trl.modules.config import OBS_MODES, PAPER_CONFIG, PRESETS, PolicyConfig, config_class
from sril_trl.modules.network import _DIMS, _KEY_OF, ChunkTransformer, _input_names
from sril_trl.modules.normalization import identity_stats

__all__ = ["ChunkTransformer", "ChunkPolicy", "MissingKeyError", "make_policy", "PAPER_CONFIG", "PRESETS", "OBS_MODES"]

logger = logging.getLogger(__name__)

class MissingKeyError(KeyError):
    """A KeyError whose message prints as written (KeyError quotes its message)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class ChunkPolicy(TensorDictModule):
    """A chunking policy: reads :attr:`in_keys` (observations), writes ``("vla_action", "chunk")``.

    Attributes: ``chunk_size`` (K), ``action_dim`` (14 executed position dims), ``chunk_dim``
    (28 for ``sril``, 14 for ``act``), ``action_std`` ([14] training-set std of the position
    actions), ``task``, ``preset``, ``obs``, ``config`` (the checkpoint's dict:
    ``make_policy(**config, stats=...)`` rebuilds it), ``policy_config`` (the same as a typed
    :class:`~sril_trl.modules.config.PolicyConfig`) and ``stats``.

    The ``act`` preset (and ``sril`` with ``cvae``), in training mode, also reads the target chunk at
    ``("vla_action", "chunk")`` and the ``"action_is_pad"`` mask (for its CVAE encoder) and writes ``"mu"`` and
    ``"log_var"``; in eval mode it only reads :attr:`in_keys` (z = 0).
    """

    def __init__(self, net: ChunkTransformer, *, config: dict, stats: TensorDictBase,
                 task: str | None = None) -> None:
        in_keys = [_KEY_OF[n] for n in net.input_names]
        if net.obs == "pixels":
            in_keys += [keys.image_key(cam) for cam in net.cameras]
        super().__init__(net, in_keys=in_keys, out_keys=[keys.ACTION_CHUNK_KEY])
        self.preset, self.obs, self.task = net.preset, net.obs, task
        self.chunk_size, self.chunk_dim, self.action_dim = net.chunk_size, net.chunk_dim, keys.ACTION_DIM
        self.config = dict(config)
        self.stats = stats

    @property
    def policy_config(self) -> PolicyConfig:
        """:attr:`config` as the preset's typed config (resolved: every derived setting explicit)."""
        return PolicyConfig.from_dict(self.config)

    @property
    def action_std(self) -> torch.Tensor:
        return self.module.norm["chunk"].std[: keys.ACTION_DIM]

    def _missing(self, key: NestedKey, tensordict: TensorDictBase) -> KeyError:
        if key[:2] == tuple(keys.IMAGE_KEY):
            what = (f"uint8 [*B, 3, H, W] images (a pixel policy needs images: was the data or env "
                    f"made with obs='state', or without camera {key[-1]!r}?)")
        else:
            what = "a float tensor"
        obs = tensordict.get(keys.OBSERVATION_KEY, None)
        present = [] if not isinstance(obs, TensorDictBase) else sorted(
            str((keys.OBSERVATION_KEY, *((k,) if isinstance(k, str) else k))) for k in obs.keys(True, True))
        return MissingKeyError(
            f"ChunkPolicy(preset={self.preset!r}, obs={self.obs!r}) reads {key} ({what}) but the input "
            f"tensordict has no such entry; its observations are {present}"
        )

    def inputs(self, tensordict: TensorDictBase) -> list[torch.Tensor]:
        """The :attr:`in_keys` entries of ``tensordict`` in order (a clear error names a missing one)."""
        inputs = []
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise self._missing(key, tensordict)
            inputs.append(value)
        return inputs

    @torch.no_grad()
    def sample_chunks(self, tensordict: TensorDictBase, samples: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """``samples`` chunks per row of ``tensordict`` ``[B]``, ``[samples, B, K, C]``: the ``act``
        preset decodes latents ``z ~ N(0, I)`` of its CVAE prior (at inference ACT uses ``z = 0``).
        A proxy policy's spread for entropy-guided demo acceleration.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> policy = make_policy("act", chunk_size=4, d_model=16, nheads=2, enc_layers=1).eval()
            >>> td = TensorDict({"observation": {"qpos": torch.zeros(3, 14), "env_state": torch.zeros(3, 7)}}, [3])
            >>> policy.sample_chunks(td, 5, torch.Generator().manual_seed(0)).shape
            torch.Size([5, 3, 4, 14])
        """
        if self.preset != "act":
            raise ValueError(f"sample_chunks needs the 'act' preset (a CVAE latent to sample), not {self.preset!r}")
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        b = tensordict.shape[0]
        inputs = [x.unsqueeze(0).expand(samples, *x.shape).reshape(samples * b, *x.shape[1:])
                  for x in self.inputs(tensordict)]
        z = torch.randn(samples * b, self.module.latent_dim, generator=generator)
        chunk, _, _ = self.module(*inputs, latent=z)
        return chunk.reshape(samples, b, self.chunk_size, self.chunk_dim)

    def forward(self, tensordict: TensorDictBase, *args, tensordict_out=None, **kwargs) -> TensorDictBase:
        inputs = self.inputs(tensordict)
        target = is_pad = None
        if self.module.cvae and self.training:
            target = tensordict.get(keys.ACTION_CHUNK_KEY, None)
            is_pad = tensordict.get(keys.ACTION_IS_PAD_KEY, None)
        chunk, mu, log_var = self.module(*inputs, target=target, is_pad=is_pad)
        out = tensordict if tensordict_out is None else tensordict_out
        out.set(keys.ACTION_CHUNK_KEY, chunk)
        if mu is not None:
            out.set("mu", mu)
            out.set("log_var", log_var)
        return out


class PresetEntry(NamedTuple):
    """A policy preset built by another module: its network and policy classes (the network also takes the
    preset config's own settings, :meth:`~sril_trl.modules.config.PolicyConfig.checkpoint_dict`)."""

    net_cls: type
    policy_cls: type


#: presets registered by the modules that define them (``register_preset``; ``diffusion`` registers itself
#: when ``sril_trl.modules`` is imported): this module never imports them
PRESET_REGISTRY: dict[str, PresetEntry] = {}


def register_preset(name: str, net_cls: type, policy_cls: type) -> None:
    """Make ``make_policy(name, ...)`` build ``policy_cls(net_cls(...))`` (its settings: the config class
    registered for ``name``, :func:`~sril_trl.modules.config.register_policy_config`)."""
    if name not in PRESETS:
        raise ValueError(f"preset {name!r} is not one of {PRESETS}")
    PRESET_REGISTRY[name] = PresetEntry(net_cls, policy_cls)


def _as_config(preset: str | PolicyConfig, settings: dict) -> PolicyConfig:
    """The checked config of ``make_policy``'s arguments (``settings`` override a given config's)."""
    if isinstance(preset, PolicyConfig):
        if type(preset) is PolicyConfig:
            raise ValueError("make_policy needs a preset's config (SRILConfig, ACTConfig, DiffusionConfig), "
                             "not the PolicyConfig base")
        return type(preset).build({**preset.settings(), **settings}, caller="make_policy()") if settings else preset
    return config_class(preset).build(settings, caller="make_policy()")


def _checked_stats(cfg: PolicyConfig, stats: TensorDictBase | dict | None) -> tuple[PolicyConfig, TensorDictBase]:
    """``cfg`` with its ``env_state_dim`` (from ``stats``, else the config's, else 7) and the stats the
    policy normalizes with (the entries its preset and obs mode need, checked; identity when none)."""
    preset, obs = cfg.preset, cfg.obs
    env_state_dim = cfg.env_state_dim
    if stats is not None and not isinstance(stats, TensorDictBase):
        stats = TensorDict(stats)
    if stats is not None and stats.get(keys.ENV_STATE, None) is not None:
        stats_dim = stats[(*keys.ENV_STATE, "mean")].shape[-1]
        if env_state_dim is not None and env_state_dim != stats_dim:
            raise ValueError(f"env_state_dim={env_state_dim} but the stats have {stats_dim} env_state dims")
        env_state_dim = stats_dim
    cfg = dataclasses.replace(cfg, env_state_dim=7 if env_state_dim is None else int(env_state_dim)).resolved()
    targets = [keys.ACTION_KEY, keys.ACTION_QVEL] if preset == "sril" else [keys.ACTION_KEY]
    dims = {_KEY_OF[n]: dict(_DIMS, env_state=cfg.env_state_dim)[n] for n in _input_names(preset, obs)}
    dims.update({t: keys.ACTION_DIM for t in targets})
    if stats is None:
        logger.debug("make_policy: no stats given, inputs and outputs are not normalized")
        stats = identity_stats(dims)
    for key, dim in dims.items():
        if stats.get(key, None) is None:
            raise KeyError(f"stats have no entry for {key!r} (needed by preset={preset!r}, obs={obs!r})")
        if stats.get((*((key,) if isinstance(key, str) else key), "mean")).shape != (dim,):
            raise ValueError(f"stats[{key!r}] must have {dim} dims")
    return cfg, stats.select(*dims.keys()).clone()


def make_policy(preset: str | PolicyConfig = "sril", *, stats: TensorDictBase | dict | None = None,
                **settings) -> ChunkPolicy:
    """Build a :class:`ChunkPolicy` (``make_policy(preset, **PAPER_CONFIG)`` gives the paper's sizes).

    Args:
        preset: ``"sril"`` (28-dim chunks: positions + velocities, MSE), ``"act"`` (14-dim, CVAE) or
            ``"diffusion"`` (14-dim, Diffusion Policy: :class:`~sril_trl.modules.diffusion.DiffusionPolicy`),
            or a preset's config (:class:`~sril_trl.modules.config.SRILConfig`, ``ACTConfig``,
            ``DiffusionConfig``).
        stats: normalization stats from :func:`~sril_trl.modules.compute_stats` (default: none, i.e.
            mean 0 / std 1 -- fine for tests, not for training); they also give ``env_state_dim``.
        settings: the preset config's fields (overriding a given config's), each documented with its default
            in :mod:`sril_trl.modules.config`: ``obs``, ``chunk_size``, ``d_model``, ``nheads``, ``enc_layers``,
            ``dec_layers``, ``ff_dim``, ``dropout``, ``backbone``, ``backbone_norm``, ``cameras``,
            ``image_size``, ``env_state_dim``, ``pretrained_backbone``, ``task``; ``act``: ``latent_dim``,
            ``kl_weight``; ``diffusion``: ``diffusion_steps``, ``inference_steps``, ``sampler``,
            ``beta_schedule``, ``clip_sample``. Another preset's setting is a ``ValueError`` unless it has that
            preset's default (``make_policy(**policy.config)`` rebuilds any policy).

    The policy's ``config`` is the resolved config's
    :meth:`~sril_trl.modules.config.PolicyConfig.checkpoint_dict`, ``policy_config`` the typed one.

    Examples:
        >>> from sril_trl.modules.config import ACTConfig
        >>> policy = make_policy(ACTConfig(chunk_size=4, d_model=16, nheads=2, enc_layers=1), kl_weight=5.0)
        >>> policy.config["kl_weight"], policy.policy_config.chunk_size, type(policy.policy_config).__name__
        (5.0, 4, 'ACTConfig')
        >>> make_policy("sril", d_model=16, nheads=2, kl_weight=5.0)
        Traceback (most recent call last):
        ...
        ValueError: kl_weight=5.0 is a setting of the 'act' preset; preset 'sril' has no such setting
    """
    cfg = _as_config(preset, settings)
    preset = cfg.preset
    if preset not in ("sril", "act") and preset not in PRESET_REGISTRY:
        raise ValueError(f"preset {preset!r} is not registered (import sril_trl.modules to register it)")
    cfg, stats = _checked_stats(cfg, stats)
    config = cfg.checkpoint_dict()
    net_cls, policy_cls = ChunkTransformer, ChunkPolicy
    if preset in PRESET_REGISTRY:  # presets defined in other modules (diffusion), registered on import
        net_cls, policy_cls = PRESET_REGISTRY[preset]
    net_kwargs = {k: v for k, v in config.items() if k not in ("preset", "obs", "kl_weight", "task", "loss")}
    net_kwargs.update(cameras=tuple(cfg.cameras), image_size=tuple(cfg.image_size))
    net = net_cls(preset, cfg.obs, **net_kwargs, stats=stats, pretrained_backbone=cfg.pretrained_backbone)
    return policy_cls(net, config=config, stats=stats, task=cfg.task)
