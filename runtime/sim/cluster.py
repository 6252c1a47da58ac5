"""Simulations on a Dask cluster (`--cluster local[:N]` or `--cluster tcp://HOST:PORT`).

* `local[:N]` starts a `distributed.LocalCluster` of N single-threaded worker processes (default:
  the CPUs this process may use) for the run; `tcp://HOST:PORT` connects to a scheduler the lab
  runs (`dask scheduler`, workers started with `dask worker tcp://HOST:PORT` on machines where
  nao-session is installed).
* Work goes out a few items per worker at a time and each result is handed back as it arrives,
  then released on the cluster: the client's memory does not grow with the number of items.
* A worker that dies mid-run: the scheduler reruns its items elsewhere (the work is a pure function
  of the item, so the result is the same).
* An unreachable scheduler is a `UserError` within `CONNECT_TIMEOUT_S`, also one that accepts the
  connection and never answers (a wrong port: distributed's own handshake would wait for ever).
* A local cluster's worker processes never see Ctrl-C (SIGINT is blocked in the threads that start
  them, and child processes inherit the mask): the terminal sends it to the whole process group, and it is
  this process's to handle, by cancelling the work and closing the cluster (no worker tracebacks).

dask and distributed are imported only when a cluster is asked for (`--help` stays light).
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, TypeVar

from runtime.core.errors import UserError
from runtime.sim.workers import signals_held, usable_cpus

if TYPE_CHECKING:
    from distributed import Client, LocalCluster

CONNECT_TIMEOUT_S = 5.0  # the issue allows 10 s in all for an unreachable scheduler; importing dask takes ~2
WORKERS_TIMEOUT_S = 30.0  # a reachable scheduler with no worker at all
IN_FLIGHT_PER_WORKER = 4
_WHERE = "--cluster"
_LOCAL = re.compile(r"local(?::(\d+))?")
_LAST_PORT = 65535
_LOOPBACK = "127.0.0.1"

Item = TypeVar("Item")
Result = TypeVar("Result")


@dataclass(frozen=True)
class ClusterAddress:
    """`local` with its number of workers, or a scheduler's address."""

    local_workers: int | None  # None: an existing scheduler at `address`
    address: str = ""

    @property
    def text(self) -> str:
        return f"local:{self.local_workers}" if self.local_workers is not None else self.address


def parse_cluster(text: str) -> ClusterAddress:
    value = text.strip()
    local = _LOCAL.fullmatch(value)
    if local:
        count = int(local.group(1)) if local.group(1) else usable_cpus()
        if count < 1:
            raise UserError(f"a local cluster needs at least 1 worker, got {value!r}", where=_WHERE)
        return ClusterAddress(count)
    remote = re.fullmatch(r"(tcp|tls)://(?:[^\s:/\[\]]+|\[[0-9A-Fa-f:.]+\]):(\d{1,5})", value)  # a name, IPv4, [IPv6]
    if remote and remote.group(1) == "tls":
        raise UserError(
            "tls:// schedulers need certificates, which nao-session does not pass on: use tcp:// "
            "(on a network the lab trusts, or through an SSH tunnel)",
            where=_WHERE,
        )
    if remote and not 1 <= int(remote.group(2)) <= _LAST_PORT:
        raise UserError(f"port {remote.group(2)} is not a TCP port (1-{_LAST_PORT})", where=_WHERE)
    if remote:
        return ClusterAddress(None, value)
    raise UserError(f"expected local, local:N or tcp://HOST:PORT (a Dask scheduler), got {text!r}", where=_WHERE)


class DaskCluster:
    """A connected Dask client (and the LocalCluster it started, if any), as a context manager."""

    def __init__(self, where: ClusterAddress) -> None:
        self.where = where
        self._cluster: LocalCluster | None = None
        self._client: Client | None = None

    def __enter__(self) -> DaskCluster:
        try:
            if self.where.local_workers is not None:
                self._start_local(self.where.local_workers)
            else:
                self._connect(self.where.address)
        except BaseException:  # a refused scheduler, Ctrl-C while the cluster starts: close what started
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        try:
            if self._client is not None:
                self._client.close(timeout=5)
        finally:
            if self._cluster is not None:
                self._cluster.close(timeout=10)

    def _start_local(self, workers: int) -> None:
        import logging
        import signal
        from multiprocessing import resource_tracker

        from distributed import Client, LocalCluster

        # SIGINT blocked while the cluster's threads start: they keep the mask, and so do the
        # worker processes they start (also those a nanny restarts later). The resource tracker
        # first: starting it unblocks the signals of the thread that starts it. A thread that was
        # there before may still take a Ctrl-C (or SIGTERM), so both are held meanwhile too, and
        # act once the cluster stands (then closed by __enter__ as on any failure).
        resource_tracker.ensure_running()
        with signals_held() as received:
            unmasked = signal.pthread_sigmask(signal.SIG_BLOCK, set())
            try:
                signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
                self._cluster = LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,  # the sessions are CPU-bound Python: one per process
                    processes=True,
                    host=_LOOPBACK,  # the scheduler and the workers: this machine only
                    dashboard_address=f"{_LOOPBACK}:0",  # any free port (never a warning that 8787 is taken)
                    silence_logs=logging.CRITICAL,  # a worker's failure comes back as its chunk's error
                )
                self._client = Client(self._cluster)
            except Exception:
                if not received:
                    raise
                # a SIGTERM to the whole group (`timeout`, a batch system) killed the workers as they started
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, unmasked)
        if received:
            raise KeyboardInterrupt

    def _connect(self, address: str) -> None:
        from distributed import Client

        try:
            _handshake(address, CONNECT_TIMEOUT_S)
            self._client = Client(address, timeout=CONNECT_TIMEOUT_S)
        except Exception as exc:  # refused, silent, not a Dask scheduler (an HTTP port, say)
            raise UserError(
                f"cannot reach the Dask scheduler at {address} within {CONNECT_TIMEOUT_S:.0f} s "
                f"({type(exc).__name__}); is `dask scheduler` running there?",
                where=_WHERE,
            ) from None
        try:
            self._client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
        except (OSError, TimeoutError):
            raise UserError(
                f"the scheduler at {address} has no worker (start some with `dask worker {address}`)", where=_WHERE
            ) from None

    @property
    def client(self) -> Client:
        if self._client is None:
            raise RuntimeError("use DaskCluster as a context manager")
        return self._client

    @property
    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info(n_workers=-1)["workers"]))

    def check_paths(self, files: Iterable[Path], folders: Iterable[Path]) -> None:
        """Every worker must be able to read the files (the scenario, its story and media, the
        parameters) and to write into the folders (`--record DIR`): paths they share with this machine."""
        try:
            answers: dict[str, list[str]] = self.client.run(_path_problems, list(files), list(folders))
        except (ImportError, ModuleNotFoundError) as exc:
            raise UserError(
                f"the workers cannot import nao-session ({exc}): install it on them", where=_WHERE
            ) from None
        bad = [(worker, problems) for worker, problems in sorted(answers.items()) if problems]
        if bad:
            worker, problems = bad[0]
            raise UserError(
                f"worker {worker}: {problems[0]} (paths must be shared by every worker, "
                f"{len(bad)} of {len(answers)} workers have a problem)",
                where=_WHERE,
            )

    def map_unordered(self, work: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]:
        """`work(item)` for every item on the cluster, each result as it arrives (then released)."""
        from distributed import as_completed

        todo = iter(items)
        window = IN_FLIGHT_PER_WORKER * self.workers
        in_flight = {self.client.submit(work, item, pure=False) for item in itertools.islice(todo, window)}
        arriving = as_completed(in_flight)
        try:
            for future in arriving:
                in_flight.discard(future)
                result: Result = future.result()
                future.release()
                for item in itertools.islice(todo, 1):
                    following = self.client.submit(work, item, pure=False)
                    in_flight.add(following)
                    arriving.add(following)
                yield result
        except BaseException:  # Ctrl-C, a failed item: nothing more is wanted from the cluster
            arriving.clear()
            self.client.cancel(list(in_flight), force=True)
            raise


def _handshake(address: str, timeout: float) -> None:
    """Connect to `address` and exchange distributed's handshake, all within `timeout` seconds
    (distributed's own connect bounds the connection but waits for the handshake's answer for
    ever). On a thread of its own: the caller may be running an event loop of its own."""
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    from distributed.comm.core import connect

    async def greet() -> None:
        async with asyncio.timeout(timeout):
            comm = await connect(address, timeout=timeout)
            await comm.close()

    with ThreadPoolExecutor(1, thread_name_prefix="dask-handshake") as pool:
        pool.submit(lambda: asyncio.run(greet())).result()


def _path_problems(files: list[Path], folders: list[Path]) -> list[str]:
    """Run on each worker: what it cannot read or write there."""
    from runtime.core.paths import unreadable_file, unwritable_folder

    problems = [f"{path} {why} on this worker" for path in files if (why := unreadable_file(path))]
    problems += [f"{path} {why} on this worker" for path in folders if (why := unwritable_folder(path))]
    return problems
