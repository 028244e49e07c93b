"""Phase-aware demo acceleration: a short stride in precise phases, a long one in casual phases.

A fixed stride compresses a grasp or an insertion as much as a transit; SPAM (SRIL paper eq. 4-8) ties
its stride to the motion intention, but through one scale ``M = fd / fm`` that sets both the compression
and the contrast between phases. :class:`PhaseDownsample` keeps SPAM's intention signal as the *label*
and fixes the two speeds instead, so its compression is chosen directly (the same kept fraction as a
``strideN`` at matched compression) and the precise phases keep a chosen, short stride. Per episode:

1. ``L[t]``: SPAM's low-passed intention of the episode's own signal (``SPAMDownsample(mode="episode")``:
   min-max normalized target joint speeds and gripper torques, Butterworth low-pass; see
   :mod:`sril_trl.transforms.spam`);
2. *precise* where ``L[t]`` is at most the episode's ``quantile`` of ``L`` (slow, careful motion), else
   *casual*; runs shorter than ``min_segment`` steps take their neighbours' label
   (:func:`~sril_trl.transforms.entropy.smooth_labels`);
3. stride ``precise_speed`` in precise steps and ``casual_speed`` in casual ones; kept indices as SPAM's
   eq. 6 (``k_{i+1} = k_i + s[k_i]``, the last step kept).

The threshold is each episode's own quantile, so nothing is fitted and every episode keeps about
``quantile / precise_speed + (1 - quantile) / casual_speed`` of its steps (``0.375`` for the defaults,
between ``stride2``'s ``0.5`` and ``stride3``'s ``0.333``). By name: ``make_accelerator("phase2-4")``.

Examples:
    >>> import torch
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> from sril_trl.transforms.phase import PhaseDownsample
    >>> data = synthetic_dataset([40])
    >>> speed = torch.where(torch.arange(40) < 20, 0.1, 1.0)  # slow (precise) first half, fast second
    >>> data["action_qvel"] = speed.unsqueeze(-1).expand(40, 14).clone()
    >>> data["observation", "eeft"] = torch.zeros(40, 2)
    >>> phase = PhaseDownsample(precise_speed=2, casual_speed=4, min_segment=1)
    >>> phase.labels(data).tolist() == [True] * 20 + [False] * 20
    True
    >>> phase.indices(data).tolist()
    [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 24, 28, 32, 36, 39]
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from sril_trl.transforms.downsample import EpisodeDownsample, _as_td, kept_indices_from_stride
from sril_trl.transforms.entropy import smooth_labels
from sril_trl.transforms.spam import SPAMDownsample

__all__ = ["PhaseDownsample"]


class PhaseDownsample(EpisodeDownsample):
    """Accelerate precise (low-intention) steps ``precise_speed`` x and casual ones ``casual_speed`` x.

    Args:
        precise_speed, casual_speed: the strides of the two kinds of steps, integers >= 1.
        quantile: the fraction of each episode's steps labelled precise, in ``(0, 1)``.
        min_segment: runs shorter than this take their neighbours' label (>= 1).
        spam: parameters of the SPAM intention signal (``cutoff_hz``, ``order``, ``weights``, the
            velocity/torque keys; :class:`~sril_trl.transforms.spam.SPAMDownsample`); its ``fm`` and
            ``mode`` do not apply (each episode's own profile is used).
        fd: control frequency (Hz).

    Keyword Args:
        episode_key, action_key, velocity_key, last_action_key: as
            :class:`~sril_trl.transforms.downsample.EpisodeDownsample`.
    """

    method = "phase"

    def __init__(
        self,
        precise_speed: int = 2,
        casual_speed: int = 4,
        *,
        quantile: float = 0.5,
        min_segment: int = 5,
        spam: dict | None = None,
        fd: float = 50.0,
        **keys,
    ) -> None:
        super().__init__(fd, **keys)
        for name, value in (("precise_speed", precise_speed), ("casual_speed", casual_speed),
                            ("min_segment", min_segment)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not 0.0 < float(quantile) < 1.0:
            raise ValueError(f"quantile must be in (0, 1), got {quantile!r}")
        spam = dict(spam or {})
        ignored = sorted({"fm", "mode", "fd"} & set(spam))
        if ignored:
            raise ValueError(f"PhaseDownsample: spam parameters {ignored} do not apply (each episode's own "
                             "intention profile labels its phases)")
        self.precise_speed, self.casual_speed = int(precise_speed), int(casual_speed)
        self.quantile, self.min_segment = float(quantile), int(min_segment)
        self.intention = SPAMDownsample(self.fd, mode="episode", episode_key=self.episode_key,
                                        action_key=self.action_key, last_action_key=self.last_action_key,
                                        **{"velocity_key": self.velocity_key, **spam})

    @property
    def name(self) -> str:
        """The name :func:`~sril_trl.data.accelerate.make_accelerator` builds it from, e.g. ``"phase2-4"``."""
        return f"phase{self.precise_speed}-{self.casual_speed}"

    def params(self) -> dict[str, Any]:
        intention = self.intention.params()
        return {**super().params(), "precise_speed": self.precise_speed, "casual_speed": self.casual_speed,
                "quantile": self.quantile, "min_segment": self.min_segment,
                "intention": {k: intention[k] for k in ("cutoff_hz", "order", "weights", "velocity_key",
                                                        "torque_key")}}

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(precise_speed={self.precise_speed}, casual_speed={self.casual_speed}, "
                f"quantile={self.quantile}, min_segment={self.min_segment})")

    def labels(self, episode_td: TensorDictBase) -> torch.Tensor:
        """``True`` where a step of one episode is precise (bool ``[T]``)."""
        episode_td = _as_td(episode_td)
        ep = self._single_episode(episode_td)
        return torch.as_tensor(self._labels(episode_td, ep))

    def _labels(self, data: TensorDictBase, ep) -> np.ndarray:
        low = self.intention.profile(data[ep.start : ep.start + ep.length])["L"].numpy()
        return smooth_labels(low <= np.quantile(low, self.quantile), self.min_segment)

    def kept_indices(self, data, episodes):
        return [kept_indices_from_stride(np.where(self._labels(data, ep), self.precise_speed, self.casual_speed))
                for ep in episodes]
