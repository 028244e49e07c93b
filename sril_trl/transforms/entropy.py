"""Entropy-guided demo acceleration in the manner of DemoSpeedup (Guo et al., CoRL 2025).

A proxy policy trained on the raw demonstrations is asked, at every recorded step, for several samples of
the action it would take; where its samples agree (low entropy) the demonstration is *precise* (an
approach, a grasp, an insertion) and is accelerated little, where they spread (high entropy) it is
*casual* (transit) and is accelerated more. Per step ``t`` of an episode:

1. ``H[t] = mean_j log(std_s(a_s[t, j]) / sigma_j + eps)``: the per-dimension Gaussian entropy (up to a
   constant) of ``S`` sampled actions, ``sigma_j`` the dataset std of action dim ``j``;
2. a centred moving average over ``window`` steps;
3. *precise* where the smoothed entropy is at most the ``quantile`` of all smoothed entropies of the
   fitted demonstrations, else *casual*; runs shorter than ``min_segment`` steps take their neighbours'
   label (no flicker between the two speeds);
4. stride ``precise_speed`` (default 2) in precise steps and ``casual_speed`` (default 4) in casual
   ones; kept indices as SPAM's eq. 6 (``k_{i+1} = k_i + s[k_i]``, the last step kept).

Adapted from DemoSpeedup: its proxy is a Diffusion Policy or ACT whose entropy it estimates by sampling,
and it labels segments against an entropy threshold; here the sampler is any callable (for ACT:
:meth:`~sril_trl.modules.ChunkPolicy.sample_chunks` decodes CVAE prior latents ``z ~ N(0, I)``), the
threshold is a dataset quantile, and the kept steps are then re-simulated by the caller if wanted
(``sril downsample --resimulate``).

Examples:
    >>> import torch
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> from sril_trl.transforms.entropy import EntropyDownsample
    >>> data = synthetic_dataset([40])
    >>> spread = torch.where(torch.arange(40) < 20, 0.01, 1.0)  # precise first half, casual second
    >>> def sampler(td):  # 8 samples of each step's action with a known spread
    ...     noise = torch.randn(8, td.shape[0], 14, generator=torch.Generator().manual_seed(0))
    ...     return td["action"] + noise * spread[td["step"]].unsqueeze(-1)
    >>> accel = EntropyDownsample(sampler, window=1, min_segment=1).fit(data)
    >>> accel.labels(data).tolist() == [True] * 20 + [False] * 20
    True
    >>> accel.indices(data).tolist()
    [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 24, 28, 32, 36, 39]
"""
from __future__ import annotations

import logging
from typing import Any, Callable

import numpy as np
import torch
from tensordict import TensorDictBase

from sril_trl.transforms.downsample import EpisodeDownsample, _as_td, _get, kept_indices_from_stride

__all__ = ["EntropyDownsample", "smooth_labels"]

logger = logging.getLogger(__name__)

#: added to std / sigma before the log (a deterministic proxy would give log 0)
ENTROPY_EPS = 1e-6


def smooth_labels(labels: np.ndarray, min_segment: int) -> np.ndarray:
    """Relabel runs shorter than ``min_segment``, left to right, with the label of the step before them
    (a short first run: the label of the first run that is long enough).

    Examples:
        >>> smooth_labels(np.array([1, 1, 1, 0, 1, 1, 0, 0, 0], bool), 2).astype(int).tolist()
        [1, 1, 1, 1, 1, 1, 0, 0, 0]
    """
    labels = np.asarray(labels, dtype=bool).copy()
    if min_segment <= 1 or labels.size == 0:
        return labels
    change = np.flatnonzero(np.diff(labels.astype(np.int8))) + 1
    runs = list(zip(np.concatenate([[0], change]), np.concatenate([change, [labels.size]])))
    long_runs = [(s, e) for s, e in runs if e - s >= min_segment]
    if not long_runs:
        return labels
    first_long = labels[long_runs[0][0]]
    for s, e in runs:
        if e - s < min_segment:
            labels[s:e] = labels[s - 1] if s > 0 else first_long
    return labels


class EntropyDownsample(EpisodeDownsample):
    """Accelerate precise (low-entropy) steps ``precise_speed`` x and casual ones ``casual_speed`` x.

    Args:
        sampler: ``sampler(steps) -> [S, B, A]``: ``S`` samples of the action at each of the ``B`` steps of
            the flat tensordict ``steps`` (a proxy policy's spread; see the module doc).
        precise_speed, casual_speed: the strides (speed-ups) of the two kinds of steps, integers >= 1.
        quantile: the fraction of the fitted steps labelled precise, in ``(0, 1)``.
        window: moving-average length of the entropy (steps, >= 1).
        min_segment: runs shorter than this take their neighbours' label (>= 1).
        batch_size: steps per sampler call.
        fd: control frequency (Hz).

    ``fit(data)`` computes every step's entropy and the threshold; the entropies of the fitted episodes
    are kept (by episode id and a fingerprint of their actions), so downsampling the same data does not
    sample again.
    """

    method = "entropy"

    def __init__(
        self,
        sampler: Callable[[TensorDictBase], torch.Tensor],
        *,
        precise_speed: int = 2,
        casual_speed: int = 4,
        quantile: float = 0.5,
        window: int = 9,
        min_segment: int = 5,
        batch_size: int = 512,
        fd: float = 50.0,
        **keys,
    ) -> None:
        super().__init__(fd, **keys)
        if not callable(sampler):
            raise TypeError(f"sampler must be callable, got {type(sampler).__name__}")
        for name, value in (("precise_speed", precise_speed), ("casual_speed", casual_speed),
                            ("window", window), ("min_segment", min_segment), ("batch_size", batch_size)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not 0.0 < float(quantile) < 1.0:
            raise ValueError(f"quantile must be in (0, 1), got {quantile!r}")
        self.sampler = sampler
        self.precise_speed, self.casual_speed = int(precise_speed), int(casual_speed)
        self.quantile, self.window, self.min_segment = float(quantile), int(window), int(min_segment)
        self.batch_size = int(batch_size)
        self.threshold: float | None = None
        self._sigma: torch.Tensor | None = None
        self._cache: dict[int, np.ndarray] = {}

    def params(self) -> dict[str, Any]:
        return {**super().params(), "precise_speed": self.precise_speed, "casual_speed": self.casual_speed,
                "quantile": self.quantile, "window": self.window, "min_segment": self.min_segment,
                "threshold": self.threshold}

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(precise_speed={self.precise_speed}, casual_speed={self.casual_speed}, "
                f"quantile={self.quantile}, window={self.window}, fitted={self.threshold is not None})")

    # ------------------------------------------------------------------ entropy
    @torch.no_grad()
    def _raw_entropy(self, steps: TensorDictBase) -> np.ndarray:
        out = []
        for start in range(0, steps.shape[0], self.batch_size):
            batch = steps[start : start + self.batch_size]
            samples = self.sampler(batch)
            if samples.dim() != 3 or samples.shape[1] != batch.shape[0]:
                raise ValueError(
                    f"EntropyDownsample: the sampler must return [S, B, A] samples for B = {batch.shape[0]} "
                    f"steps, got {list(samples.shape)}"
                )
            if samples.shape[0] < 2:
                raise ValueError("EntropyDownsample: the sampler must return at least 2 samples per step")
            std = samples.double().std(0, unbiased=False) / self._sigma[: samples.shape[-1]]
            out.append(torch.log(std + ENTROPY_EPS).mean(-1).cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0)

    def _smooth(self, h: np.ndarray) -> np.ndarray:
        if self.window <= 1 or h.size == 0:
            return h
        kernel = np.ones(self.window)
        pad = self.window // 2
        padded = np.pad(h, (pad, self.window - 1 - pad), mode="edge")
        return np.convolve(padded, kernel, mode="valid") / self.window

    def entropy(self, episode_td: TensorDictBase) -> torch.Tensor:
        """The smoothed per-step entropy of one episode ``[T]`` (float64)."""
        episode_td = _as_td(episode_td)
        ep = self._single_episode(episode_td)
        return torch.as_tensor(self._episode_entropy(episode_td, ep))

    def _episode_entropy(self, data: TensorDictBase, ep) -> np.ndarray:
        if self._sigma is None:
            raise RuntimeError("EntropyDownsample is not fitted: call fit(demonstrations) first")
        steps = data[ep.start : ep.start + ep.length]
        cached = self._cache.get((ep.episode, _fingerprint(steps, self.action_key)))
        if cached is not None:
            return cached
        return self._smooth(self._raw_entropy(steps))

    def fit(self, data: TensorDictBase) -> EntropyDownsample:
        """Sample the proxy at every step of ``data``; sets the precise/casual threshold. Returns ``self``."""
        data = _as_td(data)
        episodes = self._split(data)
        if not episodes:
            raise ValueError("EntropyDownsample.fit needs at least one episode")
        action = _get(data, self.action_key, "action_key").double()
        self._sigma = action.reshape(data.shape[0], -1).std(0, unbiased=False).clamp_min(1e-3)
        self._cache = {}
        for ep in episodes:
            steps = data[ep.start : ep.start + ep.length]
            self._cache[(ep.episode, _fingerprint(steps, self.action_key))] = self._smooth(self._raw_entropy(steps))
        everything = np.concatenate(list(self._cache.values()))
        self.threshold = float(np.quantile(everything, self.quantile))
        logger.info("entropy fitted on %d episodes: threshold %.3f (quantile %.2f)",
                    len(episodes), self.threshold, self.quantile)
        return self

    def labels(self, episode_td: TensorDictBase) -> torch.Tensor:
        """``True`` where a step of one episode is precise (bool ``[T]``)."""
        episode_td = _as_td(episode_td)
        ep = self._single_episode(episode_td)
        return torch.as_tensor(self._labels(episode_td, ep))

    def _labels(self, data, ep) -> np.ndarray:
        if self.threshold is None:
            raise RuntimeError("EntropyDownsample is not fitted: call fit(demonstrations) first")
        return smooth_labels(self._episode_entropy(data, ep) <= self.threshold, self.min_segment)

    def kept_indices(self, data, episodes):
        out = []
        for ep in episodes:
            precise = self._labels(data, ep)
            out.append(kept_indices_from_stride(np.where(precise, self.precise_speed, self.casual_speed)))
        return out


def _fingerprint(steps: TensorDictBase, action_key) -> tuple:
    action = steps.get(action_key).double()
    return (steps.shape[0], float(action.sum()), float((action * action).sum()))
