"""LeRobotDataset folders in and out: train on the demonstrations people already have.

:func:`import_lerobot` turns a local LeRobotDataset folder (codebase ``v3.0``, or ``v2.1``) into a dataset
of this library (the layout :func:`~sril_trl.data.import_act_hdf5` produces, see
:mod:`sril_trl.data.synthetic`); :func:`export_lerobot` writes one of ours as a ``v3.0`` folder (parquet
for the numbers, mp4 for the cameras). :func:`read_lerobot` is the in-memory import.

The mapping (our key <-> LeRobot column; joints in rad, grippers normalized 0 closed .. 1 open as gym-aloha
and the LeRobot ALOHA sets use them, joint order :data:`JOINT_NAMES` as in :mod:`sril_trl.envs.aloha`):

=============================  ==================================  =========================================
ours                           LeRobot                             when missing on import
=============================  ==================================  =========================================
``observation/qpos``           ``observation.state``               required
``action``                     ``action``                          required
``observation/image/<cam>``    ``observation.images.<cam>`` (mp4)  state-only dataset
``episode``                    ``episode_index``                   required
``step``                       ``frame_index``                     required
``observation/qvel``           ``observation.velocity``            ``(qpos[t] - qpos[t-1]) * fps``, 0 first
``observation/last_action``    ``observation.last_action``         ``action[t-1]``; the first state at t = 0
``action_qvel``                ``action_qvel``                     ``(action[t] - last_action[t]) * fps``
``observation/eeft``           ``observation.eeft``                zeros (2)
``observation/env_state``      ``observation.environment_state``   zeros (the task's object-pose size)
``next/reward``                ``next.reward``                     zeros
=============================  ==================================  =========================================

``timestamp``, ``index`` and ``task_index`` are LeRobot's own; ``next/observation/...`` is the following
step's observation (the last one repeated), done flags as ACT files get them (``next/done`` and
``next/truncated`` on the last step). Every filled or derived signal is listed in ``meta.json``
(``"source": "lerobot"``, ``"derived"``, ``"missing"``, ``"fps"``).

SPAM on imported data: with ``eeft`` missing (all zeros), SPAM's min-max normalization maps each constant
dimension to 0 (range <= :data:`sril_trl.transforms.spam.CONSTANT_ATOL`), so the two gripper-torque dims
add nothing to the intention and SPAM runs on the 14 joint velocities alone (their weights still count
in the normalization of ``w``: the intention's scale is 14/16 of what it would be; pass
``weights=[1]*14 + [0, 0]`` to restore it). ``env_state`` is unknown: state policies need it, pixel
policies do not.

An export carries this library's other entries (``eeft``, done flags, stages, the final ``next``
observation, ``meta.json``) as extra columns and ``meta/sril_trl.json`` (``extras=True``), so that
``import_lerobot(export_lerobot(data))`` keeps every non-image value exactly and the images within the
codec's loss; LeRobot readers ignore the file. ``extras=False`` (``--plain``) keeps the standard features
only, ``observation.environment_state`` among them. Images are stored for the root observation only (as
:func:`~sril_trl.data.record_demos` does). The layout is LeRobot 0.4.x's: shape-[1] features as scalar
columns, ``names`` lists, ``min``/``max``/``mean``/``std``/``count``/``q01``..``q99`` stats in
``meta/stats.json`` and per episode (``stats/<feature>/<stat>`` in ``meta/episodes``), ``meta/tasks.parquet``
indexed by the task text; the importer also reads older sril exports.

On import, ``info.json``'s ``fps`` must be positive and finite and each episode's timestamps must agree
with it; a dataset recorded at another rate than 50 Hz (:data:`sril_trl.keys.DT`) is refused unless
``resample=True``: then state and action are linearly interpolated at 50 Hz per episode, the images (and
integer or bool columns) take the nearest frame. The task defaults to the recorded one (an export's, or a
known task's LeRobot instruction text); a contradicting ``task`` needs ``force_task=True``. The imported
``meta.json`` records fresh checksums (``sril verify`` passes).

TorchRL's :class:`~torchrl.data.datasets.LeRobotExperienceReplay` is not used to read: it always calls
``huggingface_hub.snapshot_download`` (no local folder path) and needs ``datasets`` and ``torchcodec``;
the parquet files are read with ``pyarrow`` and the videos decoded with PyAV. What is written follows the
layout TorchRL's reader (``_LeRobotSnapshot``) parses.

Examples:
    >>> import os, tempfile
    >>> from sril_trl.data import export_lerobot, import_lerobot, load_episodes, load_meta
    >>> from sril_trl.data.synthetic import synthetic_dataset
    >>> data = synthetic_dataset([6, 7])
    >>> root = tempfile.mkdtemp()
    >>> info = export_lerobot(data, os.path.join(root, "lerobot"), task="transfer_cube")
    >>> info["codebase_version"], info["total_episodes"], info["total_frames"]
    ('v3.0', 2, 13)
    >>> meta = import_lerobot(os.path.join(root, "lerobot"), os.path.join(root, "demos"))
    >>> meta["source"], meta["episode_lengths"], meta["derived"]
    ('lerobot', [6, 7], [])
    >>> (load_episodes(os.path.join(root, "demos")) == data).all()
    True
"""
from sril_trl.data.lerobot.export import export_lerobot
from sril_trl.data.lerobot.layout import JOINT_NAMES, KEY_MAP, LEROBOT_FPS
from sril_trl.data.lerobot.read import import_lerobot, read_lerobot

__all__ = ["import_lerobot", "read_lerobot", "export_lerobot", "JOINT_NAMES", "KEY_MAP", "LEROBOT_FPS"]
