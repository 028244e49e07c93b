"""Diffusion Policy baseline (Chi et al., RSS 2023): the ``diffusion`` preset of ``make_policy``.

A chunk-level denoiser over normalized action chunks ``[K, 14]`` (joint positions), conditioned on
the ``sril`` preset's observation encoder (state mode: the MLP token of qpos/qvel/eeft, the
``last_action`` token and the ``env_state`` token; pixel mode: the ResNet feature tokens with their
2D sine embedding), trained with the epsilon-prediction DDPM objective (masked over
``action_is_pad``) and sampled by DDPM ancestral steps (default: 10 steps ``T // 10`` apart) or DDIM.
The policy writes
``("vla_action", "chunk")`` ``[*B, K, 14]`` in physical units like the other presets, so
:class:`~sril_trl.transforms.offload.SRILOffload` and the evaluation run it unchanged.

The denoiser is a transformer decoder (Diffusion Policy's "transformer" variant: pre-norm GELU
layers, built in place of :class:`~sril_trl.modules.ChunkTransformer`'s post-norm ACT decoder): the
K noisy actions are its tokens (a linear embedding + learned positions + the timestep embedding) and
it cross-attends to the timestep token and the encoder memory. The observation memory is encoded
once per sampling call; each denoising step runs the decoder alone. The 1D conv U-Net with FiLM was
not chosen: it halves the chunk length at each level (K must be padded to a multiple of 2^levels;
the repo trains K = 100 and tests K = 3..5), its conditioning is one global vector (image features
pooled away), and at K = 100 Chi et al.'s U-Net (channels 256/512/1024, ~65M parameters) costs ~1.8
GMAC per denoising step, ~5x a 4-layer d_model 256 decoder (~0.4 GMAC).

Sampling noise comes from the policy's generator when one is set (``policy.set_seed(seed)``: the
same seed gives the same chunks; the noise is drawn on the CPU, so also the same noise on a GPU), else
from torch's global RNG (``torch.manual_seed(seed)`` before the call fixes it). DDIM (eta = 0) is
deterministic given the initial noise; DDPM draws fresh noise at every step from the same source.

Why DDPM by default: on the same transfer-cube checkpoint (``benchmarks/diffusion_samplers.py``),
DDIM's deterministic chain misses the demonstrated chunks by 2.2x (10 steps) to 4.6x (100 steps)
the error of DDPM's stochastic one, and solves 0/20 episodes where DDPM-10 solves 14/20; with an
exact (oracle) denoiser both agree (``tests/test_diffusion.py``), so the gap is the learned
denoiser's error, which DDPM's fresh noise keeps correcting (Karras et al., 2022, sec. 4) while
DDIM's ODE carries it to the end.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from sril_trl.modules import make_policy
    >>> policy = make_policy("diffusion", chunk_size=4, d_model=16, nheads=2, enc_layers=1,
    ...                      dec_layers=1, inference_steps=5).eval()
    >>> td = TensorDict({"observation": {"qpos": torch.zeros(2, 14), "qvel": torch.zeros(2, 14),
    ...     "eeft": torch.zeros(2, 2), "env_state": torch.zeros(2, 7),
    ...     "last_action": torch.zeros(2, 14)}}, batch_size=[2])
    >>> a = policy.set_seed(0)(td.clone())["vla_action", "chunk"]
    >>> b = policy.set_seed(0)(td.clone())["vla_action", "chunk"]
    >>> a.shape, torch.equal(a, b), policy.sampler, policy.inference_steps
    (torch.Size([2, 4, 14]), True, 'ddpm', 5)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import DiffusionBCLoss

from sril_trl import keys
from sril_trl.modules.config import (  # noqa: F401  (BETA_SCHEDULES, SAMPLERS, DEFAULT_INFERENCE_STEPS: re-exported)
    BETA_SCHEDULES,
    DEFAULT_INFERENCE_STEPS,
    SAMPLERS,
    DiffusionConfig,
    check_diffusion_settings,
    field_default,
)
from sril_trl.modules.network import ChunkTransformer, _sinusoid_1d
from sril_trl.modules.policy import ChunkPolicy, register_preset

__all__ = [
    "BETA_SCHEDULES",
    "SAMPLERS",
    "NoiseScheduler",
    "DiffusionChunkNet",
    "DiffusionPolicy",
    "MaskedDiffusionLoss",
    "diffusion_config",
]



def diffusion_config(*, d_model: int, **settings) -> dict:
    """The checked, resolved settings of the ``diffusion`` preset (stored in the policy config).

    ``settings``: ``diffusion_steps``, ``inference_steps``, ``sampler``, ``beta_schedule``, ``clip_sample``,
    each defaulting to :class:`~sril_trl.modules.config.DiffusionConfig`'s (where they are documented):

    * ``diffusion_steps``: training timesteps T of the DDPM forward process (Chi et al.: 100).
    * ``inference_steps``: denoising steps S at inference, in ``[1, T]`` (default 10; ``T`` runs the
      full DDPM chain); the timesteps are ``T // S`` apart, starting at 0 (diffusers' "leading" spacing).
    * ``sampler``: ``"ddpm"`` (ancestral: each step samples the DDPM posterior ``q(x_t' | x_t, x0_pred)``
      between the chain's timesteps, fixed-small variance; with ``S < T`` this is DDIM with eta = 1) or
      ``"ddim"`` (deterministic, eta = 0).
    * ``beta_schedule``: ``"squaredcos_cap_v2"`` (Nichol & Dhariwal's cosine, Chi et al.'s choice) or
      ``"linear"`` (DDPM's 1e-4 .. 0.02).
    * ``clip_sample``: at each step the predicted clean chunk is clipped to ``[-clip, clip]`` in
      normalized (std) units -- Chi et al. clip to [-1, 1] of min/max-normalized actions; the stats here
      are mean/std, and the recorded demos reach |z| = 5.0 (transfer_cube) and 4.6 (bimanual_insertion),
      hence 6. Needed with the cosine schedule: abar_99 = 2.4e-7, so an unclipped DDPM step at t = 99
      multiplies the noise-prediction error by 2000 in x0. ``None`` disables it.

    ``d_model`` (the transformer width) must be even: sinusoidal timestep embedding.

    Examples:
        >>> diffusion_config(d_model=32)["sampler"], diffusion_config(d_model=32, sampler="ddim")["inference_steps"]
        ('ddpm', 10)
        >>> diffusion_config(d_model=32, inference_steps=0)
        Traceback (most recent call last):
        ...
        ValueError: inference_steps must be an int in [1, diffusion_steps=100], got 0
    """
    names = ("diffusion_steps", "inference_steps", "sampler", "beta_schedule", "clip_sample")
    unknown = set(settings) - set(names)
    if unknown:
        raise TypeError(f"diffusion_config() got an unexpected keyword argument {sorted(unknown)[0]!r}")
    return check_diffusion_settings(d_model=d_model, **{n: settings.get(n, field_default(DiffusionConfig, n))
                                                        for n in names})


def _betas(schedule: str, steps: int) -> torch.Tensor:
    if schedule == "linear":
        return torch.linspace(1e-4, 0.02, steps, dtype=torch.float64)

    def alpha_bar(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    return torch.tensor([min(1 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), 0.999)
                         for i in range(steps)], dtype=torch.float64)


def _randn(shape, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Standard normal noise on ``like``'s device: from ``generator`` (drawn on its device), else global."""
    if generator is None:
        return torch.randn(shape, device=like.device, dtype=like.dtype)
    return torch.randn(shape, generator=generator, device=generator.device).to(like.device, like.dtype)


class NoiseScheduler(nn.Module):
    """DDPM forward process and the DDIM / DDPM reverse steps (epsilon prediction).

    torchrl's :class:`~torchrl.modules.DiffusionActor` scheduler is not used: it has the linear
    schedule only, no DDIM, no sample clipping and no generator, and runs a flat MLP score network
    on ``cat(noisy, obs, t)`` -- hence this small one (diffusers is not a dependency). The
    conventions are diffusers' ``DDPMScheduler``/``DDIMScheduler`` with ``set_alpha_to_one=True``,
    "leading" timestep spacing and the "fixed_small" DDPM variance.

    Args:
        num_train_timesteps: T.
        beta_schedule: ``"squaredcos_cap_v2"`` or ``"linear"``.

    Examples:
        >>> s = NoiseScheduler(100)
        >>> [t for t, _ in s.timesteps(10)][:3], s.timesteps(10)[-1]
        ([90, 80, 70], (0, -10))
        >>> x0 = torch.ones(1, 3, 2); noise = torch.zeros(1, 3, 2)
        >>> torch.allclose(s.add_noise(x0, noise, torch.tensor([0])), s.alphas_cumprod[0].sqrt() * x0)
        True
    """

    def __init__(self, num_train_timesteps: int = 100, beta_schedule: str = "squaredcos_cap_v2") -> None:
        super().__init__()
        self.num_train_timesteps = int(num_train_timesteps)
        alphas_cumprod = torch.cumprod(1.0 - _betas(beta_schedule, self.num_train_timesteps), 0)
        # derived from the config: not in the state dict
        self.register_buffer("alphas_cumprod", alphas_cumprod.float(), persistent=False)
        self._alphas_cumprod = alphas_cumprod.tolist()  # float64 scalars for the reverse steps

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise`` with ``t`` of ``x0``'s leading shape."""
        abar = self.alphas_cumprod[t].reshape(*t.shape, *([1] * (x0.ndim - t.ndim)))
        return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise

    def timesteps(self, inference_steps: int) -> list[tuple[int, int]]:
        """The ``(t, t_prev)`` pairs of a reverse chain of ``inference_steps`` steps (``t_prev < 0``: clean)."""
        ratio = self.num_train_timesteps // inference_steps
        return [(i * ratio, (i - 1) * ratio) for i in reversed(range(inference_steps))]

    def step(self, eps: torch.Tensor, t: int, t_prev: int, x: torch.Tensor, *, sampler: str = "ddpm",
             clip_sample: float | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """One reverse step ``x_t -> x_{t_prev}`` given the predicted noise ``eps``."""
        abar_t = self._alphas_cumprod[t]
        abar_prev = self._alphas_cumprod[t_prev] if t_prev >= 0 else 1.0
        x0 = (x - math.sqrt(1.0 - abar_t) * eps) / math.sqrt(abar_t)
        if clip_sample is not None:
            x0 = x0.clamp(-clip_sample, clip_sample)
        if sampler == "ddim":
            eps = (x - math.sqrt(abar_t) * x0) / math.sqrt(1.0 - abar_t)  # consistent with the clipped x0
            return math.sqrt(abar_prev) * x0 + math.sqrt(1.0 - abar_prev) * eps
        beta = 1.0 - abar_t / abar_prev  # of the strided chain (= beta_t when t_prev = t - 1)
        mean = (math.sqrt(abar_prev) * beta / (1.0 - abar_t)) * x0 + (
            math.sqrt(1.0 - beta) * (1.0 - abar_prev) / (1.0 - abar_t)) * x
        if t_prev < 0:
            return mean
        variance = max(beta * (1.0 - abar_prev) / (1.0 - abar_t), 1e-20)
        return mean + math.sqrt(variance) * _randn(x.shape, x, generator)


class DiffusionChunkNet(ChunkTransformer):
    """The ``diffusion`` preset's network: observation encoder (as ``sril``) + transformer denoiser.

    ``forward(*inputs)`` (the :class:`~sril_trl.modules.ChunkTransformer` interface) samples a chunk
    ``[*B, K, 14]`` in physical units and returns ``(chunk, None, None)``. The parts:
    :meth:`encode` (once per call), :meth:`denoise` (per denoising step) and :meth:`sample`.
    Attributes ``sampler``, ``inference_steps``, ``clip_sample`` and ``generator`` (``None``: the
    global RNG) set how it samples.
    """

    # pre-norm keeps the noisy input on the residual stream (the noise prediction is mostly that
    # input); on transfer_cube demos, same budget, it cut the sampled-chunk error 2.4x (DDIM) and
    # 10x (DDPM) from ACT's post-norm ReLU layer
    decoder_layer_kwargs = {"norm_first": True, "activation": "gelu"}

    def __init__(self, preset: str, obs: str, *, diffusion_steps: int, inference_steps: int, sampler: str,
                 beta_schedule: str, clip_sample: float | None, **kwargs) -> None:
        super().__init__(preset, obs, **kwargs)
        d = self.d_model
        self.action_in_proj = nn.Linear(keys.ACTION_DIM, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.register_buffer("time_table", _sinusoid_1d(diffusion_steps, d), persistent=False)
        self.scheduler = NoiseScheduler(diffusion_steps, beta_schedule)
        self.sampler, self.inference_steps, self.clip_sample = sampler, inference_steps, clip_sample
        self.generator: torch.Generator | None = None

    def denoise(self, x: torch.Tensor, t: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """The predicted noise ``[N, K, 14]`` of normalized noisy chunks ``x`` at timesteps ``t`` [N]."""
        n, k = memory.shape[0], self.chunk_size
        if x.shape != (n, k, self.chunk_dim) or t.shape != (n,):
            raise ValueError(f"denoise expects x [N, K, C] = {[n, k, self.chunk_dim]} and t [N] = [{n}], "
                             f"got x {list(x.shape)} and t {list(t.shape)}")
        temb = self.time_mlp(self.time_table[t])
        tokens = self.action_in_proj(x) + self.queries.weight + temb[:, None]
        return self.head(self.decoder(tokens, torch.cat([temb[:, None], memory], 1)))

    def sample(self, memory: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """A normalized chunk ``[N, K, 14]`` by the reverse chain from Gaussian noise."""
        generator = self.generator if generator is None else generator
        n = memory.shape[0]
        x = _randn((n, self.chunk_size, self.chunk_dim), memory, generator)
        for t, t_prev in self.scheduler.timesteps(self.inference_steps):
            eps = self.denoise(x, torch.full((n,), t, dtype=torch.long, device=x.device), memory)
            x = self.scheduler.step(eps, t, t_prev, x, sampler=self.sampler, clip_sample=self.clip_sample,
                                    generator=generator)
        return x

    def forward(self, *inputs: torch.Tensor, target: torch.Tensor | None = None,
                is_pad: torch.Tensor | None = None):
        batch = inputs[0].shape[:-1]
        memory, _, _ = self.encode(*inputs)
        chunk = self.norm["chunk"].inverse(self.sample(memory))
        return chunk.reshape(*batch, self.chunk_size, self.chunk_dim), None, None


class DiffusionPolicy(ChunkPolicy):
    """A :class:`~sril_trl.modules.ChunkPolicy` whose chunk is sampled by a diffusion reverse chain.

    Same keys and attributes as the other presets (``chunk_dim`` 14); each call samples anew (the
    noise source: :meth:`set_seed`, else torch's global RNG). Build it with
    ``make_policy("diffusion", ...)``; train it with :func:`~sril_trl.modules.make_loss`
    (:class:`MaskedDiffusionLoss`).
    """

    @property
    def sampler(self) -> str:
        return self.module.sampler

    @property
    def inference_steps(self) -> int:
        return self.module.inference_steps

    def set_seed(self, seed: int | None) -> DiffusionPolicy:
        """Draw the sampling noise from a CPU generator seeded with ``seed`` (``None``: the global RNG).

        The generator then advances with every call: resetting the same seed repeats the same chunks.
        """
        self.module.generator = None if seed is None else torch.Generator().manual_seed(int(seed))
        return self

    def set_sampler(self, sampler: str | None = None, inference_steps: int | None = None) -> DiffusionPolicy:
        """Change the inference sampler and/or step count (no retraining; saved with the config).

        ``None`` keeps the current value.
        """
        sampler = self.sampler if sampler is None else sampler
        inference_steps = self.inference_steps if inference_steps is None else inference_steps
        cfg = diffusion_config(d_model=self.config["d_model"], diffusion_steps=self.config["diffusion_steps"],
                               inference_steps=inference_steps, sampler=sampler,
                               beta_schedule=self.config["beta_schedule"], clip_sample=self.module.clip_sample)
        self.module.sampler, self.module.inference_steps = cfg["sampler"], cfg["inference_steps"]
        self.config.update(sampler=cfg["sampler"], inference_steps=cfg["inference_steps"])
        return self


class MaskedDiffusionLoss(DiffusionBCLoss):
    """Epsilon-prediction DDPM loss of a :class:`DiffusionPolicy`, masked over ``action_is_pad``.

    Per sample: a timestep ``t ~ U{0, T-1}`` and noise ``eps ~ N(0, I)`` ``[K, 14]``; the target chunk
    (physical units) is normalized with the policy's stats, noised, and the denoiser (conditioned
    on the encoded observation, trained end to end) predicts ``eps``. Output ``"loss_diffusion_bc"``:
    the mean of ``(eps_pred - eps)^2`` over the valid (non-padded) chunk steps and the 14 dims.

    torchrl's :class:`~torchrl.objectives.DiffusionBCLoss` (whose key and output names this keeps)
    averages over every step, padded ones included, runs a flat score network on
    ``cat(noisy, obs, t)`` and so cannot train an observation encoder; its forward is replaced.

    Noise source: torch's global RNG in training mode (so resuming training restores it); in eval
    mode (validation) a generator seeded with ``eval_seed`` when eval starts after training (or at
    :meth:`reset_eval_noise`) and advancing over the batches: a validation pass over the same batches
    gives the same loss, comparable across training steps.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sril_trl.modules import make_policy, make_loss
        >>> policy = make_policy("diffusion", chunk_size=3, d_model=16, nheads=2, enc_layers=1, dec_layers=1)
        >>> obs = {k: torch.zeros(2, d) for k, d in [("qpos", 14), ("qvel", 14), ("eeft", 2),
        ...                                           ("env_state", 7), ("last_action", 14)]}
        >>> batch = TensorDict({"observation": obs, "vla_action": {"chunk": torch.zeros(2, 3, 14)},
        ...     "action_is_pad": torch.zeros(2, 3, dtype=torch.bool)}, batch_size=[2])
        >>> make_loss(policy)(batch)["loss_diffusion_bc"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys(DiffusionBCLoss._AcceptedKeys):
        action: NestedKey = keys.ACTION_CHUNK_KEY
        pad_mask: NestedKey = keys.ACTION_IS_PAD_KEY

    default_keys = _AcceptedKeys()

    def __init__(self, actor_network: DiffusionPolicy, *, eval_seed: int = 0) -> None:
        if not isinstance(getattr(actor_network, "module", None), DiffusionChunkNet):
            raise TypeError(f"MaskedDiffusionLoss needs a diffusion policy, got {type(actor_network).__name__}")
        super().__init__(actor_network, reduction="mean")
        self.eval_seed = int(eval_seed)
        self._eval_generator: torch.Generator | None = None

    @property
    def in_keys(self):
        return [*self.actor_network.in_keys, self.tensor_keys.action, self.tensor_keys.pad_mask]

    @in_keys.setter
    def in_keys(self, value):
        self._in_keys = value

    def reset_eval_noise(self) -> None:
        """Restart the eval-mode noise stream from ``eval_seed``."""
        self._eval_generator = None

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        policy = self.actor_network
        target = tensordict.get(self.tensor_keys.action, None)
        k, c = policy.chunk_size, policy.chunk_dim
        if target is None:
            raise KeyError(f"MaskedDiffusionLoss: the batch has no target chunk {self.tensor_keys.action!r}")
        if target.shape[-2:] != (k, c):
            raise ValueError(f"{self.tensor_keys.action!r} must be [*B, K, C] with K, C = {k}, {c}, "
                             f"got shape {list(target.shape)}")
        pad = tensordict.get(self.tensor_keys.pad_mask, None)
        if policy.training:
            self._eval_generator = generator = None
        else:
            if self._eval_generator is None:
                self._eval_generator = torch.Generator().manual_seed(self.eval_seed)
            generator = self._eval_generator
        with self.actor_network_params.to_module(policy, preserve_module_state=False):
            net = policy.module
            memory, _, _ = net.encode(*policy.inputs(tensordict))
            n = memory.shape[0]
            x0 = net.norm["chunk"](target.reshape(n, k, c).to(memory.dtype))
            if generator is None:
                t = torch.randint(net.scheduler.num_train_timesteps, (n,), device=x0.device)
            else:
                t = torch.randint(net.scheduler.num_train_timesteps, (n,), generator=generator).to(x0.device)
            noise = _randn(x0.shape, x0, generator)
            error = (net.denoise(net.scheduler.add_noise(x0, noise, t), t, memory) - noise).pow(2)
        mask = None if pad is None else ~pad.reshape(n, k).to(error.device)
        return TensorDict({"loss_diffusion_bc": self._reduce_loss(error, mask=mask)}, batch_size=[])


register_preset("diffusion", DiffusionChunkNet, DiffusionPolicy)
