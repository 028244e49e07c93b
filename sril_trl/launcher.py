"""Starting N local ranks with torch's elastic agent (what ``torchrun --standalone --nproc-per-node N`` runs).

:func:`launch` runs a function on N local ranks (each in the process group of them, one torch thread) and returns
rank 0's result; the exception of the rank that failed first is re-raised in the caller as it was.
:func:`launch_command` runs ``python -m sril_trl ARGV`` on N local ranks (``sril train --nproc N``). Both refuse
more ranks than the machine runs side by side (:func:`check_local_processes`). :func:`sigterm_as_interrupt` makes a
``kill PID`` (SIGTERM) of a process that started workers of its own stop them as Ctrl-C does.

A rank that dies without an error (killed by a signal: ``kill -9``, the OOM killer) is named, with how it ended,
as :class:`RankDiedError` (``rank 1 of 2 was killed by SIGKILL; the other ranks were stopped``), not the ranks
that then lost their connection to it: each rank leaves a report in the launch's folder (its pid, and the
error that stopped it with the peers that had died by then, :func:`~sril_trl.distributed.save_rank_report`).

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
import signal
import sys
import tempfile
import threading
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import torch

from sril_trl import distributed
from sril_trl.distributed import describe_exit, process_group
from sril_trl.errors import DistributedError

__all__ = ["available_processes", "check_local_processes", "launch", "launch_command", "RankDiedError",
           "sigterm_as_interrupt"]

logger = logging.getLogger(__name__)


class RankDiedError(DistributedError):
    """A launched rank ended without an error message (killed by a signal, or an exit code), the first to fail:
    ``rank`` of ``nproc``, ``how`` it ended (``"was killed by SIGKILL"``; :func:`~sril_trl.distributed.describe_exit`)."""

    def __init__(self, rank: int, nproc: int, how: str, pid: int | None = None) -> None:
        self.rank, self.nproc, self.how, self.pid = rank, nproc, how, pid
        who = f"rank {rank} of {nproc}" + (f" (pid {pid})" if pid else "")
        super().__init__(f"{who} {how}; the other ranks were stopped")

    def __reduce__(self):
        return type(self), (self.rank, self.nproc, self.how, self.pid)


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


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside, SIGTERM raises ``KeyboardInterrupt`` in the main thread (as the elastic agent's handler does for
    :func:`launch`), so that a process holding workers of its own stops them on ``kill PID`` as on Ctrl-C, instead
    of dying at once and leaving them running (and holding their locks). The previous handler is restored on
    leaving; outside the main thread this is a no-op (only it may set handlers).

    Examples:
        >>> import os, signal
        >>> from sril_trl.launcher import sigterm_as_interrupt
        >>> before = signal.getsignal(signal.SIGTERM)
        >>> try:
        ...     with sigterm_as_interrupt():
        ...         os.kill(os.getpid(), signal.SIGTERM)
        ... except KeyboardInterrupt as err:
        ...     print(err)
        terminated by SIGTERM
        >>> signal.getsignal(signal.SIGTERM) is before
        True
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"terminated by {signal.Signals(signum).name}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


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
    # the agent stops the ranks with SIGTERM: at once (a forked rank inherits the agent's handler, whose
    # exception an episode's error handling would catch, leaving the rank running until the agent's SIGKILL)
    with contextlib.suppress(ValueError):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.environ.pop(distributed.LAUNCH_DIR_ENV, None)  # this launch's reports go to error_dir, not an outer one's
    torch.set_num_threads(1)
    if forked:  # a lock held by one of the parent's threads at fork time would never be released here
        from tqdm import tqdm
        from tqdm.std import TqdmDefaultWriteLock

        tqdm.set_lock(TqdmDefaultWriteLock())
    saved = False
    try:
        with process_group(device):
            distributed.write_rank_pid(error_dir)
            try:
                return fn(*args)
            except BaseException as err:
                # saved before leaving the group: the other ranks see this one go only after
                saved = distributed.save_rank_report(error_dir, err) is not None
                raise
    except BaseException as err:
        if not saved:
            distributed.save_rank_report(error_dir, err)
        raise


def _pids(error_dir: str) -> dict[int, int]:
    pids = {}
    for marker in Path(error_dir).glob("rank*.pid"):
        with contextlib.suppress(ValueError, OSError):
            pids[int(marker.name[4:-4])] = int(marker.read_text())
    return pids


class _ExitWatcher:
    """Records how, and in which order, the launched ranks end (``ended``: rank -> exit code, None if unknown,
    in the order seen), by polling their pids (``rankR.pid`` in ``error_dir``) every ``interval`` seconds while
    the agent runs. A rank that ended is a zombie until the agent reaps it, and its exit status can be read
    without reaping it (:func:`~sril_trl.distributed.process_exit`). Torch's agent reports only the first
    failure its join finds: when the store's host is killed and a peer crashes in a collective a moment later,
    the agent may list the crash alone, and this record still names the rank killed first."""

    def __init__(self, error_dir: str, nproc: int, interval: float = 0.01) -> None:
        self.error_dir, self.nproc, self.interval = error_dir, nproc, interval
        self.ended: dict[int, int | None] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="sril-rank-exits", daemon=True)

    def _watch(self) -> None:
        pids: dict[int, int] = {}
        while not self._stop.wait(self.interval):
            if len(pids) < self.nproc:  # the ranks write their pids once their process group is up
                pids = _pids(self.error_dir)
            for rank, pid in pids.items():
                if rank not in self.ended:
                    ended, code = distributed.process_exit(pid)
                    if ended:
                        self.ended[rank] = code

    def __enter__(self) -> "_ExitWatcher":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


#: the exit codes of a rank that crashed (not killed from outside): after a killed peer, a consequence
_CRASHES = (-signal.SIGSEGV, -signal.SIGABRT, -signal.SIGBUS)


def _first_failure(error_dir: str, failure, nproc: int, watched: dict[int, int | None] | None = None
                   ) -> tuple[str, Any]:
    """What stopped a launch: ``("error", (rank, exception))``, the earliest error a rank raised by itself
    (not a lost connection to a rank that had died), else ``("died", RankDiedError)``, the rank that ended
    without an error (a signal; one killed from outside before one that crashed, which can follow it), else
    ``("error", ...)`` the earliest error at all, else ``("unknown", ...)``. ``watched``: how the ranks ended, in
    the order they did (:class:`_ExitWatcher`), which names the ranks the agent did not list."""
    reports = distributed.read_rank_reports(error_dir)
    watched = watched or {}
    # the order they ended in where it was seen, then the order the agent saw them in
    order = [*watched, *(int(r) for r in failure.failures if int(r) not in watched)]
    agent = {int(r): f.exitcode for r, f in failure.failures.items()}
    exits = {r: agent.get(r) if agent.get(r) is not None else watched.get(r) for r in order}
    exits = {r: code for r, code in exits.items() if code is not None}
    pids = _pids(error_dir)
    own = sorted((rep["time"], r) for r, rep in reports.items() if not rep.get("lost"))
    if own:
        r = own[0][1]
        return "error", (r, reports[r]["error"])
    # ranks that ended without reporting an error: first those a failing rank saw gone (its error only said so),
    # then those the agent reported, a signal other than its own SIGTERM (it stops the others so) first
    seen_gone: dict[int, int | None] = {}
    for _, r in sorted((rep["time"], r) for r, rep in reports.items()):
        for peer, code in reports[r]["lost"].items():
            if peer not in reports and seen_gone.get(peer) is None:
                seen_gone[peer] = code
    silent = [r for r in exits if r not in reports and exits[r] != 0]
    # stable, so the order they ended in within each class: a rank's own signal, then a crash (a gloo collective
    # can crash a rank whose peer, the store's host, was killed), then the agent's SIGTERM
    by_agent = sorted(silent, key=lambda r: (exits[r] == -signal.SIGTERM, exits[r] in _CRASHES))
    candidates = [*seen_gone, *by_agent]
    if candidates:
        r = candidates[0]
        code = exits[r] if exits.get(r) not in (None, 0) else seen_gone.get(r)
        how = describe_exit(code) if code is not None else "ended without an error message"
        return "died", RankDiedError(r, nproc, how, pids.get(r))
    if reports:
        r = min(reports, key=lambda r: reports[r]["time"])
        return "error", (r, reports[r]["error"])
    return "unknown", None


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
        watcher = _ExitWatcher(error_dir, nproc)
        try:
            with watcher:
                results = elastic_launch(_launch_config(nproc, start_method), _run_rank)(
                    fn, args, str(device), error_dir, start_method == "fork")
        except ChildFailedError as failure:
            kind, found = _first_failure(error_dir, failure, nproc, watcher.ended)
            if kind == "error":
                raise found[1] from None
            if kind == "died":
                raise found from None
            r = min(failure.failures)
            raise RankDiedError(r, nproc, describe_exit(failure.failures[r].exitcode) + " without an error message"
                                ) from None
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
    with tempfile.TemporaryDirectory(prefix="sril_launch_") as report_dir, _agent_scope(), \
            _environ(distributed.LAUNCH_DIR_ENV, report_dir):
        watcher = _ExitWatcher(report_dir, nproc)
        try:
            with watcher:
                elastic_launch(_launch_config(nproc, "spawn"), sys.executable)("-m", "sril_trl", *argv)
        except ChildFailedError as failure:
            codes = {int(r): f.exitcode for r, f in failure.failures.items()}
            kind, found = _first_failure(report_dir, failure, nproc, watcher.ended)
            if kind == "died":
                raise found from None
            if kind == "error":
                r = found[0]
                if codes.get(r) == 2:  # a one-line error, already printed by the rank
                    return 2
            elif 2 in codes.values():
                return 2
            else:
                r = min(codes)
            raise DistributedError(f"rank {r} of {nproc} failed with exit code {codes.get(r)} (its output is above); "
                                   "the other ranks were stopped") from None
        except RendezvousError as err:
            raise DistributedError(f"rendezvous failed: the {nproc} local ranks did not meet: {err}") from None
    return 0


@contextlib.contextmanager
def _environ(name: str, value: str) -> Iterator[None]:
    """``os.environ[name] = value`` for the block (the ranks the agent starts inherit it)."""
    before = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before
