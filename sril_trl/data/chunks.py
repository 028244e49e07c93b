"""Training samples from demo datasets: chunk targets per start step, the dataset checks training runs.

:class:`ChunkDataset` draws B start steps; each sample is the observation at its start step t and the
target chunk of steps t..t+K-1 of the same episode, the steps past the episode's end repeating its last
action and flagged in ``action_is_pad`` (the chunks torchrl's ``ActionChunkTransform`` builds).
:func:`load_source` reads a dataset directory, a replay buffer or a flat tensordict;
:func:`check_dataset` / :func:`check_finite` refuse data a policy cannot train on;
:func:`split_episodes` holds out validation episodes.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from sril_trl.data.chunks import episode_segments
    >>> data = TensorDict({"episode": torch.tensor([0, 0, 0, 1, 1])}, [5])
    >>> [t.tolist() for t in episode_segments(data)]
    [[0, 0, 0, 1, 1], [2, 2, 2, 4, 4]]
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer

from sril_trl import keys
from sril_trl.errors import NonFiniteError

__all__ = ["episode_segments", "ChunkDataset", "load_source", "check_dataset", "check_finite", "split_episodes"]


def episode_segments(data: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """(segment id, flat index of the segment's last step) of each step of flat TED ``data``.

    A segment is a run of consecutive steps of one episode: it ends where ``episode`` changes or
    ``("next", "done")`` is set, so chunks never cross episodes, as ActionChunkTransform's done cut.
    """
    episode = data.get(keys.EPISODE, None)
    if episode is None:
        raise KeyError(f"the dataset has no {keys.EPISODE!r} entry (int64 [N] episode index per step)")
    episode = episode.reshape(-1)
    n = episode.shape[0]
    new = torch.ones(n, dtype=torch.bool)
    new[1:] = episode[1:] != episode[:-1]
    done = data.get(("next", "done"), None)
    if done is not None:
        new[1:] |= done.reshape(n)[:-1].bool()
    seg = new.long().cumsum(0) - 1
    first = new.nonzero().squeeze(-1)
    last = torch.cat([first[1:] - 1, torch.tensor([n - 1])])
    return seg, last[seg]


class ChunkDataset:
    """Samples (observation at step t, target chunk t..t+K-1, ``action_is_pad``) from flat TED steps.

    Only the observation rows of the sampled start steps are read (a memory-mapped dataset's images
    stay on disk); the targets ([N, C] floats) are held in memory. A
    ``SliceSampler`` + ``ActionChunkTransform`` pipeline would read all K observations (images) of
    every slice and build K chunks per slice (O(B K^2 C)) to use one, and by default never starts a
    slice in an episode's last K-1 steps (the padded chunks); gathering the first chunk directly is
    O(B K C) with ActionChunkTransform's semantics.

    Args:
        data: flat TED tensordict [N] (may be memory-mapped).
        starts: flat indices of the steps that may start a sample (e.g. the training episodes).
        chunk_size: K.
        target_keys: per-step targets concatenated into the chunk (``action`` [, ``action_qvel``]).
        obs_keys: observation entries to return.

    Examples:
        >>> import torch
        >>> from sril_trl.data.synthetic import synthetic_dataset
        >>> data = synthetic_dataset([3, 4])
        >>> ds = ChunkDataset(data, torch.arange(7), chunk_size=3, target_keys=["action"],
        ...                   obs_keys=[("observation", "qpos")])
        >>> ds.get(torch.tensor([1, 3]))["action_is_pad"]
        tensor([[False, False,  True],
                [False, False, False]])
    """

    def __init__(self, data: TensorDictBase, starts: torch.Tensor, *, chunk_size: int,
                 target_keys: Sequence[NestedKey], obs_keys: Sequence[NestedKey]) -> None:
        self.chunk_size = int(chunk_size)
        self.starts = torch.as_tensor(starts, dtype=torch.long)
        _, self.seg_last = episode_segments(data)
        self.targets = torch.cat([torch.as_tensor(data.get(k)).float().reshape(data.shape[0], -1)
                                  for k in target_keys], -1)
        self.obs = data.select(*obs_keys)

    def __len__(self) -> int:
        return self.starts.numel()

    def get(self, index: torch.Tensor) -> TensorDict:
        """The samples starting at the flat step indices ``index`` [B]."""
        index = torch.as_tensor(index, dtype=torch.long)
        steps = index[:, None] + torch.arange(self.chunk_size)
        last = self.seg_last[index][:, None]
        batch = self.obs[index]  # plain tensors, also from a memory-mapped dataset
        batch.set(keys.ACTION_CHUNK_KEY, self.targets[torch.minimum(steps, last)])
        batch.set(keys.ACTION_IS_PAD_KEY, steps > last)
        return batch

    def sample(self, batch_size: int, generator: torch.Generator) -> TensorDict:
        pick = torch.randint(len(self), (batch_size,), generator=generator)
        return self.get(self.starts[pick])


def load_source(data) -> tuple[TensorDictBase, dict, str | None]:
    """(flat steps, meta, data dir) of a dataset dir, a replay buffer or a flat tensordict."""
    if isinstance(data, TensorDictBase):
        return data, {}, None
    if data is None:
        raise ValueError("TrainConfig.data is required: a dataset directory or a flat TED tensordict")
    if isinstance(data, ReplayBuffer):
        return data.storage[: len(data.storage)], {}, None
    path = Path(data)
    if not path.is_dir():
        raise FileNotFoundError(f"dataset directory {str(path)!r} does not exist")
    try:
        from sril_trl.data import load_demos, load_meta
    except ImportError as err:
        raise ImportError(f"reading a dataset directory needs sril_trl.data.load_demos/load_meta: {err}") from err
    rb = load_demos(path)
    meta = dict(load_meta(path) or {})
    # the stored steps, bypassing any sample-path transform of the buffer
    return rb.storage[: len(rb.storage)], meta, str(path)


def check_dataset(data: TensorDictBase, policy_kwargs: dict, preset: str) -> None:
    if data.batch_dims != 1:
        raise ValueError(f"the dataset must be flat steps (batch_dims 1), got batch_size {tuple(data.batch_size)}")
    needed = [keys.ACTION_KEY] + ([keys.ACTION_QVEL] if preset == "sril" else [])
    for key in needed:
        if data.get(key, None) is None:
            raise KeyError(f"preset={preset!r} trains on {key!r} targets but the dataset has no such entry")
    if policy_kwargs["obs"] == "pixels":
        images = data.get(keys.IMAGE_KEY, None)
        cams = list(policy_kwargs.get("cameras", ("top",)))
        if images is None:
            raise ValueError(
                f"obs='pixels' trains on images {keys.IMAGE_KEY} but the dataset has none "
                "(recorded with obs='state'?); train with obs='state' or record with images"
            )
        missing = [c for c in cams if c not in images.keys()]
        if missing:
            raise ValueError(f"cameras {missing} not in the dataset (it has {sorted(images.keys())})")


def check_finite(data: TensorDictBase) -> None:
    """Raise :class:`~sril_trl.errors.NonFiniteError` naming the first floating entry of flat steps ``data``
    holding NaN/inf, with its step and episode.

    Examples:
        >>> from sril_trl.data.synthetic import synthetic_dataset
        >>> data = synthetic_dataset([3, 4])
        >>> data["action"][5, 2] = float("nan")
        >>> check_finite(data)
        Traceback (most recent call last):
        ...
        sril_trl.errors.NonFiniteError: the dataset has NaN/inf in 'action': 1 step(s), the first at flat step 5 (episode 1, its step 2); fix or re-record the data
    """
    n = data.shape[0]
    episode = data.get(keys.EPISODE, None)
    for key in data.keys(include_nested=True, leaves_only=True):
        value = data.get(key)
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            continue
        bad = ~torch.isfinite(value.reshape(n, -1)).all(-1)
        if bool(bad.any()):
            first = int(bad.nonzero()[0])
            where = f"flat step {first}"
            if episode is not None:
                ep = episode.reshape(-1)
                start = int((ep[:first] != ep[first]).nonzero().max()) + 1 if bool((ep[:first] != ep[first]).any()) else 0
                where += f" (episode {int(ep[first])}, its step {first - start})"
            name = "/".join(key) if isinstance(key, tuple) else key
            raise NonFiniteError(
                f"the dataset has NaN/inf in {name!r}: {int(bad.sum())} step(s), the first at {where}; "
                "fix or re-record the data"
            )


def split_episodes(data: TensorDictBase, val_episodes: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    episode = data.get(keys.EPISODE).reshape(-1)
    ids = episode.unique()
    if val_episodes < 0 or val_episodes >= ids.numel():
        raise ValueError(
            f"val_episodes must be in [0, {ids.numel() - 1}] for {ids.numel()} episodes, got {val_episodes}"
        )
    perm = torch.randperm(ids.numel(), generator=torch.Generator().manual_seed(seed))
    val_ids = ids[perm[:val_episodes]]
    is_val = torch.isin(episode, val_ids)
    return (~is_val).nonzero().squeeze(-1), is_val.nonzero().squeeze(-1)
