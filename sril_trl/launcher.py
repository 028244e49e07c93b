"""Starting N local ranks with torch's elastic agent (what ``torchrun --standalone --nproc-per-node N`` runs).

:func:`launch` runs a function on N local ranks (each in the process group of them, one torch thread) and returns
rank 0's result; the exception of the rank that failed first is re-raised in the caller as it was.
:func:`launch_command` runs ``python -m sril_trl ARGV`` on N local ranks (``sril train --nproc N``). Both refuse
more ranks than the machine runs side by side (:func:`check_local_processes`).

Examples:
    >>> from sril_trl import distributed, launcher
    >>> launcher.launch(distributed.world_size, nproc=2, start_method="fork")
    2
    >>> launcher.check_local_processes(10_000, "cpu", "--nproc")
    Traceback (most recent call last):
    ...
    sril_trl.errors.DistributedError: --nproc 10000 exceeds the ... CPU cores this process may use; use at most ... (one single-threaded process per core)
"""
from __future__ import annotations

import contextlib
import logging
import os
import pickle
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import torch

from sril_trl.distributed import picklable_error, process_group
from sril_trl.errors import DistributedError

__all__ = ["available_processes", "check_local_processes", "launch", "launch_command"]

logger = logging.getLogger(__name__)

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
def _agent_scope() -> Iterator[None]:
    """Around an elastic agent: its loggers quiet (it logs each failed rank's traceback; the launcher re-raises
    the error itself) unless debugging; the signal handlers it installs removed afterwards (Ctrl-C is a
    KeyboardInterrupt again); a signal that stopped it is a KeyboardInterrupt."""
    import signal

    from torch.distributed.elastic.multiprocessing.api import SignalException

    names = [n for n in list(logging.root.manager.loggerDict)
             if n.startswith(("torch.distributed.elastic", "torch.multiprocessing", "torchelastic"))]
    names += ["torch.distributed.elastic", "torch.multiprocessing"]
    levels = {n: logging.getLogger(n).level for n in names}
    if not logger.isEnabledFor(logging.DEBUG):
        for n in names:
            logging.getLogger(n).setLevel(logging.CRITICAL)
    signals = [getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT") if hasattr(signal, n)]
    handlers = {sig: signal.getsignal(sig) for sig in signals}
    try:
        yield
    except SignalException as err:
        raise KeyboardInterrupt(str(err)) from None
    finally:
        for n, level in levels.items():
            logging.getLogger(n).setLevel(level)
        with contextlib.suppress(ValueError):  # only the main thread may set handlers
            for sig, handler in handlers.items():
                signal.signal(sig, handler)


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
        path.write_bytes(pickle.dumps((time.time(), picklable_error(err))))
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
    with tempfile.TemporaryDirectory(prefix="sril_launch_") as error_dir, _agent_scope():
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
    with _agent_scope():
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
