"""Demonstration datasets: on-disk replay buffers, recording, the ACT/ALOHA HDF5 layout and LeRobotDataset folders."""
from sril_trl.data.demos import (  # noqa: F401
    episode_lengths,
    load_demos,
    load_episodes,
    load_meta,
    save_demos,
    split_episodes,
    verify_dataset,
)
from sril_trl.files.lock import output_lock  # noqa: F401

__all__ = [
    "episode_lengths",
    "load_demos",
    "load_episodes",
    "load_meta",
    "save_demos",
    "split_episodes",
    "verify_dataset",
    "output_lock",
    "record_demos",
    "export_act_hdf5",
    "import_act_hdf5",
    "export_lerobot",
    "import_lerobot",
    "read_lerobot",
]


def __getattr__(name):
    # lazy: recording imports the simulator, HDF5 needs h5py
    if name == "record_demos":
        from sril_trl.data.record import record_demos

        return record_demos
    if name in ("export_act_hdf5", "import_act_hdf5"):
        from sril_trl.data import act_hdf5

        return getattr(act_hdf5, name)
    if name in ("export_lerobot", "import_lerobot", "read_lerobot"):
        from sril_trl.data import lerobot

        return getattr(lerobot, name)
    raise AttributeError(name)
