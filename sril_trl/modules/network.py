"""The network of the chunking policies: :class:`ChunkTransformer` (observation tensors in, physical chunk out).

Tokens: ``sril`` (and ``diffusion``'s encoder) one MLP token of the state concat(qpos, qvel, eeft) (30), one of the
previous action ``last_action`` (after a CVAE latent token with ``SRILConfig.cvae``); ``act`` the CVAE latent z
and qpos (in training a CVAE encoder over [CLS, qpos, action chunk] gives mu/log_var); then the image tokens (``obs="pixels"``, a ResNet per camera with a 2D sine
embedding) or one ``env_state`` token (``obs="state"``). A transformer encoder, and a decoder with K learned
queries (one pass per chunk). Inputs and outputs are standardized with the training stats (buffers).
:func:`~sril_trl.modules.make_policy` builds it inside a :class:`~sril_trl.modules.ChunkPolicy`.

Examples:
    >>> import torch
    >>> from sril_trl.modules.normalization import identity_stats
    >>> dims = {("observation", n): d for n, d in [("qpos", 14), ("env_state", 7)]} | {"action": 14}
    >>> net = ChunkTransformer("act", "state", chunk_size=3, d_model=16, nheads=2, enc_layers=1, dec_layers=1,
    ...     ff_dim=32, dropout=0.0, backbone="resnet18", backbone_norm="batch", cameras=("top",),
    ...     image_size=(120, 160), latent_dim=4, env_state_dim=7, stats=identity_stats(dims)).eval()
    >>> net(torch.zeros(2, 14), torch.zeros(2, 7))[0].shape
    torch.Size([2, 3, 14])
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from sril_trl import keys
from sril_trl.modules.backbone import IMAGENET_MEAN, IMAGENET_STD, ResNetBackbone, sine_position_embedding_2d

__all__ = ["ChunkTransformer"]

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
    returns ``(chunk [*B, K, C], mu, log_var)``; mu/log_var are ``None`` unless a network with the CVAE
    (the ``act`` preset, or ``sril`` with ``cvae``) is in training mode with a ``target`` chunk (physical
    units, for its CVAE encoder).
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
        hidden_inputs: Sequence[str] = (),
        cvae: bool = False,
    ) -> None:
        super().__init__()
        self.preset, self.obs = preset, obs
        self.hidden_inputs = tuple(hidden_inputs)  # zeroed after normalization (SRILConfig.hidden_inputs)
        self.chunk_size, self.d_model = chunk_size, d_model
        self.cameras, self.image_size = tuple(cameras), tuple(image_size)
        self.latent_dim = latent_dim
        #: ACT's CVAE (always for ``act``; ``SRILConfig.cvae`` for ``sril``): a latent token z, its posterior
        #: q(z | qpos, chunk) in training
        self.cvae = preset == "act" or bool(cvae)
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
            if self.cvae:
                self.latent_out_proj = nn.Linear(latent_dim, d_model)
                n_tokens += 1
        else:
            self.latent_out_proj = nn.Linear(latent_dim, d_model)
            self.qpos_proj = nn.Linear(keys.ACTION_DIM, d_model)
            n_tokens = 2
        # (the modules are created in this order so that an act policy's parameters, and with them its seeded
        # initial weights and a checkpoint's optimizer state, keep the order they always had)
        if self.cvae:
            # CVAE encoder over [CLS, qpos, a_0 .. a_{K-1}] (training only)
            self.cls_embed = nn.Embedding(1, d_model)
            self.cvae_qpos_proj = nn.Linear(keys.ACTION_DIM, d_model)
            self.cvae_action_proj = nn.Linear(self.chunk_dim, d_model)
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
            if name in self.hidden_inputs:
                x[name] = torch.zeros_like(x[name])
        mu = log_var = None
        tokens = []
        if self.cvae:  # the latent token first (ACT's order)
            if self.training and target is not None:
                z, mu, log_var = self._cvae(x["qpos"], target, is_pad, n)
            elif latent is not None:
                z = latent.reshape(n, self.latent_dim).to(x["qpos"])
            else:
                z = x["qpos"].new_zeros(n, self.latent_dim)
            tokens.append(self.latent_out_proj(z))
        if self.preset != "act":
            tokens += [self.state_proj(torch.cat([x["qpos"], x["qvel"], x["eeft"]], -1)),
                       self.last_action_proj(x["last_action"])]
        else:
            tokens.append(self.qpos_proj(x["qpos"]))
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
