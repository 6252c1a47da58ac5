"""An outside cancellation (pause, abort, SIGTERM) is never swallowed by a wait that completes in the
same loop turn — the race that Python 3.11's asyncio.wait_for loses (see docs/CONVENTIONS.md)."""

from __future__ import annotations

import asyncio
from typing import Any, AsyncIterator

import pytest

from runtime.screens.browser import EventCollector


class _ReportSource:
    """Stands in for the page side only: a queue of page reports, as BrowserScreens.events() yields them."""

    def __init__(self) -> None:
        self.queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue()

    async def events(self) -> AsyncIterator[dict[str, Any]]:
        while True:
            yield await self.queue.get()


def test_a_cancel_in_the_same_turn_as_the_awaited_report_still_cancels() -> None:
    async def scenario() -> None:
        source = _ReportSource()
        collector = EventCollector(source)  # type: ignore[arg-type]
        collector.start()
        waiting = asyncio.ensure_future(collector.wait_for(5.0, kind="black_shown"))
        await asyncio.sleep(0)                      # the wait is parked
        collector.events.append({"kind": "black_shown"})
        collector._changed.set()                    # the report arrives …
        waiting.cancel()                            # … in the same turn as the SIGTERM's cancel
        with pytest.raises(asyncio.CancelledError):
            await waiting
        collector.stop()

    asyncio.run(scenario())


def test_the_awaited_report_is_returned_without_a_cancel() -> None:
    async def scenario() -> dict[str, Any]:
        source = _ReportSource()
        collector = EventCollector(source)  # type: ignore[arg-type]
        collector.start()
        waiting = asyncio.ensure_future(collector.wait_for(5.0, kind="black_shown", screen="left"))
        await source.queue.put({"kind": "black_shown", "screen": "right"})
        await source.queue.put({"kind": "black_shown", "screen": "left", "command_id": 7})
        report = await waiting
        collector.stop()
        return report

    assert asyncio.run(scenario())["command_id"] == 7
