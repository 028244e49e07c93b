"""torch.distributed plumbing: joining a ``torchrun`` job, rank seeding, collectives on Python objects, DDP
around a loss, and a local launcher (torch's elastic agent, the one ``torchrun`` runs).

Without a process group every helper is the single-process identity (world size 1, rank 0: ``shard`` keeps
everything, ``gather_to_main`` returns ``[obj]``, ``run_on_main`` just calls), so code written with them runs
unchanged in one process.

- :func:`process_group` joins the job that ``torchrun`` (or ``RANK``/``WORLD_SIZE``/``MASTER_ADDR``/
  ``MASTER_PORT``) describes: backend gloo on CPU, nccl on CUDA (one GPU per local rank). A rendezvous that
  does not complete within ``SRIL_RENDEZVOUS_TIMEOUT`` seconds (default 300) is a :class:`DistributedError`.
- :func:`launch` runs a function on N local ranks and returns rank 0's result (the exception of the rank that
  failed first is re-raised as it was); :func:`launch_command` runs ``python -m sril_trl ...`` on N local ranks
  (``sril train --nproc N``).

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
    >>> distributed.check_local_processes(10_000, "cpu", "--nproc")
    Traceback (most recent call last):
    ...
    sril_trl.errors.DistributedError: --nproc 10000 exceeds the ... CPU cores this process may use; use at most ... (one single-threaded process per core)
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import pickle
import sys
import tempfile
import time
import uuid
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import torch
import torch.distributed as dist

from sril_trl.errors import DistributedError

__all__ = ["DistributedError", "is_initialized", "world_size", "rank", "local_rank", "is_main", "env_world_size",
           "process_group", "backend_for", "rank_device", "rank_seed", "shard", "gather_to_main", "all_gather",
           "broadcast_from_main", "run_on_main", "all_reduce_mean", "barrier", "fingerprint", "check_replicas",
           "DataParallelLoss", "available_processes", "check_local_processes", "launch", "launch_command"]

logger = logging.getLogger(__name__)

RENDEZVOUS_TIMEOUT_ENV = "SRIL_RENDEZVOUS_TIMEOUT"
DEFAULT_RENDEZVOUS_TIMEOUT_S = 300.0
#: how long a collective may wait for the other ranks (a rank that died is noticed by torchrun's agent first)
COLLECTIVE_TIMEOUT = timedelta(minutes=30)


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
    ``torchrun`` is a plain run) or when a process group exists already."""
    if is_initialized() or env_world_size() <= 1:
        yield False
        return
    _init_from_env(device)
    try:
        yield True
    finally:
        dist.destroy_process_group()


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
            outcome = ("error", _picklable(err))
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


def _picklable(err: BaseException) -> BaseException:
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
        self.ddp = DistributedDataParallel(_LossForward(loss_module), **kwargs)

    def forward(self, batch):
        return self.ddp(batch)


class _LossForward(torch.nn.Module):
    def __init__(self, loss_module: torch.nn.Module) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch):
        return self.loss_module(batch)


# -- local launches -----------------------------------------------------------------------------------


def available_processes(device="cpu") -> int:
    """How many ranks this machine runs side by side: one per usable CPU core, or one per GPU."""
    if torch.device(device).type == "cuda":
        return torch.cuda.device_count()
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def check_local_processes(n: int, device="cpu", option: str = "--nproc") -> None:
    """:class:`DistributedError` unless ``n`` ranks fit this machine (:func:`available_processes`)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise DistributedError(f"{option} must be an integer >= 1, got {n!r}")
    limit = available_processes(device)
    if n > limit:
        if torch.device(device).type == "cuda":
            raise DistributedError(f"{option} {n} exceeds the {limit} CUDA device(s) of this machine; use at most "
                                   f"{limit} (one process per GPU)")
        raise DistributedError(f"{option} {n} exceeds the {limit} CPU cores this process may use; use at most {limit} "
                               "(one single-threaded process per core)")


def _launch_config(nproc: int, start_method: str):
    from torch.distributed.launcher.api import LaunchConfig

    # torchrun --standalone: a c10d rendezvous on a free local port
    return LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=nproc, run_id=f"sril-{uuid.uuid4().hex[:12]}",
                        rdzv_backend="c10d", rdzv_endpoint="localhost:0", max_restarts=0, monitor_interval=0.05,
                        start_method=start_method)


@contextlib.contextmanager
def _quiet_launcher() -> Iterator[None]:
    """The elastic agent logs each failed rank's traceback; the launcher re-raises the error itself."""
    if logger.isEnabledFor(logging.DEBUG):
        yield
        return
    names = [n for n in list(logging.root.manager.loggerDict)
             if n.startswith(("torch.distributed.elastic", "torch.multiprocessing"))]
    names += ["torch.distributed.elastic", "torch.multiprocessing"]
    saved = {n: logging.getLogger(n).level for n in names}
    for n in names:
        logging.getLogger(n).setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for n, level in saved.items():
            logging.getLogger(n).setLevel(level)


def _run_rank(fn: Callable, args: tuple, device, error_dir: str, forked: bool) -> Any:
    """One launched rank: one torch thread, the job's process group, ``fn(*args)``; an exception is saved for
    the launcher (which re-raises the first one) before the rank fails."""
    torch.set_num_threads(1)
    if forked:  # a lock held by one of the parent's threads at fork time would never be released here
        from tqdm import tqdm
        from tqdm.std import TqdmDefaultWriteLock

        tqdm.set_lock(TqdmDefaultWriteLock())
    saved = False
    try:
        with process_group(device):
            try:
                return fn(*args)
            except BaseException as err:
                # saved before leaving the group: the other ranks see this one go only after
                saved = _save_error(error_dir, err)
                raise
    except BaseException as err:
        if not saved:
            _save_error(error_dir, err)
        raise


def _save_error(error_dir: str, err: BaseException) -> bool:
    with contextlib.suppress(Exception):
        path = Path(error_dir) / f"rank{os.environ.get('RANK', '0')}.pkl"
        path.write_bytes(pickle.dumps((time.time(), _picklable(err))))
    return True


def _first_error(error_dir: str, failure) -> BaseException:
    found = []
    for path in Path(error_dir).glob("rank*.pkl"):
        with contextlib.suppress(Exception):
            found.append(pickle.loads(path.read_bytes()))
    if found:  # the earliest is the cause; later ones are ranks that lost their peers
        return min(found, key=lambda item: item[0])[1]
    ranks = sorted(failure.failures)
    first = failure.failures[ranks[0]]
    how = f"signal {first.signal_name()}" if first.exitcode < 0 else f"exit code {first.exitcode}"
    return DistributedError(f"rank {ranks[0]} of the local launch failed ({how}) without an error message")


def launch(fn: Callable, *args, nproc: int, device="cpu", start_method: str = "spawn") -> Any:
    """Run ``fn(*args)`` on ``nproc`` local ranks (each in a process group of them, one torch thread) and return
    rank 0's result. Started by torch's elastic agent, as ``torchrun --standalone`` does.

    ``start_method="fork"`` starts in milliseconds but is only safe for work that does not render (an EGL
    context does not survive a fork); ``"spawn"`` re-imports everything (seconds). The exception of the rank that
    failed first is re-raised here; the other ranks are stopped.
    """
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.elastic.rendezvous import RendezvousError
    from torch.distributed.launcher.api import elastic_launch

    check_local_processes(nproc, device, "nproc")
    with tempfile.TemporaryDirectory(prefix="sril_launch_") as error_dir, _quiet_launcher():
        try:
            results = elastic_launch(_launch_config(nproc, start_method), _run_rank)(
                fn, args, str(device), error_dir, start_method == "fork")
        except ChildFailedError as failure:
            raise _first_error(error_dir, failure) from None
        except RendezvousError as err:
            raise DistributedError(f"rendezvous failed: the {nproc} local ranks did not meet: {err}") from None
    return results[0]


def launch_command(argv: Sequence[str], nproc: int, device="cpu") -> int:
    """Run ``python -m sril_trl ARGV`` on ``nproc`` local ranks (``torchrun --standalone --nproc-per-node
    NPROC -m sril_trl ARGV``); returns 0, or 2 when a rank reported an error (printed by that rank)."""
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.elastic.rendezvous import RendezvousError
    from torch.distributed.launcher.api import elastic_launch

    check_local_processes(nproc, device)
    with _quiet_launcher():
        try:
            elastic_launch(_launch_config(nproc, "spawn"), sys.executable)("-m", "sril_trl", *argv)
        except ChildFailedError as failure:
            codes = {r: f.exitcode for r, f in failure.failures.items()}
            if 2 in codes.values():  # a one-line error, already printed by the rank
                return 2
            r = min(codes)
            raise DistributedError(f"rank {r} of {nproc} failed with exit code {codes[r]} (its output is above); "
                                   "the other ranks were stopped") from None
        except RendezvousError as err:
            raise DistributedError(f"rendezvous failed: the {nproc} local ranks did not meet: {err}") from None
    return 0
