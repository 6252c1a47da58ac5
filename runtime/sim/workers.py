"""Local worker processes for `simulate --jobs J` / `sweep --jobs J` that behave.

* `--jobs` is capped (`cap_jobs`): at the number of sessions (a worker per session at most) and at
  `JOBS_PER_CPU` × the CPUs this process may use (the sessions are CPU-bound: more processes only
  add memory and switching); the CLI says when it capped.
* Ctrl-C and SIGTERM reach the parent (workers ignore SIGINT, which a terminal sends to the whole
  process group); the parent then terminates every worker it started, at once, and the
  simulation reports the chunks completed so far.
* Workers die with their parent, even a SIGKILLed one: on Linux the kernel sends them SIGKILL
  when the parent dies (`PR_SET_PDEATHSIG`); elsewhere a thread in each worker watches the parent.
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from concurrent.futures import Future
    from multiprocessing.process import BaseProcess

JOBS_PER_CPU = 2  # a cap, not a recommendation: the sessions are CPU-bound, J = CPUs is best
STOP_GRACE_S = 2.0  # a terminated worker has this long to exit before it is killed
IN_FLIGHT_PER_WORKER = 2  # chunks queued per worker: enough to keep it busy, few to lose on Ctrl-C
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_PARENT_POLL_S = 0.5

Item = TypeVar("Item")
Result = TypeVar("Result")


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def cap_jobs(jobs: int, sessions: int, asked: str | None = None) -> tuple[int, str | None]:
    """The number of worker processes to start for `jobs` asked (`asked`: how the user wrote it,
    default `--jobs J`) for `sessions` sessions, and why it is fewer (or None)."""
    cpus = usable_cpus()
    limit = JOBS_PER_CPU * cpus
    option = asked or f"--jobs {jobs}"
    if jobs > sessions and sessions <= limit:
        return sessions, f"{option} capped at {sessions}: one worker per session is the most that helps"
    if jobs > limit:
        return (
            limit,
            f"{option} capped at {limit} ({JOBS_PER_CPU} × the {cpus} CPUs this process may use): "
            "the sessions are CPU-bound, more processes would only compete",
        )
    return jobs, None


def _die_with_parent(parent: int) -> None:
    """Make the kernel (Linux) or a watching thread end this worker when `parent` is gone."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
            if os.getppid() != parent:  # the parent died before prctl took effect
                os._exit(1)
            return
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="parent-watch").start()


def _watch_parent(parent: int) -> None:
    stopped = threading.Event()
    while not stopped.wait(_PARENT_POLL_S):
        if os.getppid() != parent:  # re-parented: the parent is gone
            os._exit(1)


def _worker_init(parent: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the parent's SIGTERM handler is inherited by fork
    _die_with_parent(parent)


@contextlib.contextmanager
def signals_held() -> Iterator[list[int]]:
    """SIGINT and SIGTERM recorded, not acted on, inside the block (main thread only)."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    held = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.signal(sig, lambda signum, _frame: received.append(signum)) for sig in held}
    try:
        yield received
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class LocalProcesses:
    """Work on `jobs` worker processes of this machine (fork where there is one, else spawn)."""

    def __init__(self, jobs: int) -> None:
        self.workers = jobs

    def map_unordered(self, work: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]:
        """`work(item)` for every item, each result as it completes; at most a few items queued
        per worker at a time (so an interruption loses little and memory stays flat)."""
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        before = set(multiprocessing.active_children())
        pool = ProcessPoolExecutor(
            self.workers,
            mp_context=multiprocessing.get_context(method),
            initializer=_worker_init,
            initargs=(os.getpid(),),
        )
        todo = iter(items)
        pending: set[Future[Result]] = set()
        gc.freeze()  # what the workers inherit is never scanned by their collector (nor its pages copied for it)
        try:
            while True:
                for item in todo:
                    pending.add(pool.submit(work, item))
                    if len(pending) >= IN_FLIGHT_PER_WORKER * self.workers:
                        break
                if not pending:
                    break
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    yield future.result()
        except BaseException:  # Ctrl-C, SIGTERM, a failed chunk, the consumer gone: stop now
            pool.shutdown(wait=False, cancel_futures=True)
            _stop([p for p in multiprocessing.active_children() if p not in before])
            raise
        finally:
            gc.unfreeze()
        pool.shutdown(wait=True)


def _stop(processes: list[BaseProcess]) -> None:
    """Terminate every worker at once, give them STOP_GRACE_S together, then kill what is left."""
    import time

    for process in processes:
        process.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
    for process in processes:
        if process.is_alive():
            process.kill()
            process.join(1.0)
