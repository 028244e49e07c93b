"""What a LeRobot recording lacks and this library's steps need: indices, velocities and the last action
derived from qpos and action, zeros for absent torques and object state, done flags, ``next`` observations,
and the notes an import records about them."""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from sril_trl import keys
from sril_trl.data.lerobot.layout import LEROBOT_FPS, _key_of, _leaves

def columns_to_steps(values: dict[str, np.ndarray], n: int, sidecar: dict | None) -> TensorDict:
    """One episode's columns as ``n`` steps under our keys (an export's keys and shapes from its sidecar)."""
    td = TensorDict({}, batch_size=[n])
    for c, v in values.items():
        key = tuple(sidecar["columns"][c]["key"]) if sidecar and c in sidecar["columns"] else _key_of(c)
        tensor = torch.from_numpy(np.ascontiguousarray(v))
        if sidecar and c in sidecar["columns"]:
            tensor = tensor.reshape(n, *sidecar["columns"][c]["shape"])
        elif key[0] == "next" and tensor.ndim == 1:
            tensor = tensor.unsqueeze(-1)
        td.set(key, tensor)
    return td


def derive_signals(td: TensorDict, episode: int, dt: float, derived: set[str]) -> None:
    """Add the episode and step indices and, from qpos and action, the velocities and last action the
    episode lacks (steps ``dt`` apart); record the derived ones in ``derived``."""
    n = td.shape[0]
    qpos, act = td.get(keys.QPOS), td.get("action")
    if keys.EPISODE not in td.keys():
        td.set(keys.EPISODE, torch.full((n,), episode, dtype=torch.int64))
    if "step" not in td.keys():
        td.set("step", torch.arange(n))
    if keys.QVEL not in td.keys(include_nested=True):
        td.set(keys.QVEL, torch.cat([torch.zeros(1, keys.ACTION_DIM), torch.diff(qpos, dim=0) / dt], 0))
        derived.add("qvel")
    if keys.LAST_ACTION not in td.keys(include_nested=True):
        td.set(keys.LAST_ACTION, torch.cat([qpos[:1], act[:-1]], 0))
        derived.add("last_action")
    if keys.ACTION_QVEL not in td.keys():
        td.set(keys.ACTION_QVEL, (act - td.get(keys.LAST_ACTION)) / dt)
        derived.add("action_qvel")


def fill_absent_signals(td: TensorDict, env_state_dim: int, sidecar: dict | None, missing: set[str]) -> None:
    """Zeros for the gripper torques and object state the episode lacks (recorded in ``missing``), done
    flags as ACT files have them (done on the last step) unless an export carried its own, zero rewards."""
    n = td.shape[0]
    if keys.EEFT not in td.keys(include_nested=True):
        td.set(keys.EEFT, torch.zeros(n, 2))
        missing.add("eeft")
    if keys.ENV_STATE not in td.keys(include_nested=True):
        td.set(keys.ENV_STATE, torch.zeros(n, env_state_dim))
        missing.add("env_state")
    if not sidecar or not any(sidecar["columns"][c]["key"][0] == "done" for c in sidecar["columns"]):
        done = torch.zeros(n, 1, dtype=torch.bool)
        next_done = done.clone()
        next_done[-1] = True
        for key, value in (("done", done), ("terminated", done.clone()), ("truncated", done.clone()),
                           (("next", "done"), next_done), (("next", "terminated"), torch.zeros_like(next_done)),
                           (("next", "truncated"), next_done.clone())):
            if key not in td.keys(include_nested=True):
                td.set(key, value)
    if ("next", "reward") not in td.keys(include_nested=True):
        td.set(("next", "reward"), torch.zeros(n, 1))


def add_next_observation(td: TensorDict, sidecar: dict | None, index: int) -> None:
    """The ``next`` observations the episode lacks: the following step's, after the last step the value an
    export recorded (the ``index``-th episode's in the sidecar's ``final``), else the last one repeated."""
    obs = td.get(keys.OBSERVATION_KEY)
    for key in _leaves(obs):
        full = ("next", keys.OBSERVATION_KEY, *key)
        if full in td.keys(include_nested=True):
            continue
        final = (sidecar or {}).get("final", {}).get(".".join((keys.OBSERVATION_KEY, *key)))
        value = obs.get(key)
        last = torch.tensor(final[index], dtype=value.dtype)[None] if final is not None else value[-1:]
        td.set(full, torch.cat([value[1:], last], 0))


def import_notes(missing: set[str], derived: set[str], *, task: str, recorded: set[str], fps: float,
                  resampling: bool) -> list[str]:
    """What a user of the imported dataset should know: the signals filled or derived, a resampling, a
    forced task."""
    notes = []
    if "eeft" in missing:
        notes.append("eeft (gripper torques) is absent: zeros; SPAM's min-max normalization maps the constant "
                     "dims to 0, so SPAM runs on the joint velocities alone")
    if "env_state" in missing:
        notes.append("env_state (object poses) is unknown: zeros; state policies need it, pixel policies do not")
    if derived:
        notes.append(f"derived at {LEROBOT_FPS} Hz: " + ", ".join(sorted(derived)))
    if resampling:
        notes.append(f"resampled from {fps:g} Hz to {LEROBOT_FPS} Hz (state/action linear, images nearest frame)")
    if recorded and task not in recorded:
        notes.append(f"imported as {task} although the dataset records {' / '.join(sorted(recorded))} (force_task)")
    return notes
