"""Demo acceleration by keeping a subset of each episode's steps: the shared replay-buffer transform.

Every acceleration method of this library (SPAM, a fixed stride, entropy-guided acceleration) decides,
per demonstration, which steps to keep; what the downsampled episode then looks like is the same for all
of them and lives here. :class:`EpisodeDownsample` is a TorchRL :class:`~torchrl.envs.transforms.Transform`
for replay buffers: ``rb.extend(flat_episodes)`` stores the downsampled episodes (TorchRL calls the
transform's inverse on the write path), ``rb.sample()`` returns stored data unchanged. Subclasses implement
:meth:`EpisodeDownsample.kept_indices` (and optionally ``fit``); ``indices``, ``summary`` and ``downsample``
come from the base class.

Downsampled episode layout (TED). With kept indices ``k_0 < ... < k_{n-1} = T - 1`` and ``k_n := T``, kept
step ``i`` holds:

- every root entry (observations, images, state, action, ...) of original step ``k_i``;
- ``next`` = the original ``next`` of step ``k_{i+1} - 1``: the transition that arrives at ``k_{i+1}``, so
  the next observation is the root observation of kept step ``i + 1`` and ``reward``/``stage``/``success``
  are those reached there (for the last kept step: the original ``next`` of ``T - 1``);
- ``step`` renumbered ``0..n-1`` and ``step_orig`` the original step;
- ``last_action`` = the action of kept step ``i - 1`` (kept step 0: unchanged, the start pose), and
  ``next`` ``last_action`` = the action of kept step ``i``: the policy sends the kept actions back to back;
- the velocity target ``(a[k_i] - a[k_{i-1}]) / dt`` with ``dt = 1 / fd`` (kept step 0: unchanged): the
  recorded convention ``v[t] = (a[t] - last_action[t]) / dt`` applied to the kept actions, since the
  downsampled trajectory is executed one kept action per control step, not over the elapsed original time;
- root done flags False; ``next`` done flags False except on the last kept step, which keeps the original
  ``next`` flags of ``T - 1``; episode ids are preserved.

Examples:
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> from sril_trl.transforms.downsample import StrideDownsample
    >>> data = synthetic_dataset([10, 7])
    >>> every3 = StrideDownsample(3)
    >>> every3.indices(data[data["episode"] == 0]).tolist()
    [0, 3, 6, 9]
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), transform=every3)
    >>> _ = rb.extend(data)
    >>> len(rb), rb[:]["step_orig"].tolist()
    (7, [0, 3, 6, 9, 0, 3, 6])
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from sril_trl import keys

__all__ = ["EpisodeDownsample", "StrideDownsample", "kept_indices_from_stride"]

_DONE_KEYS = ("done", "terminated", "truncated")


def kept_indices_from_stride(stride: Sequence[int] | np.ndarray) -> np.ndarray:
    """Kept indices of eq. 6: ``k_0 = 0``, ``k_{i+1} = k_i + s[k_i]`` while ``< T``, plus ``T - 1``.

    Examples:
        >>> kept_indices_from_stride([2, 1, 3, 1, 1, 1, 1]).tolist()
        [0, 2, 5, 6]
    """
    stride = np.asarray(stride)
    T = len(stride)
    if T == 0:
        return np.zeros(0, dtype=np.int64)
    if (stride < 1).any():
        raise ValueError(f"strides must be >= 1, got min {stride.min()}")
    kept = [0]
    while kept[-1] + int(stride[kept[-1]]) < T:
        kept.append(kept[-1] + int(stride[kept[-1]]))
    if kept[-1] != T - 1:
        kept.append(T - 1)
    return np.asarray(kept, dtype=np.int64)


@dataclass
class _Episode:
    episode: int  # episode id
    start: int  # offset of the first step in the flat tensordict
    length: int


class EpisodeDownsample(Transform):
    """Base class of the demo acceleration transforms: keep a subset of every episode's steps.

    Subclasses implement :meth:`kept_indices`; see the module doc for the downsampled layout.

    Args:
        fd: the control frequency in Hz of the original and of the downsampled trajectory (velocity
            targets are recomputed with ``dt = 1 / fd``).

    Keyword Args:
        episode_key: integer episode id of each step; a flat batch is split into its (contiguous)
            episodes by this key.
        action_key: executed joint targets, used to recompute ``last_action`` and the velocity.
        velocity_key: the per-step target velocities, recomputed on kept steps.
        last_action_key: the observation of the previous command, recomputed on kept steps.
    """

    def __init__(
        self,
        fd: float = 50.0,
        *,
        episode_key: NestedKey = keys.EPISODE,
        action_key: NestedKey = keys.ACTION_KEY,
        velocity_key: NestedKey = keys.ACTION_QVEL,
        last_action_key: NestedKey = keys.LAST_ACTION,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        fd = float(fd)
        if not (np.isfinite(fd) and fd > 0):
            raise ValueError(f"fd must be a positive frequency in Hz, got {fd}")
        self.fd = fd
        self.episode_key = episode_key
        self.action_key = action_key
        self.velocity_key = velocity_key
        self.last_action_key = last_action_key

    @property
    def dt(self) -> float:
        """Control period ``1 / fd`` of the original and of the downsampled trajectory."""
        return 1.0 / self.fd

    #: a short method name for dataset metadata and bench rows
    method: str = "custom"

    def params(self) -> dict[str, Any]:
        """The method and its parameters, JSON-serializable (for dataset metadata)."""
        return {"method": self.method, "fd": self.fd}

    def fit(self, data: TensorDictBase) -> EpisodeDownsample:
        """Learn what the method needs from the demonstrations (nothing by default); returns ``self``."""
        self._split(_as_td(data))
        return self

    def kept_indices(self, data: TensorDictBase, episodes: Sequence[_Episode]) -> list[np.ndarray]:
        """The kept step indices (local to each episode, ``0 = first``, ending at ``T - 1``) of each of
        ``episodes``, slices of the flat ``data``."""
        raise NotImplementedError

    def indices(self, episode_td: TensorDictBase) -> torch.Tensor:
        """Kept step indices (LongTensor) of one episode ``[T]``."""
        episode_td = _as_td(episode_td)
        ep = self._single_episode(episode_td)
        return torch.as_tensor(self.kept_indices(episode_td, [ep])[0])

    # ------------------------------------------------------------------ episodes
    def _split(self, data: TensorDictBase) -> list[_Episode]:
        if data.batch_dims != 1:
            raise ValueError(
                f"SPAMDownsample expects a flat tensordict of steps (batch_size [B]), got "
                f"batch_size {list(data.batch_size)}"
            )
        if data.shape[0] == 0:
            return []
        ids = _get(data, self.episode_key, "episode_key").reshape(data.shape[0])
        run_ids, counts = torch.unique_consecutive(ids.cpu(), return_counts=True)
        if run_ids.unique().numel() != run_ids.numel():
            raise ValueError(
                f"episodes must be contiguous in the flat data: ids under {self.episode_key!r} "
                f"come back after other episodes ({run_ids.tolist()[:20]}...)"
            )
        starts = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)[:-1]])
        return [
            _Episode(int(e), int(s), int(n))
            for e, s, n in zip(run_ids.tolist(), starts.tolist(), counts.tolist())
        ]

    def _single_episode(self, td: TensorDictBase) -> _Episode:
        if td.batch_dims != 1 or td.shape[0] == 0:
            raise ValueError(f"expected one episode with batch_size [T>0], got {list(td.batch_size)}")
        if _has(td, self.episode_key):
            episodes = self._split(td)
            if len(episodes) != 1:
                raise ValueError(
                    f"expected a single episode, got episodes {[e.episode for e in episodes]}; "
                    "use downsample() / summary() for flat multi-episode data"
                )
            return episodes[0]
        return _Episode(-1, 0, td.shape[0])

    def _plan(self, data: TensorDictBase) -> list[tuple[_Episode, np.ndarray]]:
        episodes = self._split(data)
        if not episodes:
            return []
        return list(zip(episodes, self.kept_indices(data, episodes)))

    def summary(self, data: TensorDictBase) -> dict[str, Any]:
        """Kept/original steps per episode and overall (JSON-serializable).

        Examples:
            >>> from sril_trl.data.synthetic import synthetic_dataset
            >>> s = StrideDownsample(3).summary(synthetic_dataset([30, 40]))
            >>> s["original"], [e["episode"] for e in s["episodes"]], 0 < s["kept_ratio"] <= 1
            (70, [0, 1], True)
            >>> s["kept"]  # 0, 3, ..., 27, 29 and 0, 3, ..., 39
            25
        """
        plan = self._plan(_as_td(data))
        episodes = [
            {"episode": ep.episode, "original": ep.length, "kept": len(kept),
             "ratio": len(kept) / ep.length}
            for ep, kept in plan
        ]
        original = sum(e["original"] for e in episodes)
        kept = sum(e["kept"] for e in episodes)
        return {
            "episodes": episodes,
            "original": original,
            "kept": kept,
            "kept_ratio": kept / original if original else float("nan"),
        }

    # ------------------------------------------------------------------ downsampling
    def downsample(self, data: TensorDictBase) -> TensorDictBase:
        """Downsample a flat tensordict of whole episodes (see the class doc for the layout)."""
        data = _as_td(data)
        plan = self._plan(data)
        if not plan:
            return data
        _get(data, self.action_key, "action_key")  # fail before gathering the kept rows
        kept = torch.as_tensor(np.concatenate([ep.start + k for ep, k in plan]))
        # next of kept step i comes from the original step k_{i+1} - 1 (k_n := T)
        nxt = torch.as_tensor(
            np.concatenate([ep.start + np.append(k[1:], ep.length) - 1 for ep, k in plan])
        )
        sizes = torch.as_tensor([len(k) for _, k in plan])
        local = torch.cat([torch.arange(n) for n in sizes.tolist()])
        first = local == 0
        last = torch.zeros_like(first)
        last[sizes.cumsum(0) - 1] = True

        device = data.device
        kept_d, nxt_d = kept.to(data.device or "cpu"), nxt.to(data.device or "cpu")
        out = data.exclude("next")[kept_d]
        if "next" in data.keys():
            out.set("next", data.get("next")[nxt_d])
        out = out.unlock_()

        step = data.get("step", None)
        step_orig = step[kept_d] if step is not None else torch.as_tensor(
            np.concatenate([k for _, k in plan]), device=device
        )
        out.set("step_orig", step_orig)
        out.set("step", local.to(step_orig.device, step_orig.dtype).reshape(step_orig.shape))

        action = _get(out, self.action_key, "action_key")
        prev = torch.where(first, 0, torch.arange(len(local)) - 1).to(action.device)
        notfirst = ~first.to(action.device)
        prev_action = action[prev]
        if _has(out, self.last_action_key):
            last_action = out.get(self.last_action_key).clone()
            last_action[notfirst] = prev_action[notfirst]
            out.set(self.last_action_key, last_action)
        next_last_action = ("next", *_key_tuple(self.last_action_key))
        if _has(out, next_last_action):
            out.set(next_last_action, action.clone())
        velocity = out.get(self.velocity_key).clone()
        velocity[notfirst] = ((action - prev_action) / self.dt)[notfirst].to(velocity.dtype)
        out.set(self.velocity_key, velocity)

        for name in _DONE_KEYS:
            if name in out.keys():
                out.set(name, torch.zeros_like(out.get(name)))
            if ("next", name) in out.keys(True):
                flag = out.get(("next", name)).clone()
                flag[~last.to(flag.device)] = False
                out.set(("next", name), flag)
        return out

    # ------------------------------------------------------------------ TorchRL Transform API
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # the sample path: data in the buffer is already downsampled
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if _in_env(self):
            raise RuntimeError(
                f"{type(self).__name__} is a replay-buffer transform (it rewrites whole episodes on "
                "rb.extend); it cannot be used inside a TransformedEnv"
            )
        if tensordict.batch_dims == 0:
            raise ValueError(
                f"{type(self).__name__} needs whole episodes: use rb.extend(flat_episodes), not rb.add(step)"
            )
        return self.downsample(tensordict)



class StrideDownsample(EpisodeDownsample):
    """Keep every ``stride``-th step of each demonstration (and its last step): a uniform ``stride`` x
    acceleration, the simplest baseline of SPAM and entropy-guided acceleration.

    A fractional ``stride`` (e.g. ``2.5``, ``sril downsample --method stride2.5``) keeps the steps nearest to
    ``0, stride, 2 * stride, ...`` (halves rounded up), so the gaps alternate between the two integers around it
    and the episode is ``stride`` x faster on average: the speeds between stride 2 and stride 3.

    Examples:
        >>> from sril_trl.data.synthetic import synthetic_episode
        >>> StrideDownsample(4).indices(synthetic_episode(10)).tolist()
        [0, 4, 8, 9]
        >>> StrideDownsample(2.5).indices(synthetic_episode(12)).tolist()
        [0, 3, 5, 8, 10, 11]
    """

    method = "stride"

    def __init__(self, stride: float = 3, fd: float = 50.0, **kwargs) -> None:
        super().__init__(fd, **kwargs)
        if isinstance(stride, bool) or not isinstance(stride, numbers.Real) or not (
                np.isfinite(stride) and stride >= 1):
            raise ValueError(f"stride must be a number >= 1, got {stride!r}")
        self.stride = int(stride) if float(stride).is_integer() else float(stride)

    def params(self) -> dict[str, Any]:
        return {**super().params(), "stride": self.stride}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(stride={self.stride}, fd={self.fd})"

    def kept_indices(self, data, episodes):
        if isinstance(self.stride, int):
            return [kept_indices_from_stride(np.full(ep.length, self.stride)) for ep in episodes]
        return [_fractional_stride_indices(ep.length, self.stride) for ep in episodes]


def _fractional_stride_indices(length: int, stride: float) -> np.ndarray:
    # the steps nearest to i * stride, halves up (the epsilon: 5 * 2.3 arrives as 11.4999... and must give 12)
    kept = np.unique(np.floor(np.arange(0, length, stride) + 0.5 + 1e-9).astype(np.int64))
    kept = kept[kept < length]
    return kept if kept.size == 0 or kept[-1] == length - 1 else np.append(kept, length - 1)


# ---------------------------------------------------------------------- helpers
def _key_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _key_json(key: NestedKey):
    return key if isinstance(key, str) else list(key)


def _has(td: TensorDictBase, key: NestedKey) -> bool:
    return td.get(key, None) is not None


def _get(td: TensorDictBase, key: NestedKey, name: str) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(
            f"demo downsampling: {name}={key!r} not found in the data "
            f"(top-level keys: {sorted(td.keys())})"
        )
    return value


def _in_env(transform: Transform) -> bool:
    # Transform.container raises when the chain ends at a replay buffer, so walk it here
    ref = transform.__dict__.get("_container")
    while ref is not None:
        container = ref() if callable(ref) and not isinstance(ref, torch.nn.Module) else ref
        if isinstance(container, EnvBase):
            return True
        ref = container.__dict__.get("_container") if isinstance(container, Transform) else None
    return False


def _as_td(data) -> TensorDictBase:
    if isinstance(data, TensorDictBase):
        return data
    if hasattr(data, "storage") and hasattr(data, "extend"):  # a replay buffer
        return data[:]
    raise TypeError(f"expected a TensorDict (or replay buffer) of steps, got {type(data).__name__}")
