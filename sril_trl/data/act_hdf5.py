"""Import and export of the ACT/ALOHA HDF5 episode layout.

One file ``episode_<i>.hdf5`` per episode, as ACT's ``record_sim_episodes.py`` writes them: attribute
``sim``, ``/observations/qpos`` [T, 14], ``/observations/qvel`` [T, 14], ``/observations/images/<cam>``
[T, H, W, 3] uint8 and ``/action`` [T, 14]. This library's extra entries go beside them
(``/observations/{eeft,env_state,last_action}``, ``/action_qvel``) and under ``/sril`` (episode/step
indices, rewards, stages and done flags, the final ``next`` observation), which ACT's loaders ignore and
which make ``import_act_hdf5(export_act_hdf5(data))`` exact. Files written by ACT itself import too:
the ``next`` observations are then the following steps' (the last one repeated) and rewards are 0.

Examples:
    >>> import tempfile
    >>> from sril_trl.data import export_act_hdf5, import_act_hdf5
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> data = synthetic_dataset([6, 7], cameras=("top",))
    >>> folder = tempfile.mkdtemp()
    >>> [p.name for p in export_act_hdf5(data, folder)]
    ['episode_0.hdf5', 'episode_1.hdf5']
    >>> back = import_act_hdf5(folder)
    >>> (back == data).all()
    True
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from sril_trl import keys
from sril_trl.data.demos import split_episodes

__all__ = ["export_act_hdf5", "import_act_hdf5"]

_IMAGE = keys.IMAGE_KEY[-1]


def _obs_path(key: tuple[str, ...]) -> str:
    # ("image", cam) -> "images/cam" as ACT names it; others keep their names
    if key[0] == _IMAGE:
        return "/".join(("images",) + key[1:])
    return "/".join(key)


def _obs_key(path: str) -> tuple[str, ...]:
    parts = tuple(path.split("/"))
    return ((_IMAGE,) + parts[1:]) if parts[0] == "images" else parts


def _to_hdf5(key: tuple[str, ...], value: torch.Tensor) -> np.ndarray:
    array = value.numpy()
    return array.transpose(0, 2, 3, 1) if key[0] == _IMAGE else array  # CHW -> HWC


def _from_hdf5(key: tuple[str, ...], array: np.ndarray) -> torch.Tensor:
    if key[0] == _IMAGE:
        array = array.transpose(0, 3, 1, 2)
    return torch.from_numpy(np.ascontiguousarray(array))


def _leaves(td: TensorDictBase) -> list[tuple[str, ...]]:
    return [k if isinstance(k, tuple) else (k,) for k in td.keys(include_nested=True, leaves_only=True)]


def export_act_hdf5(data: TensorDictBase, folder: str | os.PathLike, *, overwrite: bool = False) -> list[Path]:
    """Write every episode of the flat step tensordict ``data`` as ``folder/episode_<i>.hdf5``.

    A folder that already holds ``episode_*.hdf5`` files is refused (``FileExistsError``: old and new
    episodes would mix) unless ``overwrite=True``, which deletes them first.
    """
    import h5py

    folder = Path(folder)
    old = sorted(folder.glob("episode_*.hdf5")) if folder.is_dir() else []
    if old and not overwrite:
        raise FileExistsError(
            f"{folder} already holds {len(old)} episode_*.hdf5 file(s); pass overwrite=True to replace them"
        )
    for path in old:
        path.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, ep in enumerate(split_episodes(data)):
        path = folder / f"episode_{i}.hdf5"
        tmp = path.with_suffix(".hdf5.tmp")
        with h5py.File(tmp, "w") as f:
            f.attrs["sim"] = True
            obs = ep.get(keys.OBSERVATION_KEY)
            for key in _leaves(obs):
                f.create_dataset(f"observations/{_obs_path(key)}", data=_to_hdf5(key, obs.get(key)))
            f.create_dataset("action", data=ep.get("action").numpy())
            if keys.ACTION_QVEL in ep.keys():
                f.create_dataset(keys.ACTION_QVEL, data=ep.get(keys.ACTION_QVEL).numpy())
            rest = ep.exclude(keys.OBSERVATION_KEY, "action", keys.ACTION_QVEL, ("next", keys.OBSERVATION_KEY))
            for key in _leaves(rest):
                f.create_dataset("sril/" + "/".join(key), data=rest.get(key).numpy())
            if ("next", keys.OBSERVATION_KEY) in ep.keys(include_nested=True):
                nxt = ep.get(("next", keys.OBSERVATION_KEY))
                for key in _leaves(nxt):
                    value = nxt.get(key)
                    shifted = key in _leaves(obs) and torch.equal(value[:-1], obs.get(key)[1:])
                    group = "sril/next_observation_last" if shifted else "sril/next_observation"
                    kept = value[-1:] if shifted else value
                    f.create_dataset(f"{group}/{_obs_path(key)}", data=_to_hdf5(key, kept))
        os.replace(tmp, path)
        paths.append(path)
    return paths


def _read_group(group, prefix: str = "") -> dict[str, np.ndarray]:
    import h5py

    out = {}
    for name, item in group.items():
        path = f"{prefix}{name}"
        if isinstance(item, h5py.Group):
            out.update(_read_group(item, path + "/"))
        else:
            out[path] = item[()]
    return out


def _episode_index(path: Path) -> int:
    match = re.search(r"(\d+)", path.stem)
    return int(match.group(1)) if match else 0


def import_act_hdf5(folder: str | os.PathLike) -> TensorDict:
    """Read ``folder/episode_*.hdf5`` (in episode order) into one flat TED step tensordict."""
    import h5py

    files = sorted(Path(folder).glob("episode_*.hdf5"), key=_episode_index)
    if not files:
        raise FileNotFoundError(f"no episode_*.hdf5 files in {folder}")
    episodes = []
    for path in files:
        with h5py.File(path, "r") as f:
            if "observations" not in f or "action" not in f:
                raise KeyError(f"{path} lacks /observations or /action (not an ACT episode file)")
            action = torch.from_numpy(f["action"][()])
            n = action.shape[0]
            td = TensorDict({}, batch_size=[n])
            for p, arr in _read_group(f["observations"]).items():
                key = _obs_key(p)
                td.set((keys.OBSERVATION_KEY, *key), _from_hdf5(key, arr))
            td.set("action", action)
            if keys.ACTION_QVEL in f:
                td.set(keys.ACTION_QVEL, torch.from_numpy(f[keys.ACTION_QVEL][()]))
            sril = _read_group(f["sril"]) if "sril" in f else {}
            obs = td.get(keys.OBSERVATION_KEY)
            for p, arr in sril.items():
                if p.startswith("next_observation"):
                    continue
                td.set(tuple(p.split("/")), torch.from_numpy(arr))
            full = {p[len("next_observation/"):]: a for p, a in sril.items() if p.startswith("next_observation/")}
            last = {p[len("next_observation_last/"):]: a for p, a in sril.items() if p.startswith("next_observation_last/")}
            if not sril:  # a file ACT wrote: next = following step, the last one repeated
                last = {_obs_path(k): _to_hdf5(k, obs.get(k)[-1:]) for k in _leaves(obs)}
            for p, arr in full.items():
                key = _obs_key(p)
                td.set(("next", keys.OBSERVATION_KEY, *key), _from_hdf5(key, arr))
            for p, arr in last.items():
                key = _obs_key(p)
                value = torch.cat([obs.get(key)[1:], _from_hdf5(key, arr)], 0)
                td.set(("next", keys.OBSERVATION_KEY, *key), value)
            if not sril:
                done = torch.zeros(n, 1, dtype=torch.bool)
                next_done = done.clone()
                next_done[-1] = True
                td.update(
                    {
                        keys.EPISODE: torch.full((n,), _episode_index(path), dtype=torch.int64),
                        "step": torch.arange(n),
                        "done": done, "terminated": done.clone(), "truncated": done.clone(),
                        ("next", "done"): next_done, ("next", "terminated"): torch.zeros_like(next_done),
                        ("next", "truncated"): next_done.clone(), ("next", "reward"): torch.zeros(n, 1),
                    }
                )
        episodes.append(td)
    return torch.cat(episodes, 0)
