"""The online temporal ensemble of action chunks used by :class:`~sril_trl.transforms.offload.SRILOffload`
(paper eq. 13-14): weighted sums for the executed actions and count / sum / sum-of-squares for the dispersion.

Per env and future step ``T+i`` (``i = 0..K-1``) the buffer ``[N, K, 3A+2]`` holds, along its last dim,
``S`` (A) ``= sum_k w_k a_k``, ``W`` (1) ``= sum_k w_k``, the count ``c`` (1) of covering predictions, and
``s1`` (A) ``= sum_k a_k``, ``s2`` (A) ``= sum_k a_k^2`` (unweighted: the dispersion is a plain population
std). A new prediction becomes ``k = 0`` and every older one moves from ``k`` to ``k+1``, its weight times
``exp(-m)``: ``S <- exp(-m) S + a_new``, ``W <- exp(-m) W + 1`` (one fused ``addcmul``). Each executed step
shifts the buffer by one. All in float64.

Examples:
    >>> import torch
    >>> ens = ChunkEnsemble(chunk_size=3, action_dim=2, m=0.0)
    >>> buf = ens.ensure(1, torch.device("cpu"), torch.float64, torch.full((2,), 0.5))  # 1 / (2 sigma)
    >>> buf = ens.add(buf, torch.ones(1, 3, 2, dtype=torch.float64))
    >>> buf = ens.add(ens.shift(buf, 1), 3 * torch.ones(1, 3, 2, dtype=torch.float64))
    >>> ens.mean(buf, 2)[0, :, 0].tolist()  # steps covered by both chunks average them, m = 0
    [2.0, 2.0]
    >>> cor, count = ens.cor_next(buf)  # next step: predictions 1 and 3, std 1, COR = exp(-1)
    >>> round(float(cor), 4), int(count)
    (0.3679, 2)
"""
from __future__ import annotations

import math

import torch

__all__ = ["ChunkEnsemble"]


class ChunkEnsemble:
    """Per-env ensemble buffers of :class:`~sril_trl.transforms.offload.SRILOffload` (a plain object:
    ``nn.Module`` attribute writes are slow on the per-step path).

    Args:
        chunk_size: ``K``.
        action_dim: ``A``, the ensembled (executed) dims.
        m: weight exponent, ``w_k = exp(-m k)``, ``k = 0`` the newest prediction.
        cor_dims: the dispersion averages over the first ``cor_dims`` dims (default ``A``).
        open_loop: each new chunk replaces the buffer (``act_chunk``: no ensembling).
    """

    __slots__ = ("chunk_size", "action_dim", "m", "cor_dims", "open_loop", "S", "W", "stats",
                 "buf", "zeros", "ones", "decay", "neg_weights", "one_step")

    def __init__(self, chunk_size: int, action_dim: int, m: float, *, cor_dims: int | None = None,
                 open_loop: bool = False):
        self.chunk_size, self.action_dim, self.m = chunk_size, action_dim, m
        self.cor_dims = action_dim if cor_dims is None else cor_dims
        self.open_loop = open_loop
        A = action_dim
        # the buffer's last dim: S (A) | W | c | s1 (A) | s2 (A)
        self.S, self.W, self.stats = slice(0, A), slice(A, A + 1), slice(A + 1, 3 * A + 2)
        for name in ("buf", "zeros", "ones", "decay", "neg_weights", "one_step"):
            setattr(self, name, None)

    def empty_copy(self) -> ChunkEnsemble:
        """The same settings, no buffers."""
        return ChunkEnsemble(self.chunk_size, self.action_dim, self.m, cor_dims=self.cor_dims,
                             open_loop=self.open_loop)

    def ensure(self, n_envs: int, device, dtype, dispersion_weights: torch.Tensor) -> torch.Tensor:
        """The [N, K, F] buffer on ``device``/``dtype`` (kept if it exists, else zeros) and its constants.

        ``dispersion_weights``: ``1 / (cor_dims sigma_j)`` [cor_dims], so that ``D = std @ weights``.
        """
        A, K = self.action_dim, self.chunk_size
        buf = self.buf
        if buf is not None and buf.shape[0] == n_envs and buf.device == device and buf.dtype == dtype:
            return buf
        if buf is None or buf.shape[0] != n_envs:
            buf = torch.zeros(n_envs, K, 3 * A + 2, dtype=dtype, device=device)
        else:
            buf = buf.to(device=device, dtype=dtype)
        self.buf = buf
        self.zeros = torch.zeros_like(buf)  # source of the zero tail when shifting; never written
        self.ones = torch.ones(n_envs, K, 1, dtype=dtype, device=device)
        self.decay = torch.ones(3 * A + 2, dtype=dtype, device=device)
        self.decay[: A + 1] = math.exp(-self.m)  # S and W: older predictions' weights times exp(-m)
        self.neg_weights = (-dispersion_weights).to(device=device, dtype=dtype)
        self.one_step = torch.ones(n_envs, dtype=torch.int64, device=device)
        return buf

    def add(self, buf: torch.Tensor, x: torch.Tensor, drop: int | torch.Tensor | None = None) -> torch.Tensor:
        """The buffer after adding the newest prediction ``x`` [N, K, A] (one fused update).

        ``drop``: the chunk's first ``drop`` predictions (an int, or [N]) are dropped and the rest joins at
        buffer index 0 (a chunk that arrives ``drop`` steps late; ``buf`` must already be advanced to that
        step); ``None`` adds the whole chunk.
        """
        ones = self.ones
        update = torch.cat([x, ones, ones, x, x * x], -1)
        if drop is not None:
            update = self.shift(update, drop)
        if self.open_loop:  # the newest chunk alone (the previous one is used up)
            return update
        return torch.addcmul(update, buf, self.decay)

    def mean(self, buf: torch.Tensor, n_steps: int) -> torch.Tensor:
        """The ensembled actions ``S / W`` of the next ``n_steps`` steps [N, n_steps, A] (eq. 13)."""
        return buf[:, :n_steps, self.S] / buf[:, :n_steps, self.W]

    def cor_next(self, buf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """COR [N] and number of covering predictions [N, 1] of the next step (buffer index 1, eq. 14)."""
        if self.chunk_size == 1:
            zeros = buf.new_zeros(buf.shape[0])
            return zeros, zeros.unsqueeze(-1)
        count, s1, s2 = buf[:, 1, self.stats].split([1, self.action_dim, self.action_dim], -1)
        if self.cor_dims != self.action_dim:
            s1, s2 = s1[:, : self.cor_dims], s2[:, : self.cor_dims]
        # c s2 - s1^2 = c^2 var (population; float64 sums: the cancellation error on the std is
        # ~1e-8 |a|, far below any dispersion that matters); sqrt(.) / c @ -1/(n sigma) = -D
        var_c2 = torch.addcmul(s2 * count, s1, s1, value=-1).clamp_min_(0)
        cor = torch.exp(torch.mv(var_c2.sqrt_() / count, self.neg_weights))
        return cor, count

    def covered_mean(self, buf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The ensembled actions of every buffered step [N, K, A] (0 where no prediction covers the step)
        and which steps are covered [N, K] (bool)."""
        W = buf[:, :, self.W]
        covered = W > 0
        return buf[:, :, self.S] / torch.where(covered, W, 1.0), covered.squeeze(-1)

    def cor_at(self, buf: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """COR [N] and number of covering predictions [N] of buffer step ``index`` [N] (int64) of each env;
        a step no prediction covers (or ``index >= K``) has COR 0 and count 0."""
        n, K, F = buf.shape
        inside = index < K
        row = buf.gather(1, index.clamp_max(K - 1).view(n, 1, 1).expand(n, 1, F)).squeeze(1)
        count, s1, s2 = row[:, self.stats].split([1, self.action_dim, self.action_dim], -1)
        if self.cor_dims != self.action_dim:
            s1, s2 = s1[:, : self.cor_dims], s2[:, : self.cor_dims]
        count = count.squeeze(-1) * inside
        safe = count.clamp_min(1).unsqueeze(-1)
        var_c2 = torch.addcmul(s2 * safe, s1, s1, value=-1).clamp_min_(0)
        cor = torch.exp(torch.mv(var_c2.sqrt_() / safe, self.neg_weights))
        return torch.where(count > 0, cor, 0.0), count

    def shift(self, buf: torch.Tensor, executed: int | torch.Tensor) -> torch.Tensor:
        """Advance every env's buffer by the number of steps it executed (an int, or [N])."""
        n, K, F = buf.shape
        if isinstance(executed, int):
            if executed >= K:
                return self.zeros.clone()
            return torch.cat([buf[:, executed:], self.zeros[:, :executed]], 1)
        index = torch.arange(K, device=buf.device).unsqueeze(0) + executed.unsqueeze(-1)
        valid = (index < K).unsqueeze(-1)
        shifted = buf.gather(1, index.clamp_max_(K - 1).unsqueeze(-1).expand(n, K, F))
        return shifted * valid
