"""Policy checkpoints: atomic save, and ``load_policy(RUN or file)`` -> a ready ChunkPolicy in eval mode.

A checkpoint is a ``torch.save``'d dict: ``format``, ``config`` (``make_policy`` kwargs,
:meth:`~sril_trl.modules.config.PolicyConfig.checkpoint_dict`),
``state_dict``, ``stats`` (nested dict of tensors), ``task``, ``preset``, ``obs`` (``obs``,
``cameras``, ``image_size``), plus what training adds (``step``, ``optimizer``, ``rng``,
``train_config``, ``data_dir``). A run directory holds ``checkpoint.pt`` (latest) and ``best.pt``
(lowest validation loss); it is written to a temporary file first, then renamed (``os.replace``),
so a half-written checkpoint never replaces a good one.

Each checkpoint ``NAME.pt`` has a sidecar ``NAME.pt.sha256`` (``sha256sum`` format, written atomically after
it) checked on load: a truncated, overwritten or bit-flipped file is an error naming it
(:class:`~sril_trl.errors.DataIntegrityError`). Checkpoints written before the sidecars existed load with an
info log. Files are read with ``torch.load(weights_only=True)`` only.

A full disk while saving is a :class:`~sril_trl.errors.WriteError` naming the file (the temporary file is
removed, the previous checkpoint kept); temporary files left by a killed writer are removed by the next save.
Training records the identity of its dataset (``data_fingerprint``,
:func:`~sril_trl.data.demos.dataset_fingerprint`) so that a resume can refuse another one.

Examples:
    >>> import tempfile, torch
    >>> from sril_trl.modules import make_policy, load_policy, policy_checkpoint, save_checkpoint
    >>> policy = make_policy("act", chunk_size=3, d_model=16, nheads=2, enc_layers=1, task="transfer_cube")
    >>> path = save_checkpoint(policy_checkpoint(policy), tempfile.mkdtemp() + "/checkpoint.pt")
    >>> load_policy(path, task="transfer_cube").training
    False
    >>> checksum_path(path).read_text().split()[1] == path.name
    True
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import pickle
import re
from pathlib import Path

import torch
from tensordict import TensorDict

from sril_trl.errors import DataIntegrityError
from sril_trl.files.lock import pid_alive
from sril_trl.files.writes import write_error
from sril_trl.modules.config import PolicyConfig
from sril_trl.modules.policy import ChunkPolicy, make_policy

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_NAME", "policy_checkpoint", "save_checkpoint",
           "load_checkpoint", "load_policy", "resolve_checkpoint", "checksum_path", "file_sha256"]

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "sril_trl.chunk_policy/1"
CHECKPOINT_NAME = "checkpoint.pt"


def policy_checkpoint(policy: ChunkPolicy, **extra) -> dict:
    """The checkpoint dict of ``policy`` (``extra`` entries added as they are)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "config": dict(policy.config),
        "state_dict": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
        "stats": policy.stats.cpu().to_dict(),
        "task": policy.task,
        "preset": policy.preset,
        "obs": {"obs": policy.obs, "cameras": list(policy.config["cameras"]),
                "image_size": list(policy.config["image_size"])},
        **extra,
    }


def checksum_path(path: str | Path) -> Path:
    """The checksum sidecar of a checkpoint file: ``NAME.sha256`` beside it."""
    path = Path(path)
    return path.with_name(path.name + ".sha256")


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


class _RecordingWriter:
    """A file's ``write``, remembering the ``OSError`` it raised (``torch.save`` turns it into a RuntimeError
    such as ``unexpected pos 704 vs 598``)."""

    def __init__(self, f) -> None:
        self.f, self.error = f, None

    def write(self, data) -> int:
        try:
            return self.f.write(data)
        except OSError as err:
            self.error = err
            raise

    def flush(self) -> None:
        self.f.flush()


def _remove_stale_temporaries(path: Path) -> None:
    """Temporary files ``.NAME.tmpPID`` of writers that are gone (killed while saving)."""
    pattern = re.compile(rf"^\.{re.escape(path.name)}\.tmp(\d+)$")
    for tmp in path.parent.glob(f".{path.name}.tmp*"):
        match = pattern.match(tmp.name)
        if match and int(match.group(1)) != os.getpid() and not pid_alive(int(match.group(1))):
            logger.info("removing %s, left by an interrupted save", tmp)
            with contextlib.suppress(OSError):
                tmp.unlink()


def _write_atomic(path: Path, write) -> None:
    _remove_stale_temporaries(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    recorder = None
    try:
        with open(tmp, "wb") as f:
            recorder = _RecordingWriter(f)
            write(recorder)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        cause = recorder.error if recorder is not None and recorder.error is not None else err
        failure = write_error(cause, path, "the partial file was removed" + (
            f" and the previous {path.name} is kept" if path.exists() else ""))
        if failure is not None:
            raise failure from None
        raise


def save_checkpoint(checkpoint: dict, path: str | Path) -> Path:
    """Write ``checkpoint`` to ``path`` atomically (temporary file + ``os.replace``), then its sha256
    sidecar (:func:`checksum_path`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, lambda f: torch.save(checkpoint, f))
    line = f"{file_sha256(path)}  {path.name}\n".encode()
    try:
        _write_atomic(checksum_path(path), lambda f: f.write(line))
    except BaseException:
        # the previous sidecar does not describe the new file: without one it loads unverified, not "corrupted"
        checksum_path(path).unlink(missing_ok=True)
        raise
    return path


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file, or the ``checkpoint.pt`` of a run directory."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"no policy checkpoint at {str(path)!r} (expected a run dir with {CHECKPOINT_NAME} or a .pt file)"
        )
    return path


def _verify(path: Path) -> None:
    sidecar = checksum_path(path)
    if not sidecar.exists():
        logger.info("%s has no checksum sidecar (%s; written by an older sril_trl): loaded unverified",
                    path, sidecar.name)
        return
    recorded = sidecar.read_text().split()
    if not recorded or len(recorded[0]) != 64:
        raise DataIntegrityError(f"{sidecar} is not a sha256 checksum file (the checkpoint {path} cannot be verified)")
    if file_sha256(path) != recorded[0]:
        raise DataIntegrityError(
            f"checkpoint {path} does not match its checksum {sidecar.name} (corrupted or modified after saving)"
        )


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """The checkpoint dict of a run directory or ``.pt`` file, checksum-verified (when it has a sidecar)."""
    path = resolve_checkpoint(path)
    _verify(path)
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, ValueError, OSError, AttributeError,
            ImportError, IndexError, KeyError, TypeError) as err:
        # never relay torch's advice to retry with weights_only=False (it would run arbitrary code)
        reason = "unreadable torch archive" if "weights_only" in str(err) else str(err).splitlines()[0][:200]
        raise DataIntegrityError(
            f"checkpoint {path} cannot be read (truncated or corrupted: {type(err).__name__}: {reason})"
        ) from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{str(path)!r} is not a sril_trl policy checkpoint (format {CHECKPOINT_FORMAT!r})")
    return checkpoint


def load_policy(path: str | Path, *, task: str | None = None, map_location="cpu") -> ChunkPolicy:
    """Rebuild a trained policy from a run directory or checkpoint file, in eval mode.

    Args:
        path: a run directory (its ``checkpoint.pt``) or a checkpoint file (e.g. ``RUN/best.pt``).
        task: when given, the checkpoint must have been trained for this task (a checkpoint with no
            recorded task, e.g. trained on synthetic data, is accepted with a warning).
        map_location: device of the returned policy.
    """
    checkpoint = load_checkpoint(path, map_location="cpu")
    ckpt_task = checkpoint.get("task")
    if task is not None and ckpt_task is not None and ckpt_task != task:
        raise ValueError(
            f"checkpoint {str(path)!r} was trained for task {ckpt_task!r}, not the requested task {task!r}"
        )
    if task is not None and ckpt_task is None:
        logger.warning("checkpoint %s records no task; using it for task %r", path, task)
    # a stored config: settings of another preset (older checkpoints recorded whatever was passed) are dropped
    policy = make_policy(PolicyConfig.from_dict(checkpoint["config"]), stats=TensorDict(checkpoint["stats"]))
    policy.load_state_dict(checkpoint["state_dict"])
    # the servos of its training data (see sril_trl.envs.control); None: stock (older checkpoints)
    policy.gains = checkpoint.get("gains")
    # {"source": "recorded" | "resimulated", "servos": name} of its training observations; None: older checkpoints
    policy.train_data = checkpoint.get("train_data")
    return policy.to(map_location).eval()
