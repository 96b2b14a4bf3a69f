"""Worker processes that never hang: a dead worker is an error, an interrupt stops them all.

``multiprocessing.Pool`` waits forever for a task whose worker died (SIGKILL, the out-of-memory
killer), and forking a process that already runs threads or has Python signal handlers installed
(torch, onnxruntime, Ray and Lightning all do) can leave a child blocked on a lock no thread will
release. So every process pool in dbff is built here, on ``concurrent.futures.ProcessPoolExecutor``
(which raises ``BrokenProcessPool`` when a worker dies) with workers started by a fork server (a
clean single-threaded process; ``spawn`` where there is none), never forked from the caller.

Each worker ignores SIGINT (the parent handles Ctrl-C and stops its workers), takes the default
SIGTERM action whatever the parent had installed, and exits on its own within a second when the
process that made the pool goes away, so a killed command leaves no orphan behind.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from dbff.errors import WorkerDied

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

ORPHAN_POLL_S = 0.5
"""How often a worker checks that the process which started it is still there."""


def start_method() -> str:
    """``forkserver`` where the platform has it (Linux, macOS), else ``spawn``: never ``fork``."""
    return "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"


def _process_alive(pid: int) -> bool:
    """Whether process ``pid`` is there and not a zombie (a killed process not yet reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:  # no /proc (macOS): kill(0) is all there is
        return True


def _watch_owner(owner: int) -> None:
    while True:
        time.sleep(ORPHAN_POLL_S)
        if not _process_alive(owner):
            os._exit(1)  # the command that started us is gone: nobody will read our results


def _worker_start(owner: int, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # Watch the process that made the pool, not our parent: a fork server outlives its clients.
    threading.Thread(target=_watch_owner, args=(owner,), daemon=True, name="dbff-owner-watch").start()
    if initializer is not None:
        initializer(*initargs)


def _describe_exit(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (the out-of-memory killer sends SIGKILL)" if -code == signal.SIGKILL else ""
        return f"killed by {name}{hint}"
    return f"exit code {code}"


class WorkerPool:
    """A process pool for ``what`` (e.g. "simulate"); use as a context manager.

    ``map_ordered`` yields results in order with at most ``window`` tasks in flight. A dead worker
    raises :class:`~dbff.errors.WorkerDied` naming ``what`` and how the worker ended; leaving the
    block early (an error, Ctrl-C, a generator closed) kills the workers instead of waiting for
    their tasks."""

    def __init__(self, workers: int, what: str, initializer: Callable[..., None] | None = None,
                 initargs: tuple = ()) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self.what = what
        self._ex = ProcessPoolExecutor(workers, mp_context=mp.get_context(start_method()),
                                       initializer=_worker_start, initargs=(os.getpid(), initializer, initargs))
        self._seen: dict[int, Any] = {}  # pid -> Process, kept to report how a dead worker ended

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(kill=exc_type is not None)

    def submit(self, fn: Callable[..., R], *args: Any) -> Future:
        try:
            fut = self._ex.submit(fn, *args)
        except BrokenProcessPool as e:
            raise self._died() from e
        self._seen.update(getattr(self._ex, "_processes", None) or {})
        return fut

    def result(self, fut: Future) -> Any:
        """The future's result; a dead worker becomes :class:`WorkerDied`."""
        try:
            return fut.result()
        except BrokenProcessPool as e:
            raise self._died() from e

    def map_ordered(self, fn: Callable[[T], R], items: Iterable[T], window: int | None = None) -> Iterator[R]:
        """``fn(item)`` for every item, in order, ``window`` (default 2 x workers) in flight."""
        window = window or 2 * self.workers
        todo = iter(items)
        pending: deque[Future] = deque()
        for item in todo:
            pending.append(self.submit(fn, item))
            if len(pending) >= window:
                break
        while pending:
            out = self.result(pending.popleft())
            for item in todo:
                pending.append(self.submit(fn, item))
                break
            yield out

    def pids(self) -> list[int]:
        """The process ids of the workers running now."""
        return sorted(getattr(self._ex, "_processes", None) or {})

    def _died(self) -> WorkerDied:
        # The executor's manager thread reaps the workers of a broken pool; reading an exit code
        # while it does races with it (a fork-server child's code can be read once: the loser
        # sees end-of-file and reports 255), so wait for it first.
        manager = getattr(self._ex, "_executor_manager_thread", None)
        if manager is not None and manager is not threading.current_thread():
            manager.join(timeout=10)
        time.sleep(0.05)  # let the dead process be reaped so its exit code is known
        dead = [(pid, p.exitcode) for pid, p in self._seen.items() if p.exitcode not in (None, 0)]
        how = "; ".join(f"worker {pid} {_describe_exit(code)}" for pid, code in dead) or "a worker process died"
        return WorkerDied(f"{self.what}: {how}; nothing of the unfinished work was kept, rerun the same command")

    def close(self, kill: bool = False) -> None:
        """Shut down; ``kill``: end the workers now instead of letting them finish their tasks."""
        if kill:
            for p in list((getattr(self._ex, "_processes", None) or {}).values()):
                try:
                    p.kill()
                except (OSError, AttributeError):  # already gone
                    pass
        self._ex.shutdown(wait=True, cancel_futures=True)


def map_ordered(fn: Callable[[T], R], items: Iterable[T], workers: int, what: str,
                initializer: Callable[..., None] | None = None, initargs: tuple = (),
                window: int | None = None) -> Iterator[R]:
    """``fn(item)`` for each item in order, on ``workers`` processes (see :class:`WorkerPool`)."""
    with WorkerPool(workers, what, initializer, initargs) as pool:
        yield from pool.map_ordered(fn, items, window)
