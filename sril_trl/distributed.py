"""torch.distributed plumbing: joining a ``torchrun`` job, rank seeding, collectives on Python objects and DDP
around a loss.

Without a process group every helper is the single-process identity (world size 1, rank 0: ``shard`` keeps
everything, ``gather_to_main`` returns ``[obj]``, ``run_on_main`` just calls), so code written with them runs
unchanged in one process.

- :func:`process_group` joins the job that ``torchrun`` (or ``RANK``/``WORLD_SIZE``/``MASTER_ADDR``/
  ``MASTER_PORT``) describes: backend gloo on CPU, nccl on CUDA (one GPU per local rank). A rendezvous that
  does not complete within ``SRIL_RENDEZVOUS_TIMEOUT`` seconds (default 300) is a :class:`DistributedError`.
- Starting N local ranks (``sril train --nproc``, ``evaluate(..., workers=N)``) is :mod:`sril_trl.launcher`'s.
  The ranks it starts leave a report in its folder (:func:`save_rank_report`: their pid, and the error that
  stopped them with the peers that had died by then), from which it names the rank that failed first and how
  (``rank 1 of 2 was killed by SIGKILL``) rather than the ranks that lost it.

Examples:
    >>> from sril_trl import distributed
    >>> distributed.world_size(), distributed.rank(), distributed.shard(list(range(5)))
    (1, 0, [0, 1, 2, 3, 4])
    >>> distributed.shard(list(range(5)), rank=1, world=2)  # interleaved: every rank gets long and short episodes
    [1, 3]
    >>> distributed.gather_to_main("x"), distributed.run_on_main(lambda: 3)
    (['x'], 3)
    >>> distributed.rank_seed(0, 1, "sampler") == distributed.rank_seed(0, 1, "sampler") != distributed.rank_seed(0, 2, "sampler")
    True
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import pickle
import signal
import time
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import torch
import torch.distributed as dist

from sril_trl.errors import DistributedError

__all__ = ["DistributedError", "is_initialized", "world_size", "rank", "local_rank", "is_main", "env_world_size",
           "process_group", "backend_for", "rank_device", "rank_seed", "shard", "gather_to_main", "all_gather",
           "broadcast_from_main", "run_on_main", "all_reduce_mean", "barrier", "fingerprint", "check_replicas",
           "DataParallelLoss", "picklable_error", "describe_exit", "write_rank_pid", "save_rank_report",
           "read_rank_reports", "process_exit", "LAUNCH_DIR_ENV"]

logger = logging.getLogger(__name__)

RENDEZVOUS_TIMEOUT_ENV = "SRIL_RENDEZVOUS_TIMEOUT"
DEFAULT_RENDEZVOUS_TIMEOUT_S = 300.0
#: how long a collective may wait for the other ranks (a rank that died is noticed by torchrun's agent first)
COLLECTIVE_TIMEOUT = timedelta(minutes=30)
#: set by :func:`sril_trl.launcher.launch_command` for the ranks it starts: the folder of their reports
LAUNCH_DIR_ENV = "SRIL_LAUNCH_DIR"
#: exit code of a launched rank that stopped because another rank died (the launcher reports that one)
LOST_PEER_EXIT = 3
#: how long a failing rank waits to see whether a peer died (its error would then be a consequence)
PEER_EXIT_WAIT_S = 1.0


# -- where this process stands ------------------------------------------------------------------------


def is_initialized() -> bool:
    return dist.is_available() and dist.is_initialized()


def world_size() -> int:
    return dist.get_world_size() if is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if is_initialized() else 0


def local_rank() -> int:
    return int(os.environ.get("LOCAL_RANK", 0)) if is_initialized() else 0


def is_main() -> bool:
    return rank() == 0


def env_world_size() -> int:
    """The world size the environment describes (``torchrun`` sets ``WORLD_SIZE``); 1 without one."""
    return int(os.environ.get("WORLD_SIZE", "1") or 1)


def backend_for(device) -> str:
    """nccl for CUDA devices, gloo otherwise."""
    return "nccl" if torch.device(device).type == "cuda" else "gloo"


def rank_device(device) -> torch.device:
    """``device`` for this rank: a CUDA device becomes ``cuda:LOCAL_RANK`` in a process group."""
    device = torch.device(device)
    if device.type == "cuda" and is_initialized():
        return torch.device("cuda", local_rank())
    return device


# -- joining a job ------------------------------------------------------------------------------------


def _env(name: str) -> str:
    value = os.environ.get(name)
    if not value:
        raise DistributedError(f"the torch.distributed environment is incomplete: {name} is not set (start the "
                               "ranks with torchrun, which sets RANK, WORLD_SIZE, MASTER_ADDR and MASTER_PORT)")
    return value


def _rendezvous_timeout() -> float:
    text = os.environ.get(RENDEZVOUS_TIMEOUT_ENV, "")
    try:
        value = float(text) if text else DEFAULT_RENDEZVOUS_TIMEOUT_S
    except ValueError:
        raise DistributedError(f"{RENDEZVOUS_TIMEOUT_ENV} must be a number of seconds, got {text!r}") from None
    if value <= 0:
        raise DistributedError(f"{RENDEZVOUS_TIMEOUT_ENV} must be > 0, got {text!r}")
    return value


def _init_from_env(device) -> None:
    world = int(_env("WORLD_SIZE"))
    me = int(_env("RANK"))
    addr, port = _env("MASTER_ADDR"), int(_env("MASTER_PORT"))
    device = torch.device(device)
    if device.type == "cuda":
        count = torch.cuda.device_count()
        lr = int(os.environ.get("LOCAL_RANK", 0))
        if lr >= count:
            raise DistributedError(f"LOCAL_RANK {lr} has no GPU: this machine has {count} CUDA device(s); start at "
                                   f"most {count} process(es) per node (one per GPU)")
        torch.cuda.set_device(lr)
    timeout = _rendezvous_timeout()
    # torchrun's agent already hosts the store: every rank is its client (as torch's env:// rendezvous does)
    agent_store = os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == str(True)
    try:
        store = dist.TCPStore(addr, port, world_size=world, is_master=me == 0 and not agent_store,
                              timeout=timedelta(seconds=timeout), wait_for_workers=True)
    except (dist.DistError, RuntimeError, OSError) as err:
        logger.debug("rendezvous error: %s: %s", type(err).__name__, err)
        raise DistributedError(
            f"rendezvous failed: rank {me} of {world} could not meet the other ranks at {addr}:{port} within "
            f"{timeout:g} s; start every rank with the same endpoint (torchrun --rdzv-endpoint or MASTER_ADDR/"
            f"MASTER_PORT), reachable from every node and not used by another job ({RENDEZVOUS_TIMEOUT_ENV} sets "
            "the wait)"
        ) from None
    store.set_timeout(COLLECTIVE_TIMEOUT)
    dist.init_process_group(backend_for(device), store=store, rank=me, world_size=world, timeout=COLLECTIVE_TIMEOUT)
    logger.debug("rank %d of %d joined (%s, %s)", me, world, backend_for(device), device)


@contextlib.contextmanager
def process_group(device="cpu") -> Iterator[bool]:
    """Join the ``torchrun`` job of the environment for the duration of the block (yields True), backend
    :func:`backend_for` ``device``; a no-op (yields False) without one, with ``WORLD_SIZE=1`` (so a 1-process
    ``torchrun`` is a plain run) or when a process group exists already.

    In a rank started by :func:`sril_trl.launcher.launch_command` (``SRIL_LAUNCH_DIR`` set), the rank's report
    is saved for the launcher (:func:`save_rank_report`); an error that only says another rank died (a peer's
    connection lost) ends the rank quietly (exit code 3): the launcher names the rank that died and how.
    """
    if is_initialized() or env_world_size() <= 1:
        yield False
        return
    _init_from_env(device)
    launch_dir = os.environ.get(LAUNCH_DIR_ENV)
    try:
        if launch_dir:
            write_rank_pid(launch_dir)
        yield True
    except BaseException as err:
        if launch_dir and isinstance(err, Exception):
            report = save_rank_report(launch_dir, err)
            if report is not None and report["lost"]:
                logger.debug("rank %d stops: %s: %s", rank(), type(err).__name__, err)
                raise SystemExit(LOST_PEER_EXIT) from None
        raise
    finally:
        dist.destroy_process_group()


# -- reports of launched ranks (sril_trl.launcher) -------------------------------------------------------


def describe_exit(exitcode: int) -> str:
    """How a process ended, from its exit code (negative: the signal that killed it).

    Examples:
        >>> describe_exit(-9), describe_exit(3)
        ('was killed by SIGKILL', 'exited with code 3')
    """
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"was killed by {name}"
    return f"exited with code {exitcode}"


def _env_rank() -> int:
    return int(os.environ.get("RANK", "0") or 0)


def write_rank_pid(folder: str | os.PathLike) -> None:
    """Record this rank's pid in ``folder`` (``rankR.pid``), for the ranks that look for dead peers."""
    with contextlib.suppress(OSError):
        Path(folder, f"rank{_env_rank()}.pid").write_text(str(os.getpid()))


def process_exit(pid: int) -> tuple[bool, int | None]:
    """(has process ``pid`` ended, its exit code if known: negative for a signal). A process that ended but
    was not reaped yet (a zombie) tells its exit status in ``/proc/PID/stat`` (Linux); one that is gone, nothing."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True, None
    except OSError:
        return False, None
    fields = text.rsplit(")", 1)[-1].split()
    if not fields or fields[0] not in ("Z", "X", "x"):
        return False, None
    if len(fields) > 49 and fields[49].lstrip("-").isdigit():
        status = int(fields[49])
        return True, -(status & 0x7F) if status & 0x7F else status >> 8
    return True, None


def _dead_peers(folder: Path, wait: float) -> dict[int, int | None]:
    """``{rank: exit code or None}`` of the other ranks of ``folder`` that have ended, waiting up to ``wait``
    seconds for one to (a peer's lost connection is seen a moment before its process has ended)."""
    me = _env_rank()
    pids = {}
    for marker in folder.glob("rank*.pid"):
        with contextlib.suppress(ValueError, OSError):
            r = int(marker.name[4:-4])
            if r != me:
                pids[r] = int(marker.read_text())
    deadline = time.monotonic() + wait
    while True:
        dead = {}
        for r, pid in sorted(pids.items()):
            ended, code = process_exit(pid)
            if ended:
                dead[r] = code
        if dead or time.monotonic() >= deadline or not pids:
            return dead
        time.sleep(0.02)


def _may_be_a_lost_peer(err: BaseException) -> bool:
    """Errors a collective raises when a peer is gone (gloo/nccl: RuntimeError or DistError), not UserErrors."""
    from sril_trl.errors import UserError

    return isinstance(err, (RuntimeError, ConnectionError, dist.DistError)) and not isinstance(err, UserError)


def save_rank_report(folder: str | os.PathLike, err: BaseException) -> dict | None:
    """Save, in ``folder`` (``rankR.pkl``), the error that stops this rank: ``{"time", "error", "lost"}``, where
    ``lost`` maps the peers that had already ended (a communication error then only says that they did) to
    their exit codes (None: unknown). Returns the report (None if it could not be written)."""
    folder = Path(folder)
    lost = _dead_peers(folder, PEER_EXIT_WAIT_S) if _may_be_a_lost_peer(err) else {}
    report = {"time": time.time(), "error": picklable_error(err), "lost": lost}
    try:
        (folder / f"rank{_env_rank()}.pkl").write_bytes(pickle.dumps(report))
    except Exception:  # noqa: BLE001 - the report is a courtesy: the rank fails anyway
        return None
    return report


def read_rank_reports(folder: str | os.PathLike) -> dict[int, dict]:
    """``{rank: report}`` of the ranks that saved one in ``folder`` (:func:`save_rank_report`)."""
    reports = {}
    for path in Path(folder).glob("rank*.pkl"):
        with contextlib.suppress(Exception):
            report = pickle.loads(path.read_bytes())
            if isinstance(report, dict):
                reports[int(path.name[4:-4])] = report
    return reports


# -- seeds, shards and collectives ---------------------------------------------------------------------


def rank_seed(seed: int, rank: int, stream: str, step: int = 0) -> int:
    """A 63-bit seed of (run seed, rank, stream name, step): independent streams per rank."""
    digest = hashlib.blake2b(f"{seed}/{rank}/{stream}/{step}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


def shard(items: Sequence, rank: int | None = None, world: int | None = None) -> list:
    """This rank's share of ``items``: every ``world``-th one starting at ``rank`` (all of them in one process)."""
    if rank is None:
        rank = dist.get_rank() if is_initialized() else 0
    return list(items)[rank :: world_size() if world is None else world]


def gather_to_main(obj: Any) -> list | None:
    """Every rank's ``obj`` in rank order on rank 0 (None on the others)."""
    if world_size() == 1:
        return [obj]
    out = [None] * world_size() if is_main() else None
    dist.gather_object(obj, out, dst=0)
    return out


def all_gather(obj: Any) -> list:
    """Every rank's ``obj`` in rank order, on every rank."""
    if world_size() == 1:
        return [obj]
    out = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_from_main(obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank."""
    if world_size() == 1:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def run_on_main(fn: Callable[[], Any]) -> Any:
    """``fn()`` run on rank 0 only; its value is returned on every rank, and its exception raised on every
    rank (so no rank waits for one that has given up)."""
    if world_size() == 1:
        return fn()
    outcome = None
    if is_main():
        try:
            outcome = ("ok", fn())
        except Exception as err:  # noqa: BLE001 - re-raised below, on every rank
            outcome = ("error", picklable_error(err))
    kind, value = broadcast_from_main(outcome)
    if kind == "error":
        raise value
    return value


def all_reduce_mean(tensor: torch.Tensor) -> torch.Tensor:
    """The mean of ``tensor`` over the ranks (in place)."""
    if world_size() > 1:
        dist.all_reduce(tensor)
        tensor /= world_size()
    return tensor


def barrier() -> None:
    if world_size() > 1:
        dist.barrier()


def fingerprint(module: torch.nn.Module) -> str:
    """sha256 of a module's parameters (names, dtypes and bytes)."""
    digest = hashlib.sha256()
    for name, p in module.named_parameters():
        digest.update(name.encode())
        digest.update(str(p.dtype).encode())
        digest.update(p.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def check_replicas(module: torch.nn.Module, step: int) -> list[str]:
    """Every rank's :func:`fingerprint` of ``module``; :class:`DistributedError` on every rank when they differ."""
    prints = all_gather(fingerprint(module))
    if len(set(prints)) > 1:
        bad = [r for r, p in enumerate(prints) if p != prints[0]]
        raise DistributedError(f"after step {step} the weights of rank(s) {bad} differ from rank 0's: the "
                               "data-parallel replicas diverged (a rank-dependent parameter update?)")
    return prints


def picklable_error(err: BaseException) -> BaseException:
    """``err`` if it survives pickling (to be sent to another rank), else a :class:`DistributedError` with its text."""
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:  # noqa: BLE001 - any exception object that does not round-trip
        return DistributedError(f"{type(err).__name__}: {err}")


# -- data-parallel loss -------------------------------------------------------------------------------


class DataParallelLoss(torch.nn.Module):
    """A TorchRL ``LossModule`` under :class:`~torch.nn.parallel.DistributedDataParallel`: calling it computes
    this rank's loss tensordict, and the backward pass of its total averages the gradients over the ranks.

    DDP reduces the gradients of the parameters of the module it wraps, during backward, only after a forward
    through it; the loss module is that boundary (TorchRL's ``Trainer`` does the same privately,
    ``torchrl.trainers._execution._LossForwarder``). ``device``: ``cpu`` (gloo) or this rank's CUDA device.
    Wrap the loss before its first backward pass (gradients of a module that had one before DDP hooked it were
    seen not to be reduced).
    """

    def __init__(self, loss_module: torch.nn.Module, device) -> None:
        from torch.nn.parallel import DistributedDataParallel

        super().__init__()
        device = torch.device(device)
        kwargs = {"device_ids": [device.index]} if device.type == "cuda" else {}
        # buffers are broadcast from rank 0 at every forward only where training changes them (BatchNorm
        # running statistics); the normalization stats and tables of the policies are constants
        tracked = any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.track_running_stats
                      for m in loss_module.modules())
        self.ddp = DistributedDataParallel(_LossForward(loss_module), broadcast_buffers=tracked,
                                           gradient_as_bucket_view=True, **kwargs)

    def forward(self, batch):
        return self.ddp(batch)


class _LossForward(torch.nn.Module):
    def __init__(self, loss_module: torch.nn.Module) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch):
        return self.loss_module(batch)
