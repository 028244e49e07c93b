"""SPAM downsampling (SRIL paper eq. 4-8) as a TorchRL replay-buffer transform.

The subconscious pattern awareness matrix (SPAM) scores every step of a demonstration by its
motion intention: the target joint velocities ``action_qvel`` and the gripper torques ``eeft``.
Steps of high intention (fast transit motion) are sampled sparsely, steps of low intention (slow,
precise motion) densely:

1. ``x[t] = concat(mean_n |v[n, t]|, mean_n |e[n, t]|)``; ``mode="dataset"`` averages over the
   demonstrations still running at step ``t``, ``mode="episode"`` uses each episode's own signal;
2. ``N(x)``: per-dimension min-max normalization to ``[0, 1]`` over all steps (a dimension whose
   range is at most :data:`CONSTANT_ATOL` is constant and maps to 0);
3. ``I[t] = N(x[t]) . w`` with ``w >= 0`` normalized to sum 1 (default uniform);
4. ``L[t]``: zero-phase Butterworth low-pass of ``I`` (``scipy.signal.butter`` + ``filtfilt``),
   clipped to ``[0, 1]``;
5. stride ``s[t] = floor(M * L[t]) + 1`` with ``M = fd / fm``;
6. kept indices ``k_0 = 0``, ``k_{i+1} = k_i + s[k_i]`` while ``< T``; the last step ``T - 1`` is
   always kept.

:class:`SPAMDownsample` applies this on the write path of a replay buffer (``rb.extend`` calls the
transform's inverse), so the buffer stores the downsampled ("subconscious") dataset; sampling is
left untouched.

Examples:
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> from sril_trl.transforms.spam import SPAMDownsample
    >>> data = synthetic_dataset([60, 80])
    >>> spam = SPAMDownsample().fit(data)
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), transform=spam)
    >>> _ = rb.extend(data)
    >>> len(rb) == sum(len(spam.indices(data[data["episode"] == i])) for i in (0, 1)) < 140
    True
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from scipy.signal import butter, filtfilt
from tensordict import NestedKey, TensorDict, TensorDictBase

from sril_trl import keys
from sril_trl.transforms.downsample import (
    EpisodeDownsample,
    _as_td,
    _Episode,
    _get,
    _key_json,
    kept_indices_from_stride,
)

__all__ = ["SPAMDownsample", "CONSTANT_ATOL", "kept_indices_from_stride"]

logger = logging.getLogger(__name__)

#: a signal dimension whose range (max - min) over the profile is at most this is constant (-> 0)
CONSTANT_ATOL = 1e-6
_MODES = ("dataset", "episode")


class SPAMDownsample(EpisodeDownsample):
    """Downsample whole demonstrations by their motion intention (SPAM, SRIL eq. 4-8).

    A replay-buffer transform: ``rb.extend(flat_episodes)`` stores the downsampled episodes
    (TorchRL calls :meth:`inv` on the write path); ``rb.sample()`` returns stored data unchanged.
    The same is available as a plain function, :meth:`downsample`.

    Args:
        fd: original sampling (control) frequency in Hz.
        fm: target minimum sampling frequency in Hz (``0 < fm < fd``); strides are ``1..M+1``
            with ``M = fd / fm``.
        cutoff_hz: cutoff of the Butterworth low-pass in Hz (``0 < cutoff_hz < fd / 2``).
        order: Butterworth filter order (``>= 1``).
        weights: ``w`` of eq. 4, one non-negative weight per signal dimension (velocity dims
            then torque dims, 14 + 2 for the ViperX data), normalized to sum 1. ``None``: uniform.
        mode: ``"dataset"`` (the paper: one profile averaged over the demonstrations, needs
            :meth:`fit`) or ``"episode"`` (each episode's own profile, no fit).
        velocity_key: per-step target joint velocities ``v`` (``[T, 14]``).
        torque_key: per-step gripper torques ``e`` (``[T, 2]``).
        episode_key: integer episode id of each step; a flat batch is split into its
            (contiguous) episodes by this key.
        action_key: executed joint targets, used to recompute ``last_action`` and the velocity.
        last_action_key: the observation of the previous command, recomputed on kept steps.
        kept_fraction: SPAM at a chosen compression: :meth:`fit` then picks ``fm`` (the ``fm`` given is only
            its starting value) so that the fitted demonstrations keep this fraction of their steps, in
            ``(0, 1)`` (the closest fraction eq. 6 reaches; ``sril downsample --method spam33`` keeps ~33%).
            The importance profile is the paper's; only the scale ``M = fd / fm`` of eq. 7 is solved for.

    The downsampled layout is that of every :class:`~sril_trl.transforms.downsample.EpisodeDownsample`.

    Short episodes: ``filtfilt`` pads by odd extension of ``3 * (order + 1)`` steps; an episode
    (or dataset profile) of ``T`` steps uses ``padlen = min(3 * (order + 1), T - 1)``, so a short
    episode is still filtered (less smoothly; clipping keeps ``L`` in ``[0, 1]``) and a 1-step
    episode keeps its only step.

    Examples:
        >>> import torch
        >>> from sril_trl.data.synthetic import synthetic_dataset
        >>> from sril_trl.transforms.spam import SPAMDownsample
        >>> data = synthetic_dataset([50, 70])
        >>> spam = SPAMDownsample(fm=10.0).fit(data)
        >>> spam.profile()["stride"].shape, int(spam.profile()["stride"].max()) <= 6
        (torch.Size([70]), True)
        >>> ds = spam.downsample(data)
        >>> ds["step"][ds["episode"] == 0].tolist() == list(range(int((ds["episode"] == 0).sum())))
        True
        >>> bool(ds["next", "done"].sum() == 2), bool(ds["done"].any())
        (True, False)
        >>> spam.summary(data)["kept"] == ds.shape[0]
        True
        >>> third = SPAMDownsample(kept_fraction=1 / 3).fit(data)
        >>> round(third.summary(data)["kept_ratio"], 2), third.fm < 10.0
        (0.33, True)
    """

    method = "spam"

    def __init__(
        self,
        fd: float = 50.0,
        fm: float = 10.0,
        cutoff_hz: float = 2.0,
        order: int = 2,
        weights: Sequence[float] | torch.Tensor | None = None,
        mode: str = "dataset",
        velocity_key: NestedKey = keys.ACTION_QVEL,
        torque_key: NestedKey = keys.EEFT,
        episode_key: NestedKey = keys.EPISODE,
        *,
        action_key: NestedKey = keys.ACTION_KEY,
        last_action_key: NestedKey = keys.LAST_ACTION,
        kept_fraction: float | None = None,
    ) -> None:
        super().__init__(fd, episode_key=episode_key, action_key=action_key, velocity_key=velocity_key,
                         last_action_key=last_action_key)
        fd, fm, cutoff_hz = self.fd, float(fm), float(cutoff_hz)
        if not (math.isfinite(fm) and 0 < fm < fd):
            raise ValueError(f"fm must satisfy 0 < fm < fd = {fd} Hz, got fm={fm}")
        if not (math.isfinite(cutoff_hz) and 0 < cutoff_hz < fd / 2):
            raise ValueError(
                f"cutoff_hz must satisfy 0 < cutoff_hz < fd / 2 = {fd / 2} Hz (Nyquist), got {cutoff_hz}"
            )
        if isinstance(order, bool) or int(order) != order or order < 1:
            raise ValueError(f"order must be an integer >= 1, got {order!r}")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if kept_fraction is not None:
            kept_fraction = float(kept_fraction)
            if not 0 < kept_fraction < 1:
                raise ValueError(f"kept_fraction must be in (0, 1), got {kept_fraction}")
        self.kept_fraction = kept_fraction
        self.fm, self.cutoff_hz, self.order, self.mode = fm, cutoff_hz, int(order), mode
        self.weights = None if weights is None else self._check_weights(weights)
        self.torque_key = torque_key
        self._ba = butter(self.order, self.cutoff_hz, fs=self.fd)
        self._fitted: TensorDict | None = None

    # ------------------------------------------------------------------ parameters
    @property
    def M(self) -> float:
        """Temporal scaling factor ``fd / fm`` (the largest stride is ``floor(M) + 1``)."""
        return self.fd / self.fm

    @property
    def fitted(self) -> bool:
        return self._fitted is not None

    def params(self) -> dict[str, Any]:
        """The constructor parameters, JSON-serializable (for dataset metadata)."""
        return {
            "method": self.method,
            "fd": self.fd,
            "fm": self.fm,
            "cutoff_hz": self.cutoff_hz,
            "order": self.order,
            "weights": None if self.weights is None else self.weights.tolist(),
            "mode": self.mode,
            **({} if self.kept_fraction is None else {"kept_fraction": self.kept_fraction}),
            "velocity_key": _key_json(self.velocity_key),
            "torque_key": _key_json(self.torque_key),
            "episode_key": _key_json(self.episode_key),
        }

    def __repr__(self) -> str:
        p = self.params()
        w = "None" if p["weights"] is None else f"[{len(p['weights'])}]"
        kept = "" if self.kept_fraction is None else f", kept_fraction={self.kept_fraction}"
        return (
            f"{type(self).__name__}(fd={self.fd}, fm={self.fm}, cutoff_hz={self.cutoff_hz}, "
            f"order={self.order}, weights={w}, mode={self.mode!r}{kept}, fitted={self.fitted})"
        )

    @staticmethod
    def _check_weights(weights) -> np.ndarray:
        w = np.asarray(
            weights.detach().cpu().numpy() if isinstance(weights, torch.Tensor) else weights,
            dtype=np.float64,
        )
        if w.ndim != 1 or w.size == 0:
            raise ValueError(f"weights must be a 1-D sequence of floats, got shape {w.shape}")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError(f"weights must be finite and >= 0, got {w.tolist()}")
        if w.sum() <= 0:
            raise ValueError("weights must not be all zero")
        return w

    def _normalized_weights(self, dims: tuple[int, int]) -> np.ndarray:
        D = sum(dims)
        if self.weights is None:
            return np.full(D, 1.0 / D)
        if self.weights.size != D:
            raise ValueError(
                f"weights has length {self.weights.size}, expected {D} = {dims[0]} velocity dims "
                f"({self.velocity_key!r}) + {dims[1]} torque dims ({self.torque_key!r})"
            )
        return self.weights / self.weights.sum()

    # ------------------------------------------------------------------ signals and profiles
    def _signals(self, data: TensorDictBase) -> tuple[np.ndarray, tuple[int, int]]:
        """``concat(|v|, |e|)`` of every step, float64 ``[B, D]``."""
        parts = []
        for name, key in (("velocity_key", self.velocity_key), ("torque_key", self.torque_key)):
            value = _get(data, key, name)
            parts.append(value.detach().reshape(data.shape[0], -1).cpu().double().abs().numpy())
        return np.concatenate(parts, axis=1), (parts[0].shape[1], parts[1].shape[1])

    def _profile_from_x(self, x: np.ndarray, dims: tuple[int, int]) -> dict[str, np.ndarray]:
        lo, rng = x.min(0), x.max(0) - x.min(0)
        const = rng <= CONSTANT_ATOL
        signal = np.where(const, 0.0, (x - lo) / np.where(const, 1.0, rng))
        intention = signal @ self._normalized_weights(dims)
        b, a = self._ba
        padlen = min(3 * max(len(a), len(b)), len(intention) - 1)
        low = np.clip(filtfilt(b, a, intention, padlen=padlen), 0.0, 1.0)
        return {"signal": signal, "I": intention, "L": low, "stride": self._stride(low)}

    def _stride(self, low: np.ndarray, M: float | None = None) -> np.ndarray:
        """Eq. 7: ``floor(M * L) + 1``."""
        return np.floor((self.M if M is None else M) * low).astype(np.int64) + 1

    def _solve_fm(self, lows: list[np.ndarray]) -> None:
        """Set ``fm`` so that eq. 6 on the episodes' ``L`` profiles keeps :attr:`kept_fraction` of their steps
        (bisection on ``log M``; the kept count falls as M grows, up to eq. 6's jumps, so the closest M seen
        is taken)."""
        total = sum(len(low) for low in lows)

        def kept(M: float) -> float:
            return sum(len(kept_indices_from_stride(self._stride(low, M))) for low in lows) / total

        lo, hi = math.log(1.0 + 1e-9), math.log(self.fd / 1e-3)  # M from ~1 (fm ~ fd) to fd / 1 mHz
        best = None
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            fraction = kept(math.exp(mid))
            if best is None or abs(fraction - self.kept_fraction) < abs(best[1] - self.kept_fraction):
                best = (math.exp(mid), fraction)
            if fraction > self.kept_fraction:
                lo = mid
            else:
                hi = mid
        reach = (kept(math.exp(math.log(self.fd / 1e-3))), kept(1.0 + 1e-9))
        if not reach[0] - 0.02 <= self.kept_fraction <= reach[1] + 0.02:
            raise ValueError(
                f"SPAM cannot keep {self.kept_fraction:.0%} of these demonstrations: over every fm its "
                f"intention profile keeps {reach[0]:.0%}..{reach[1]:.0%} of the steps")
        self.fm = self.fd / best[0]
        logger.info("SPAM fm = %.4g Hz (M = %.4g) keeps %.1f%% of the steps (asked: %.1f%%)",
                    self.fm, best[0], 100 * best[1], 100 * self.kept_fraction)

    @staticmethod
    def _to_td(profile: dict[str, np.ndarray]) -> TensorDict:
        T = len(profile["I"])
        return TensorDict({k: torch.as_tensor(v) for k, v in profile.items()}, batch_size=[T])

    def fit(self, data: TensorDictBase) -> SPAMDownsample:
        """Compute the dataset profile from a flat tensordict (or replay buffer) of many episodes.

        In ``mode="episode"`` this only checks the data (each episode uses its own profile).
        Returns ``self``.
        """
        data = _as_td(data)
        episodes = self._split(data)
        x, dims = self._signals(data)
        self._normalized_weights(dims)  # weight length check
        if self.mode == "episode":
            if self.kept_fraction is not None:
                self._solve_fm([self._profile_from_x(x[ep.start: ep.start + ep.length], dims)["L"]
                                for ep in episodes])
            return self
        T = max(ep.length for ep in episodes)
        total = np.zeros((T, x.shape[1]))
        count = np.zeros(T)
        for ep in episodes:
            total[: ep.length] += x[ep.start : ep.start + ep.length]
            count[: ep.length] += 1
        profile = self._profile_from_x(total / count[:, None], dims)
        if self.kept_fraction is not None:
            self._solve_fm([profile["L"][: ep.length] for ep in episodes])
            profile["stride"] = self._stride(profile["L"])
        profile["count"] = count.astype(np.int64)
        self._fitted = self._to_td(profile)
        self._fit_dims = dims
        logger.info(
            "SPAM fitted on %d episodes (%d..%d steps), mean stride %.2f",
            len(episodes), min(ep.length for ep in episodes), T, profile["stride"].mean(),
        )
        return self

    def _episode_profile(self, x: np.ndarray, dims: tuple[int, int], ep: _Episode) -> TensorDict:
        if self.mode == "episode":
            return self._to_td(self._profile_from_x(x[ep.start : ep.start + ep.length], dims))
        if self._fitted is None:
            raise RuntimeError(
                "SPAMDownsample(mode='dataset') is not fitted: call spam.fit(data) on the "
                "demonstrations first (or use mode='episode')"
            )
        if dims != self._fit_dims:
            raise ValueError(f"signal dims {dims} differ from the fitted ones {self._fit_dims}")
        if ep.length > self._fitted.shape[0]:
            raise ValueError(
                f"episode {ep.episode} has {ep.length} steps, longer than the fitted dataset "
                f"profile ({self._fitted.shape[0]} steps): fit on data that includes it"
            )
        return self._fitted[: ep.length]

    def profile(self, episode_td: TensorDictBase | None = None) -> TensorDict:
        """``signal`` (N(x), ``[T, D]``), ``I``, ``L`` and ``stride`` per step, as a TensorDict ``[T]``.

        Without an episode: the fitted dataset profile (with ``count``, the number of episodes
        averaged at each step). With one: the profile that episode is downsampled with.
        """
        if episode_td is None:
            if self._fitted is None:
                raise RuntimeError(
                    "profile() without an episode needs a fitted mode='dataset' transform; "
                    "call fit(data) or pass an episode"
                )
            return self._fitted.clone()
        episode_td = _as_td(episode_td)
        ep = self._single_episode(episode_td)
        x, dims = self._signals(episode_td)
        return self._episode_profile(x, dims, ep).clone()

    def kept_indices(self, data: TensorDictBase, episodes) -> list[np.ndarray]:
        """Eq. 6 on each episode's stride profile (the dataset profile, or the episode's own)."""
        x, dims = self._signals(data)
        return [kept_indices_from_stride(self._episode_profile(x, dims, ep)["stride"].numpy()) for ep in episodes]

    # ------------------------------------------------------------------ figure
    def plot(
        self,
        episode_td: TensorDictBase,
        path: str | Path,
        *,
        joints: Sequence[int] = (0, 1, 2, 7, 8, 9),
        title: str | None = None,
    ) -> Path:
        """Save a paper-Fig.2-style PNG of one episode: ``I``, ``L``, the stride and the kept
        steps (top), a few joint targets with the kept steps marked (bottom).

        Examples:
            >>> import tempfile, os
            >>> from sril_trl.data.synthetic import synthetic_episode
            >>> spam = SPAMDownsample(mode="episode")
            >>> with tempfile.TemporaryDirectory() as d:
            ...     p = spam.plot(synthetic_episode(40), os.path.join(d, "spam.png"))
            ...     p.stat().st_size > 0
            True
        """
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        episode_td = _as_td(episode_td)
        prof = self.profile(episode_td)
        kept = kept_indices_from_stride(prof["stride"].numpy())
        t = np.arange(episode_td.shape[0]) / self.fd
        fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        ax0.plot(t, prof["I"].numpy(), lw=0.8, color="0.6", label="I (SPAM)")
        ax0.plot(t, prof["L"].numpy(), lw=2.0, color="C0", label="L (low-pass)")
        ax0.vlines(t[kept], 0, 0.05, color="C3", lw=0.8, label=f"kept ({len(kept)}/{len(t)})")
        ax0.set_ylim(-0.02, 1.02)
        ax0.set_ylabel("intention")
        twin = ax0.twinx()
        twin.step(t, prof["stride"].numpy(), where="post", color="C1", lw=1.0, alpha=0.7)
        twin.set_ylabel("stride", color="C1")
        ax0.legend(loc="upper right", fontsize=8)
        action = _get(episode_td, self.action_key, "action_key").reshape(len(t), -1).cpu().numpy()
        for j in joints:
            if j < action.shape[1]:
                line, = ax1.plot(t, action[:, j], lw=0.8, label=f"joint {j}")
                ax1.plot(t[kept], action[kept, j], "o", ms=3, color=line.get_color())
        ax1.set_xlabel("time [s]")
        ax1.set_ylabel("target position")
        ax1.legend(loc="upper right", fontsize=7, ncol=3)
        fig.suptitle(title or f"SPAM downsampling (fm={self.fm} Hz, fc={self.cutoff_hz} Hz, {self.mode})")
        fig.tight_layout()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return path
