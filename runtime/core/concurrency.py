"""Running commands side by side, and hearing at once that one has ended, at the cost of a
simulated session's hot path.

A simulated storytelling session runs about a hundred groups of concurrent robot and screen
commands and a hundred "action done or success, whichever comes first" waits. `asyncio.gather`
and `asyncio.wait` do both correctly but at a price: a task per command, a gather future and its
callbacks, sets and checks per wait, and two loop passes between the last command ending and
the caller going on. `run_together` keeps gather's semantics with less: the first command runs in
the caller's own task, and the caller is woken directly by what it waits for (`run_then` lets a
trial's action wake its runner the same way). `Mailbox` is asyncio.Queue for one reader,
without the queue's task accounting.
"""

from __future__ import annotations

import asyncio
import collections
import inspect
from collections.abc import Callable, Coroutine, Sequence
from typing import Any, Generic, TypeVar

T = TypeVar("T")


async def run_together(commands: Sequence[Coroutine[Any, Any, Any]]) -> None:
    """Run `commands` at the same time; return when every one has finished.

    As `asyncio.gather` of them: the first to fail cancels the others (without waiting for them)
    and its error propagates; cancelling the caller cancels every command and waits until they
    have unwound (so what they log on cancellation comes before what the caller does next).
    The first command runs in the caller's task; each other in a task of its own, whose failure
    interrupts the caller at once (from inside the failing step).
    """
    if not commands:
        return
    first, *rest = commands
    if not rest:
        await first  # nothing beside it: no task at all
        return
    loop = asyncio.get_running_loop()
    caller = asyncio.current_task()
    assert caller is not None  # a coroutine run by asyncio always has a task
    watch = _FailureWatch(caller)
    tasks = [loop.create_task(_reporting(command, watch)) for command in rest]
    try:
        await first
        for task in tasks:
            await task
    except asyncio.CancelledError:
        watch.settled = True  # from here on, a failing command must not cancel the caller again
        _cancel_all(tasks, rest)
        failure = watch.take_failure()
        if failure is not None:
            raise failure from None
        await _unwound(tasks)
        raise
    except BaseException:
        watch.settled = True
        _cancel_all(tasks, rest)
        raise
    finally:
        watch.settled = True


class _FailureWatch:
    """What `run_together`'s tasks report: the first failure cancels the caller, once."""

    def __init__(self, caller: asyncio.Task[Any]) -> None:
        self.caller = caller
        self.failure: BaseException | None = None
        self.cancelled_caller = False
        self.settled = False  # the caller has left run_together: a late failure must not touch it

    def failed(self, exc: BaseException) -> None:
        if self.settled or self.failure is not None:
            return
        self.failure = exc
        self.cancelled_caller = self.caller.cancel()

    def take_failure(self) -> BaseException | None:
        """The failure that cancelled the caller, with that cancellation taken back; None when the
        caller was cancelled from outside (then the cancellation goes on)."""
        if self.failure is None or not self.cancelled_caller:
            return None
        if self.caller.uncancel() > 0:  # cancelled from outside as well: that cancellation wins
            return None
        return self.failure


async def _reporting(command: Coroutine[Any, Any, Any], watch: _FailureWatch) -> None:
    """A command run in a task of its own, its failure told to the caller from inside the failing
    step (no done callback, no loop pass before the caller hears of it)."""
    try:
        await command
    except Exception as exc:
        watch.failed(exc)
        raise


def _cancel_all(tasks: list[asyncio.Task[Any]], commands: list[Coroutine[Any, Any, Any]]) -> None:
    """Cancel every task; a command whose task had not started yet (the first command failed at
    once) never will: closed, so that it is not reported as a coroutine never awaited."""
    for task in tasks:
        task.cancel()
    for command in commands:
        if inspect.getcoroutinestate(command) == inspect.CORO_CREATED:
            command.close()


async def _unwound(tasks: list[asyncio.Task[Any]]) -> None:
    """Wait until every task has finished (cancelled ones included), as a cancelled gather does."""
    pending = [task for task in tasks if not task.done()]
    if pending:
        await asyncio.wait(pending)


class Mailbox(Generic[T]):
    """An unbounded first-in first-out box with one reader: `put` never waits, `get` waits for an
    item. It wakes its reader exactly as `asyncio.Queue` would (one loop pass after the put)."""

    def __init__(self) -> None:
        self._items: collections.deque[T] = collections.deque()
        self._waiter: asyncio.Future[None] | None = None

    def put(self, item: T) -> None:
        self._items.append(item)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    async def get(self) -> T:
        while not self._items:
            if self._waiter is not None:
                raise RuntimeError("a Mailbox has one reader: another get() is already waiting")
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._items.popleft()


async def run_then(command: Coroutine[Any, Any, Any], when_done: Callable[[], object]) -> None:
    """`command`, then `when_done()` from inside its last step, however it ended (a task's done
    callback would come a loop pass later)."""
    try:
        await command
    finally:
        when_done()
