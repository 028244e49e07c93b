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

import logging
import math
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from sril_trl import keys
from sril_trl.modules.backbone import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    RESNET_LAYERS,
    ResNetBackbone,
    sine_position_embedding_2d,
)
from sril_trl.modules.normalization import identity_stats

__all__ = ["ChunkTransformer", "ChunkPolicy", "MissingKeyError", "make_policy", "PAPER_CONFIG", "PRESETS", "OBS_MODES"]

logger = logging.getLogger(__name__)

PRESETS = ("sril", "act", "diffusion")
OBS_MODES = ("state", "pixels")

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

#: observation dims of the fixed-size inputs (env_state is task dependent)
_DIMS = {"qpos": keys.ACTION_DIM, "qvel": keys.ACTION_DIM, "eeft": 2, "last_action": keys.ACTION_DIM}
_KEY_OF = {"qpos": keys.QPOS, "qvel": keys.QVEL, "eeft": keys.EEFT, "env_state": keys.ENV_STATE,
           "last_action": keys.LAST_ACTION}


def _input_names(preset: str, obs: str) -> list[str]:
    # sril and diffusion read the full state; ACT reads qpos only
    names = ["qpos"] if preset == "act" else ["qpos", "qvel", "eeft", "last_action"]
    return names + (["env_state"] if obs == "state" else [])


class _Standardize(nn.Module):
    """(x - mean) / std with the stats as buffers (saved in the state dict)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


def _sinusoid_1d(length: int, dim: int) -> torch.Tensor:
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    enc = torch.zeros(length, dim)
    enc[:, 0::2] = torch.sin(pos * div)
    enc[:, 1::2] = torch.cos(pos * div)
    return enc


def _encoder(d_model, nheads, ff_dim, dropout, layers) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d_model, nheads, ff_dim, dropout, batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ChunkTransformer(nn.Module):
    """The network of a :class:`ChunkPolicy`: raw observation tensors in, physical chunk out.

    ``forward(*inputs, target=None, is_pad=None)`` takes the inputs in :attr:`input_names` order
    (then one uint8 image per camera in pixel mode), each with the same leading batch dims, and
    returns ``(chunk [*B, K, C], mu, log_var)``; mu/log_var are ``None`` unless the ``act`` preset
    is in training mode with a ``target`` chunk (physical units, for its CVAE encoder).
    """

    #: extra ``nn.TransformerDecoderLayer`` arguments (ACT's post-norm ReLU layer here; subclasses may differ)
    decoder_layer_kwargs: dict = {}

    def __init__(
        self,
        preset: str,
        obs: str,
        *,
        chunk_size: int,
        d_model: int,
        nheads: int,
        enc_layers: int,
        dec_layers: int,
        ff_dim: int,
        dropout: float,
        backbone: str,
        backbone_norm: str,
        cameras: Sequence[str],
        image_size: tuple[int, int],
        latent_dim: int,
        env_state_dim: int,
        stats: TensorDictBase,
        pretrained_backbone: str | Path | None = None,
    ) -> None:
        super().__init__()
        self.preset, self.obs = preset, obs
        self.chunk_size, self.d_model = chunk_size, d_model
        self.cameras, self.image_size = tuple(cameras), tuple(image_size)
        self.latent_dim = latent_dim
        self.input_names = _input_names(preset, obs)
        self.dims = dict(_DIMS, env_state=env_state_dim)
        self.chunk_dim = 2 * keys.ACTION_DIM if preset == "sril" else keys.ACTION_DIM
        self.norm = nn.ModuleDict(
            {n: _Standardize(stats[_KEY_OF[n]]["mean"], stats[_KEY_OF[n]]["std"]) for n in self.input_names}
        )
        targets = [keys.ACTION_KEY, keys.ACTION_QVEL] if preset == "sril" else [keys.ACTION_KEY]
        self.norm["chunk"] = _Standardize(
            torch.cat([stats[t]["mean"] for t in targets]), torch.cat([stats[t]["std"] for t in targets])
        )

        # one-token projections; their order is the token order
        if preset != "act":
            self.state_proj = nn.Sequential(nn.Linear(30, d_model), nn.ReLU(), nn.Linear(d_model, d_model))
            self.last_action_proj = nn.Linear(keys.ACTION_DIM, d_model)
            n_tokens = 2
        else:
            self.latent_out_proj = nn.Linear(latent_dim, d_model)
            self.qpos_proj = nn.Linear(keys.ACTION_DIM, d_model)
            n_tokens = 2
            # CVAE encoder over [CLS, qpos, a_0 .. a_{K-1}] (training only)
            self.cls_embed = nn.Embedding(1, d_model)
            self.cvae_qpos_proj = nn.Linear(keys.ACTION_DIM, d_model)
            self.cvae_action_proj = nn.Linear(keys.ACTION_DIM, d_model)
            self.cvae_encoder = _encoder(d_model, nheads, ff_dim, dropout, enc_layers)
            self.register_buffer("cvae_pos", _sinusoid_1d(chunk_size + 2, d_model), persistent=False)
            self.latent_proj = nn.Linear(d_model, 2 * latent_dim)
        if obs == "state":
            self.env_state_proj = nn.Linear(env_state_dim, d_model)
            n_tokens += 1
        else:
            self.backbone = ResNetBackbone(backbone, backbone_norm, pretrained_backbone)
            self.input_proj = nn.Conv2d(ResNetBackbone.num_channels, d_model, 1)
            self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN)[:, None, None], persistent=False)
            self.register_buffer("image_std", torch.tensor(IMAGENET_STD)[:, None, None], persistent=False)
        self.token_pos = nn.Embedding(n_tokens, d_model)
        self.encoder = _encoder(d_model, nheads, ff_dim, dropout, enc_layers)
        self.queries = nn.Embedding(chunk_size, d_model)
        dec_layer = nn.TransformerDecoderLayer(d_model, nheads, ff_dim, dropout, batch_first=True,
                                               **self.decoder_layer_kwargs)
        self.decoder = nn.TransformerDecoder(dec_layer, dec_layers, norm=nn.LayerNorm(d_model))
        self.head = nn.Linear(d_model, self.chunk_dim)

    @property
    def chunk_std(self) -> torch.Tensor:
        """Training-set std of the C chunk dims (the loss scale)."""
        return self.norm["chunk"].std

    def _check(self, name: str, x: torch.Tensor, batch: torch.Size) -> None:
        if x.shape[:-1] != batch or x.shape[-1] != self.dims[name]:
            raise ValueError(
                f"{_KEY_OF[name]} must be float [*B, {self.dims[name]}] with *B = {tuple(batch)}, "
                f"got shape {tuple(x.shape)}"
            )

    def _image_tokens(self, images: Sequence[torch.Tensor], n: int) -> tuple[torch.Tensor, torch.Tensor]:
        feats = []
        for cam, img in zip(self.cameras, images):
            if img.ndim < 3 or img.shape[-3] != 3:
                raise ValueError(f"{keys.image_key(cam)} must be [*B, 3, H, W], got {tuple(img.shape)}")
            x = img.reshape(n, *img.shape[-3:])
            x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
            if tuple(x.shape[-2:]) != self.image_size:
                # per-channel affine normalization commutes with interpolation: resize first (cheaper)
                x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False, antialias=True)
            x = (x - self.image_mean) / self.image_std
            feats.append(self.input_proj(self.backbone(x)))
        feat = torch.cat(feats, -1)  # cameras side by side, as ACT does
        pos = sine_position_embedding_2d(feat.shape[-2], feat.shape[-1], self.d_model, device=feat.device)
        return feat.flatten(2).transpose(1, 2), pos.flatten(1).T

    def _cvae(self, qpos_n, target, is_pad, n):
        """ACT's CVAE posterior q(z | qpos, chunk): (z, mu, log_var)."""
        chunk_n = self.norm["chunk"](target.reshape(n, self.chunk_size, self.chunk_dim))
        tokens = torch.cat(
            [self.cls_embed.weight.expand(n, 1, -1), self.cvae_qpos_proj(qpos_n)[:, None],
             self.cvae_action_proj(chunk_n)], 1
        ) + self.cvae_pos
        pad_mask = None
        if is_pad is not None:
            pad_mask = torch.cat([is_pad.new_zeros(n, 2), is_pad.reshape(n, self.chunk_size)], 1).bool()
        cls_out = self.cvae_encoder(tokens, src_key_padding_mask=pad_mask)[:, 0]
        mu, log_var = self.latent_proj(cls_out).chunk(2, -1)
        z = mu + (0.5 * log_var).exp() * torch.randn_like(mu)
        return z, mu, log_var

    def encode(self, *inputs: torch.Tensor, target: torch.Tensor | None = None,
               is_pad: torch.Tensor | None = None, latent: torch.Tensor | None = None):
        """The encoder memory ``[N, S, d_model]`` of the inputs (N = the product of the batch dims) and
        ACT's ``(mu, log_var)`` ``[N, latent_dim]`` (``None`` unless as described in :meth:`forward`).
        ``latent`` ``[N, latent_dim]`` (``act``, not training): the CVAE latent z instead of 0."""
        n_state = len(self.input_names)
        batch = inputs[0].shape[:-1]
        n = math.prod(batch)
        x = {}
        for name, value in zip(self.input_names, inputs[:n_state]):
            self._check(name, value, batch)
            x[name] = self.norm[name](value.reshape(n, -1).float())
        mu = log_var = None
        if self.preset != "act":
            tokens = [self.state_proj(torch.cat([x["qpos"], x["qvel"], x["eeft"]], -1)),
                      self.last_action_proj(x["last_action"])]
        else:
            if self.training and target is not None:
                z, mu, log_var = self._cvae(x["qpos"], target, is_pad, n)
            elif latent is not None:
                z = latent.reshape(n, self.latent_dim).to(x["qpos"])
            else:
                z = x["qpos"].new_zeros(n, self.latent_dim)
            tokens = [self.latent_out_proj(z), self.qpos_proj(x["qpos"])]
        if self.obs == "state":
            tokens.append(self.env_state_proj(x["env_state"]))
        src = torch.stack(tokens, 1) + self.token_pos.weight
        if self.obs == "pixels":
            img_tokens, img_pos = self._image_tokens(inputs[n_state:], n)
            src = torch.cat([src, img_tokens + img_pos], 1)
        return self.encoder(src), mu, log_var

    def forward(self, *inputs: torch.Tensor, target: torch.Tensor | None = None,
                is_pad: torch.Tensor | None = None, latent: torch.Tensor | None = None):
        batch = inputs[0].shape[:-1]
        memory, mu, log_var = self.encode(*inputs, target=target, is_pad=is_pad, latent=latent)
        n = memory.shape[0]
        out = self.decoder(self.queries.weight.expand(n, -1, -1), memory)
        chunk = self.norm["chunk"].inverse(self.head(out)).reshape(*batch, self.chunk_size, self.chunk_dim)
        if mu is not None:
            mu, log_var = mu.reshape(*batch, -1), log_var.reshape(*batch, -1)
        return chunk, mu, log_var


class MissingKeyError(KeyError):
    """A KeyError whose message prints as written (KeyError quotes its message)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class ChunkPolicy(TensorDictModule):
    """A chunking policy: reads :attr:`in_keys` (observations), writes ``("vla_action", "chunk")``.

    Attributes: ``chunk_size`` (K), ``action_dim`` (14 executed position dims), ``chunk_dim``
    (28 for ``sril``, 14 for ``act``), ``action_std`` ([14] training-set std of the position
    actions), ``task``, ``preset``, ``obs``, ``config`` (``make_policy(**config, stats=...)``
    rebuilds it) and ``stats``.

    The ``act`` preset, in training mode, also reads the target chunk at ``("vla_action", "chunk")``
    and the ``"action_is_pad"`` mask (for its CVAE encoder) and writes ``"mu"`` and ``"log_var"``;
    in eval mode it only reads :attr:`in_keys` (z = 0).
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
        if self.preset == "act" and self.training:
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
    """A policy preset built by another module: ``config(**preset kwargs)`` -> the extra config entries
    (also passed to ``net_cls``), the network and the policy classes."""

    config: Callable[..., dict]
    net_cls: type
    policy_cls: type


#: presets registered by the modules that define them (``register_preset``; ``diffusion`` registers itself
#: when ``sril_trl.modules`` is imported): this module never imports them
PRESET_REGISTRY: dict[str, PresetEntry] = {}


def register_preset(name: str, config: Callable[..., dict], net_cls: type, policy_cls: type) -> None:
    """Make ``make_policy(name, ...)`` build ``policy_cls(net_cls(...))`` with ``config``'s extra settings."""
    if name not in PRESETS:
        raise ValueError(f"preset {name!r} is not one of {PRESETS}")
    PRESET_REGISTRY[name] = PresetEntry(config, net_cls, policy_cls)


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def make_policy(
    preset: str = "sril",
    *,
    obs: str = "state",
    chunk_size: int = 100,
    d_model: int = 256,
    nheads: int = 8,
    enc_layers: int = 4,
    dec_layers: int | None = None,
    ff_dim: int | None = None,
    dropout: float = 0.1,
    backbone: str = "resnet18",
    backbone_norm: str = "auto",
    cameras: Sequence[str] = ("top",),
    image_size: Sequence[int] = (120, 160),
    latent_dim: int = 32,
    kl_weight: float = 10.0,
    stats: TensorDictBase | dict | None = None,
    env_state_dim: int | None = None,
    pretrained_backbone: str | Path | None = None,
    task: str | None = None,
    diffusion_steps: int = 100,
    inference_steps: int | None = None,
    sampler: str = "ddpm",
    beta_schedule: str = "squaredcos_cap_v2",
    clip_sample: float | None = 6.0,
) -> ChunkPolicy:
    """Build a :class:`ChunkPolicy` (``make_policy(preset, **PAPER_CONFIG)`` gives the paper's sizes).

    Args:
        preset: ``"sril"`` (28-dim chunks: positions + velocities, MSE), ``"act"`` (14-dim, CVAE) or
            ``"diffusion"`` (14-dim, Diffusion Policy: :class:`~sril_trl.modules.diffusion.DiffusionPolicy`).
        obs: ``"state"`` (qpos/qvel/eeft/env_state, no images) or ``"pixels"`` (images from ``cameras``).
        chunk_size: K, actions per chunk.
        d_model, nheads, enc_layers, dec_layers, ff_dim (default 4 * d_model), dropout: transformer sizes
            (``dec_layers`` default: 1, or 4 denoiser layers for ``diffusion``).
        backbone: ``"resnet18"`` or ``"resnet34"`` (pixel mode).
        backbone_norm: ``"frozen"`` (FrozenBatchNorm), ``"batch"`` (BatchNorm2d), or ``"auto"``:
            frozen when ``pretrained_backbone`` is given, batch otherwise (training from scratch).
        image_size: (H, W) the backbone sees; images of another size are resized (bilinear, antialiased).
        latent_dim, kl_weight: ACT's CVAE latent size and KL weight (``act`` preset).
        stats: normalization stats from :func:`~sril_trl.modules.compute_stats` (default: none, i.e.
            mean 0 / std 1 -- fine for tests, not for training).
        env_state_dim: size of ``("observation", "env_state")`` (state mode); default: from ``stats``,
            else 7 (one free-joint object).
        pretrained_backbone: path of a local torchvision ResNet state dict (never downloaded).
        task: the task the policy is trained for (checked by ``load_policy(..., task=...)``).
        diffusion_steps, inference_steps, sampler, beta_schedule, clip_sample: the ``diffusion``
            preset's noise schedule and sampler, see :func:`~sril_trl.modules.diffusion.diffusion_config`.
    """
    _check_choice("preset", preset, PRESETS)
    _check_choice("obs", obs, OBS_MODES)
    _check_choice("backbone", backbone, tuple(RESNET_LAYERS))
    _check_choice("backbone_norm", backbone_norm, ("auto", "frozen", "batch"))
    if dec_layers is None:
        dec_layers = 4 if preset == "diffusion" else 1
    for name, value in dict(chunk_size=chunk_size, d_model=d_model, nheads=nheads, enc_layers=enc_layers,
                            dec_layers=dec_layers, latent_dim=latent_dim).items():
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    if d_model % nheads:
        raise ValueError(f"d_model ({d_model}) must be divisible by nheads ({nheads})")
    if obs == "pixels" and d_model % 4:
        raise ValueError(f"d_model must be divisible by 4 in pixel mode (2D sine embedding), got {d_model}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    if kl_weight < 0:
        raise ValueError(f"kl_weight must be >= 0, got {kl_weight}")
    image_size = tuple(int(s) for s in image_size)
    if len(image_size) != 2 or min(image_size) < 16:
        raise ValueError(f"image_size must be (H, W) with H, W >= 16, got {image_size}")
    cameras = tuple(cameras)
    if obs == "pixels" and not cameras:
        raise ValueError("cameras must name at least one camera when obs='pixels'")
    if backbone_norm == "auto":
        backbone_norm = "frozen" if pretrained_backbone is not None else "batch"

    if stats is not None and not isinstance(stats, TensorDictBase):
        stats = TensorDict(stats)
    if stats is not None and stats.get(keys.ENV_STATE, None) is not None:
        stats_dim = stats[(*keys.ENV_STATE, "mean")].shape[-1]
        if env_state_dim is not None and env_state_dim != stats_dim:
            raise ValueError(f"env_state_dim={env_state_dim} but the stats have {stats_dim} env_state dims")
        env_state_dim = stats_dim
    env_state_dim = 7 if env_state_dim is None else int(env_state_dim)
    targets = [keys.ACTION_KEY, keys.ACTION_QVEL] if preset == "sril" else [keys.ACTION_KEY]
    dims = {_KEY_OF[n]: dict(_DIMS, env_state=env_state_dim)[n] for n in _input_names(preset, obs)}
    dims.update({t: keys.ACTION_DIM for t in targets})
    if stats is None:
        logger.debug("make_policy: no stats given, inputs and outputs are not normalized")
        stats = identity_stats(dims)
    for key, dim in dims.items():
        if stats.get(key, None) is None:
            raise KeyError(f"stats have no entry for {key!r} (needed by preset={preset!r}, obs={obs!r})")
        if stats.get((*((key,) if isinstance(key, str) else key), "mean")).shape != (dim,):
            raise ValueError(f"stats[{key!r}] must have {dim} dims")
    stats = stats.select(*dims.keys()).clone()

    config = dict(preset=preset, obs=obs, chunk_size=chunk_size, d_model=d_model, nheads=nheads,
                  enc_layers=enc_layers, dec_layers=dec_layers, ff_dim=ff_dim or 4 * d_model,
                  dropout=dropout, backbone=backbone, backbone_norm=backbone_norm, cameras=list(cameras),
                  image_size=list(image_size), latent_dim=latent_dim, kl_weight=kl_weight,
                  env_state_dim=env_state_dim, task=task)
    net_cls, policy_cls, extra = ChunkTransformer, ChunkPolicy, {}
    if preset not in ("sril", "act") and preset not in PRESET_REGISTRY:
        raise ValueError(f"preset {preset!r} is not registered (import sril_trl.modules to register it)")
    if preset in PRESET_REGISTRY:  # presets defined in other modules (diffusion), registered on import
        entry = PRESET_REGISTRY[preset]
        extra = entry.config(
            d_model=d_model, diffusion_steps=diffusion_steps, inference_steps=inference_steps,
            sampler=sampler, beta_schedule=beta_schedule, clip_sample=clip_sample)
        config.update(extra)
        net_cls, policy_cls = entry.net_cls, entry.policy_cls
    net = net_cls(
        preset, obs, chunk_size=chunk_size, d_model=d_model, nheads=nheads, enc_layers=enc_layers,
        dec_layers=dec_layers, ff_dim=config["ff_dim"], dropout=dropout, backbone=backbone,
        backbone_norm=backbone_norm, cameras=cameras, image_size=image_size, latent_dim=latent_dim,
        env_state_dim=env_state_dim, stats=stats, pretrained_backbone=pretrained_backbone, **extra,
    )
    return policy_cls(net, config=config, stats=stats, task=task)
