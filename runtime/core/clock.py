"""The session clock: real time for sessions with people, virtual time for simulations.

Both clocks are the asyncio event loop's own clock, so `asyncio.sleep`, `wait_for` and timers
behave the same way in both; only the loop differs:

* `real` — the standard loop; long waits are armed in two stages (most of the wait, then the
  rest) because Linux lets a single long `epoll_wait` fire 2–9 ms late.
* `virtual` — `VirtualTimeLoop`: whenever the loop would block waiting for a timer, virtual
  time jumps to that timer at once. A 20-minute session runs in a fraction of a second on
  exactly the same code path. Sockets still work (polled without blocking), but a virtual
  session must not wait on an outside process, so the CLI allows it only with in-process parts.
"""

from __future__ import annotations

import asyncio
import collections
import contextvars
import heapq
import selectors
import time
from collections.abc import Awaitable, Callable, Coroutine, Generator
from typing import Any, TypeVar, TypeVarTuple

T = TypeVar("T")
_Ts = TypeVarTuple("_Ts")

_TWO_STAGE_MARGIN_S = 0.02


class _VirtualSelector(selectors.DefaultSelector):
    """A selector that never sleeps on a timeout: it advances the loop's virtual time instead."""

    def __init__(self) -> None:
        super().__init__()
        self.virtual_now = 0.0
        self.watched = 0  # file objects registered (the loop's own wake-up pipe is one)

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        key = super().register(fileobj, events, data)
        self.watched = len(self.get_map())
        return key

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        key = super().unregister(fileobj)
        self.watched = len(self.get_map())
        return key

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = super().select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:
            # Nothing scheduled at all: only outside I/O can wake us; wait for it for real.
            return super().select(None)
        self.virtual_now += timeout
        return []

    def poll_now(self) -> list[tuple[selectors.SelectorKey, int]]:
        """The sockets that are ready right now (never waits, never moves virtual time)."""
        return super().select(0)


# --- the virtual loop's fast path -------------------------------------------------------------
# A simulated storytelling session runs ~1500 loop passes and ~2000 callbacks; the standard
# loop's per-pass and per-callback bookkeeping (debug checks, an epoll call per pass, the
# Handle's own debug lookup) was over a third of its time. Outside debug mode the virtual loop
# therefore runs its own lean pass with the same semantics as asyncio's `_run_once`: cancelled
# timers dropped the same way, callbacks run in the same FIFO order, due timers moved in the
# same order, virtual time advanced by the same arithmetic. In debug mode (`PYTHONASYNCIODEBUG`,
# `loop.set_debug(True)`) it falls back to asyncio's own code and the selector above.

#: With callbacks ready (the standard loop would poll with timeout 0), poll the sockets only
#: every this many passes. Before virtual time jumps they are always polled, so outside I/O is
#: never skipped over, only seen a few callbacks later at the same virtual instant.
_BUSY_POLL_EVERY = 16
_MIN_SCHEDULED_TIMER_HANDLES = 100  # asyncio.base_events' values
_MIN_CANCELLED_TIMER_HANDLES_FRACTION = 0.5
_MAXIMUM_SELECT_TIMEOUT = 24 * 3600


class _Handle(asyncio.Handle):
    """asyncio's Handle, made by `_made_handle` (outside debug mode only)."""

    __slots__ = ()


_AnyHandle = TypeVar("_AnyHandle", bound=asyncio.Handle)


def _made_handle(
    cls: type[_AnyHandle],
    callback: Callable[..., object],
    args: tuple[Any, ...],
    loop: asyncio.AbstractEventLoop,
    context: contextvars.Context | None,
) -> _AnyHandle:
    """A `cls` with the fields asyncio.Handle.__init__ sets (its slots), without its per-handle
    debug lookup, and made by a plain call rather than a class call and an `__init__`: the virtual
    loop makes about 700 handles a simulated session (3.6 % of its instructions)."""
    handle = object.__new__(cls)
    handle._context = contextvars.copy_context() if context is None else context  # type: ignore[attr-defined]
    handle._loop = loop  # type: ignore[attr-defined]
    handle._callback = callback  # type: ignore[attr-defined]
    handle._args = args
    handle._cancelled = False
    handle._repr = None  # type: ignore[attr-defined]
    handle._source_traceback = None  # type: ignore[attr-defined]
    return handle


class _TimerHandle(asyncio.TimerHandle):
    """A timer of the virtual loop. Timers due at the same instant run in the order they were
    set (asyncio leaves that order to the heap's shape, which depends on every timer set before):
    a simulated session is then the same whatever else was scheduled, and a sleep skipped by
    `skip_ahead` changes nothing. Made by `VirtualTimeLoop.call_at`."""

    __slots__ = ("_order",)
    # asyncio.TimerHandle's slots that typeshed leaves out, and ours (declarations only)
    _when: float
    _scheduled: bool
    _order: int

    def __lt__(self, other: object) -> bool:
        if not isinstance(other, _TimerHandle):
            return NotImplemented
        mine, theirs = self._when, other._when
        return bool(mine < theirs or (mine == theirs and self._order < other._order))


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An asyncio loop whose clock is virtual and jumps to the next timer when idle."""

    # asyncio's private loop state used below, set by BaseEventLoop.__init__ (typeshed leaves it
    # out); the same in CPython 3.11 and 3.12. Declarations only: no class attributes are made.
    _ready: collections.deque[asyncio.Handle]
    _scheduled: list[asyncio.TimerHandle]
    _stopping: bool
    _closed: bool
    _debug: bool
    _timer_cancelled_count: int

    def __init__(self) -> None:
        self._vselector = _VirtualSelector()
        super().__init__(self._vselector)
        self._clock_resolution = 1e-9
        self._busy_passes = 0
        self._self_pipe_written = False
        self._timers_set = 0  # the order of timers due at the same instant (see _TimerHandle)

    def time(self) -> float:
        return self._vselector.virtual_now

    @property
    def virtual_time(self) -> _VirtualSelector:
        """What holds the loop's time (its `virtual_now`), for readers on the hot path."""
        return self._vselector

    def call_soon(
        self,
        callback: Callable[[*_Ts], object],
        *args: *_Ts,
        context: contextvars.Context | None = None,
    ) -> asyncio.Handle:
        if self._debug:
            return super().call_soon(callback, *args, context=context)
        if self._closed:
            raise RuntimeError("Event loop is closed")
        handle = _made_handle(_Handle, callback, args, self, context)
        self._ready.append(handle)
        return handle

    def call_at(
        self,
        when: float,
        callback: Callable[[*_Ts], object],
        *args: *_Ts,
        context: contextvars.Context | None = None,
    ) -> asyncio.TimerHandle:
        if self._debug:  # asyncio's call_at checks
            self._check_closed()  # type: ignore[attr-defined]
            self._check_thread()  # type: ignore[attr-defined]
            self._check_callback(callback, "call_at")  # type: ignore[attr-defined]
        elif self._closed:
            raise RuntimeError("Event loop is closed")
        self._timers_set += 1
        if self._debug:  # asyncio's own initialiser, with its debug bookkeeping
            timer = object.__new__(_TimerHandle)
            asyncio.TimerHandle.__init__(timer, when, callback, args, self, context)
        else:
            timer = _made_handle(_TimerHandle, callback, args, self, context)
            timer._when = when
        timer._order = self._timers_set
        heapq.heappush(self._scheduled, timer)
        timer._scheduled = True
        return timer

    def create_task(
        self,
        coro: Coroutine[Any, Any, T] | Generator[Any, None, T],
        *,
        name: object = None,
        context: contextvars.Context | None = None,
    ) -> asyncio.Task[T]:
        if self._debug or self.get_task_factory() is not None:
            return super().create_task(coro, name=name, context=context)
        if self._closed:
            raise RuntimeError("Event loop is closed")
        # asyncio's create_task without its checks and name-setting (the task names itself)
        return asyncio.Task(coro, loop=self, name=None if name is None else str(name), context=context)

    def call_later(
        self,
        delay: float,
        callback: Callable[[*_Ts], object],
        *args: *_Ts,
        context: contextvars.Context | None = None,
    ) -> asyncio.TimerHandle:
        if self._debug or delay is None:
            return super().call_later(delay, callback, *args, context=context)
        return self.call_at(self._vselector.virtual_now + delay, callback, *args, context=context)

    def _run_once(self) -> None:
        if self._debug:
            super()._run_once()  # type: ignore[misc]
            return
        # TimerHandle's _when and _scheduled slots are missing from typeshed (hence the ignores).
        scheduled = self._scheduled
        if scheduled and (scheduled[0]._cancelled or len(scheduled) > _MIN_SCHEDULED_TIMER_HANDLES):
            self._drop_cancelled_timers()  # (a call only when it could have anything to do)
            scheduled = self._scheduled
        ready = self._ready
        if ready or self._stopping:
            self._busy_passes += 1
            if self._busy_passes >= _BUSY_POLL_EVERY:
                self._poll()
        elif scheduled:
            if not self._poll():  # no outside I/O: jump to the next timer
                selector = self._vselector
                next_when = scheduled[0]._when  # type: ignore[attr-defined]
                selector.virtual_now += min(max(0, next_when - selector.virtual_now), _MAXIMUM_SELECT_TIMEOUT)
        else:
            self._process_events(self._vselector.select(None))  # type: ignore[attr-defined]
        end_time = self._vselector.virtual_now + self._clock_resolution
        handle: asyncio.Handle | None
        while scheduled and scheduled[0]._when < end_time:  # type: ignore[attr-defined]
            handle = heapq.heappop(scheduled)
            handle._scheduled = False  # type: ignore[attr-defined]
            ready.append(handle)
        for _ in range(len(ready)):
            handle = ready.popleft()
            if handle._cancelled:
                continue
            # Handle._run inlined (one Python call less per callback); the same error handling.
            try:
                handle._context.run(handle._callback, *handle._args)  # type: ignore[attr-defined]
            except (SystemExit, KeyboardInterrupt):
                raise
            except BaseException as exc:
                self._callback_failed(handle, exc)
        handle = None  # break cycles when an exception occurs (as asyncio does)

    def _callback_failed(self, handle: asyncio.Handle, exc: BaseException) -> None:
        """What asyncio's Handle._run reports when a callback raises."""
        context: dict[str, Any] = {
            "message": f"Exception in callback {handle._callback!r}",  # type: ignore[attr-defined]
            "exception": exc,
            "handle": handle,
        }
        self.call_exception_handler(context)

    def skip_ahead(self, delay: float) -> bool:
        """Advance virtual time by `delay` at once, if a sleep of that length could not be
        interrupted: nothing else is ready, nobody wrote to the loop from outside, no socket is
        watched, and no other timer falls due before it or within the clock's resolution of it.
        Then the two loop passes of a real sleep would do exactly this and nothing else (the
        timer would be the next to fall due, and waking the sleeper the only callback), so the
        caller may go on without suspending. False: sleep as usual."""
        if (
            delay <= 0
            or self._debug
            or self._ready
            or self._stopping
            or self._self_pipe_written
            or self._vselector.watched > 1
        ):
            return False
        selector = self._vselector
        when = selector.virtual_now + delay  # as call_later computes it
        self._drop_cancelled_timers()
        scheduled = self._scheduled
        if scheduled and scheduled[0]._when < when + self._clock_resolution:  # type: ignore[attr-defined]
            return False
        # The jump of _run_once, with its arithmetic (identical floats).
        selector.virtual_now += min(max(0, when - selector.virtual_now), _MAXIMUM_SELECT_TIMEOUT)
        return True

    async def sleep(self, delay: float) -> None:
        """`asyncio.sleep(delay)` on this loop, without suspending when `skip_ahead` may jump.
        Otherwise the same timer asyncio's sleep sets (the same instant, the same order), without
        its clean-up of a timer that already fired."""
        if self.skip_ahead(delay):
            return
        if delay <= 0 or self._debug:
            await asyncio.sleep(delay)
            return
        future = self.create_future()
        timer = self.call_at(self._vselector.virtual_now + delay, _wake, future)
        try:
            await future
        except BaseException:  # cancelled: the timer must not fire any more
            timer.cancel()
            raise

    def _write_to_self(self) -> None:
        self._self_pipe_written = True  # call_soon_threadsafe and signal wake-ups come through here
        super()._write_to_self()  # type: ignore[misc]

    def _poll(self) -> bool:
        """Poll the sockets without waiting; True if any I/O callback was scheduled."""
        self._busy_passes = 0
        selector = self._vselector
        if selector.watched <= 1 and not self._self_pipe_written:
            return False  # only the loop's own wake-up pipe is registered and nobody wrote to it
        self._self_pipe_written = False
        events = selector.poll_now()
        if events:
            self._process_events(events)  # type: ignore[attr-defined]
        return bool(events)

    def _drop_cancelled_timers(self) -> None:
        """Exactly asyncio's clean-up of cancelled timers at the start of a pass."""
        # TimerHandle's _scheduled slot is missing from typeshed (hence the ignores).
        scheduled = self._scheduled
        count = len(scheduled)
        if (
            count > _MIN_SCHEDULED_TIMER_HANDLES
            and self._timer_cancelled_count / count > _MIN_CANCELLED_TIMER_HANDLES_FRACTION
        ):
            kept: list[asyncio.TimerHandle] = []
            for handle in scheduled:
                if handle._cancelled:
                    handle._scheduled = False  # type: ignore[attr-defined]
                else:
                    kept.append(handle)
            heapq.heapify(kept)
            self._scheduled = kept
            self._timer_cancelled_count = 0
        else:
            while scheduled and scheduled[0]._cancelled:
                self._timer_cancelled_count -= 1
                handle = heapq.heappop(scheduled)
                handle._scheduled = False  # type: ignore[attr-defined]


def sleep(seconds: float) -> Coroutine[Any, Any, None]:
    """`asyncio.sleep`, for the running loop: on the virtual loop `VirtualTimeLoop.sleep` (which
    does not even suspend when nothing could happen meanwhile). Call it inside a coroutine, as
    `await sleep(s)`: the loop is looked up at the call."""
    loop = asyncio.get_running_loop()
    if isinstance(loop, VirtualTimeLoop):
        return loop.sleep(seconds)
    return asyncio.sleep(seconds)


def _wake(future: asyncio.Future[None]) -> None:
    if not future.cancelled():  # as asyncio.sleep's own timer callback
        future.set_result(None)


class SessionClock:
    """Seconds since the session started, on the loop's clock (real or virtual)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, *, virtual: bool) -> None:
        self._loop = loop
        self.virtual = virtual
        self._t0 = loop.time()
        self._wall0 = time.time()
        # On the virtual loop its time is read where it is kept (the loop's time() is one call more,
        # and a simulated session reads the clock about 1,600 times).
        self._virtual_time = loop.virtual_time if isinstance(loop, VirtualTimeLoop) else None

    def now(self) -> float:
        virtual_time = self._virtual_time
        return (self._loop.time() if virtual_time is None else virtual_time.virtual_now) - self._t0

    def stamp(self) -> tuple[float, float]:
        """(`now()`, `wall()`) read together: the stamp of an event (`now()` written out: one
        call less on the bus's hot path)."""
        virtual_time = self._virtual_time
        now = (self._loop.time() if virtual_time is None else virtual_time.virtual_now) - self._t0
        return now, (self._wall0 + now if self.virtual else time.time())

    def wall(self) -> float:
        """Wall-clock seconds since the epoch (virtual sessions: start wall time + session time)."""
        return self.stamp()[1]

    def sleep(self, seconds: float) -> Coroutine[Any, Any, None]:
        return self.sleep_until(self.now() + seconds)

    def alarm(self, t: float, *, then: Callable[[], object] | None = None) -> Alarm:
        """An alarm that rings at session time `t` (and calls `then`), armed like `sleep_until` (in
        two stages on the real clock). Cheaper than a task sleeping until `t`: no task, no step."""
        return Alarm(self, t, then)

    async def sleep_until(self, t: float) -> None:
        """Sleep until session time `t`, arming long waits in two stages for accuracy."""
        remaining = t - self.now()
        if not self.virtual and remaining > 2 * _TWO_STAGE_MARGIN_S:
            await asyncio.sleep(remaining - _TWO_STAGE_MARGIN_S)
            remaining = t - self.now()
        if remaining > 0:
            await sleep(remaining)
        else:
            await asyncio.sleep(0)


class Alarm:
    """`rung` is done at session time `t`, when `then` is called too; `cancel()` disarms it (and
    cancels `rung`)."""

    def __init__(self, clock: SessionClock, t: float, then: Callable[[], object] | None = None) -> None:
        self._clock = clock
        self._t = t
        self._then = then
        self.rung: asyncio.Future[None] = clock._loop.create_future()
        self._handle: asyncio.TimerHandle | None = None
        self._arm()

    def _arm(self) -> None:
        remaining = self._t - self._clock.now()
        loop = self._clock._loop
        if remaining <= 0:
            self._ring()
        elif not self._clock.virtual and remaining > 2 * _TWO_STAGE_MARGIN_S:
            self._handle = loop.call_later(remaining - _TWO_STAGE_MARGIN_S, self._arm)
        else:
            self._handle = loop.call_later(remaining, self._ring)

    def _ring(self) -> None:
        self._handle = None
        self.rung.set_result(None)
        if self._then is not None:
            self._then()

    def cancel(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None
        self.rung.cancel()


def run_with_clock(main: Callable[[], Awaitable[T]], *, virtual: bool) -> T:
    """Run `main()` on a fresh loop: virtual-time when asked, the standard one otherwise."""
    loop: asyncio.AbstractEventLoop = VirtualTimeLoop() if virtual else asyncio.new_event_loop()
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(main())
    finally:
        _cancel_leftovers(loop)
        asyncio.set_event_loop(None)
        loop.close()


def _cancel_leftovers(loop: asyncio.AbstractEventLoop) -> None:
    pending: list[asyncio.Task[Any]] = [t for t in asyncio.all_tasks(loop) if not t.done()]
    for task in pending:
        task.cancel()
    if pending:
        loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
    loop.run_until_complete(loop.shutdown_asyncgens())
