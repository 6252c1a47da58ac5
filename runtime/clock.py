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
import selectors
import time
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

T = TypeVar("T")

_TWO_STAGE_MARGIN_S = 0.02


class _VirtualSelector(selectors.DefaultSelector):
    """A selector that never sleeps on a timeout: it advances the loop's virtual time instead."""

    def __init__(self) -> None:
        super().__init__()
        self.virtual_now = 0.0

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = super().select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:
            # Nothing scheduled at all: only outside I/O can wake us; wait for it for real.
            return super().select(None)
        self.virtual_now += timeout
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An asyncio loop whose clock is virtual and jumps to the next timer when idle."""

    def __init__(self) -> None:
        self._vselector = _VirtualSelector()
        super().__init__(self._vselector)
        self._clock_resolution = 1e-9

    def time(self) -> float:
        return self._vselector.virtual_now


class SessionClock:
    """Seconds since the session started, on the loop's clock (real or virtual)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, *, virtual: bool) -> None:
        self._loop = loop
        self.virtual = virtual
        self._t0 = loop.time()
        self._wall0 = time.time()

    def now(self) -> float:
        return self._loop.time() - self._t0

    def wall(self) -> float:
        """Wall-clock seconds since the epoch (virtual sessions: start wall time + session time)."""
        if self.virtual:
            return self._wall0 + self.now()
        return time.time()

    async def sleep(self, seconds: float) -> None:
        await self.sleep_until(self.now() + seconds)

    async def sleep_until(self, t: float) -> None:
        """Sleep until session time `t`, arming long waits in two stages for accuracy."""
        remaining = t - self.now()
        if not self.virtual and remaining > 2 * _TWO_STAGE_MARGIN_S:
            await asyncio.sleep(remaining - _TWO_STAGE_MARGIN_S)
            remaining = t - self.now()
        if remaining > 0:
            await asyncio.sleep(remaining)
        else:
            await asyncio.sleep(0)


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
