"""The event bus: the one place every event goes through.

`publish()` stamps an event with the session clock and a sequence number, applies the privacy
filter (the child's name becomes "[Name]" unless the operator asked otherwise) and hands it to
every subscriber in subscription order, synchronously. Subscribers must be quick and must not
block: the recorder appends to a buffer, the console updates its model. A slow consumer (the
rerun view) runs in its own process behind a bounded pipe (`runtime.viewer.live`).

Waiting for an event (a wizard success, a robot completion) is done with `bus.wait_for()`, plain
asyncio, cancelled with its task.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import sys
from collections.abc import Callable, Collection
from typing import Any, Protocol

from runtime.core.clock import SessionClock
from runtime.core.events import Event

Predicate = Callable[[Event], bool]


class Subscriber(Protocol):
    def on_event(self, event: Event) -> None: ...


class PrivacyFilter:
    """Replaces the child's name in every string of an event (case-insensitive, whole words)."""

    PLACEHOLDER = "[Name]"
    # Identifiers from the scenario and story, never free text: a child named like a story
    # character ("Pip") must not rewrite part ids or media paths, which analysis joins on.
    STRUCTURAL_KEYS = frozenset(
        {
            "part",
            "steps",
            "media",
            "still",
            "clip",
            "op",
            "kind",
            "target",
            "screen",
            "task",
            "phase",
            "mode",
            "action",
            "source",
            "key",
            "imitation",
            "answered_by",
            "behaviour",
            "feature",
            "place",
        }
    )

    def __init__(self, child_name: str | None, *, keep_name: bool) -> None:
        name = (child_name or "").strip()
        self._pattern = re.compile(rf"\b{re.escape(name)}\b", re.IGNORECASE) if name and not keep_name else None
        self.active = self._pattern is not None  # False: apply() returns what it is given

    def apply(self, value: Any) -> Any:
        """`value` with the name replaced in every string, however deep (a loop with its own stack,
        never recursion: a page's 500 nested lists must not raise RecursionError inside publish)."""
        if self._pattern is None:
            return value
        if not isinstance(value, (dict, list, tuple)):
            return self._pattern.sub(self.PLACEHOLDER, value) if isinstance(value, str) else value
        root = self._shell(value)
        stack: list[tuple[Any, dict[Any, Any] | list[Any]]] = [(value, root)]
        while stack:
            source, copy = stack.pop()
            items = source.items() if isinstance(source, dict) else enumerate(source)
            for key, item in items:
                keep = isinstance(source, dict) and key in self.STRUCTURAL_KEYS
                if keep or not isinstance(item, (str, dict, list, tuple)):
                    new: Any = item
                elif isinstance(item, str):
                    new = self._pattern.sub(self.PLACEHOLDER, item)
                else:
                    new = self._shell(item)
                    stack.append((item, new))
                if isinstance(copy, dict):
                    copy[key] = new
                else:
                    copy.append(new)
        return root

    @staticmethod
    def _shell(value: dict[Any, Any] | list[Any] | tuple[Any, ...]) -> dict[Any, Any] | list[Any]:
        """An empty container of the kind `value` becomes (tuples become lists, as JSON has them)."""
        return {} if isinstance(value, dict) else []


_new_event = tuple.__new__


class EventBus:
    def __init__(self, clock: SessionClock, privacy: PrivacyFilter | None = None) -> None:
        self.clock = clock
        self._privacy = privacy or PrivacyFilter(None, keep_name=False)
        self._subscribers: list[tuple[Subscriber, frozenset[str] | None]] = []
        # Per topic, a snapshot of who gets it in subscription order: subscribing while delivering
        # is safe, and a subscriber that asked for a few topics costs nothing on the others.
        self._delivery: dict[str, tuple[Subscriber, ...]] = {}
        self._waiters: list[tuple[Predicate, asyncio.Future[Event]]] = []
        self._seq = 0
        self.subscriber_errors = 0
        self._failed: set[str] = set()

    def subscribe(self, subscriber: Subscriber, topics: Collection[str] | None = None) -> None:
        """`subscriber` gets every event from now on, or only those of `topics`."""
        self._subscribers.append((subscriber, None if topics is None else frozenset(topics)))
        self._delivery = {}

    def unsubscribe(self, subscriber: Subscriber) -> None:
        self._subscribers = [(s, topics) for s, topics in self._subscribers if s is not subscriber]
        self._delivery = {}

    def _delivery_of(self, topic: str) -> tuple[Subscriber, ...]:
        delivery = tuple(s for s, topics in self._subscribers if topics is None or topic in topics)
        self._delivery[topic] = delivery
        return delivery

    def publish(self, topic: str, data: dict[str, Any] | None = None, *, t: float | None = None) -> Event:
        # The hot path of every session (about a thousand events in a simulated one): the Event
        # tuple made in C (NamedTuple's own __new__ is a Python function), the privacy filter
        # called only when there is a name to filter.
        self._seq += 1
        now, wall = self.clock.stamp()
        data = data or {}
        if self._privacy.active:
            data = self._privacy.apply(data)
        event = _new_event(Event, (topic, now if t is None else t, data, self._seq, wall))
        delivery = self._delivery.get(topic)
        if delivery is None:
            delivery = self._delivery_of(topic)
        if delivery or self._waiters:  # (most of a simulated session's events have no subscriber)
            self._hand_over(event, delivery)
        return event

    def deliver(self, event: Event) -> None:
        """Hand an already-built event to subscribers and waiters (used by replay too)."""
        delivery = self._delivery.get(event.topic)
        if delivery is None:
            delivery = self._delivery_of(event.topic)
        self._hand_over(event, delivery)

    def _hand_over(self, event: Event, delivery: tuple[Subscriber, ...]) -> None:
        for subscriber in delivery:
            try:
                subscriber.on_event(event)
            except Exception as exc:  # a broken view must never stop a session
                self.subscriber_errors += 1
                self._report_failure(subscriber, exc)
        if self._waiters:
            self._wake_waiters(event)

    def _report_failure(self, subscriber: Subscriber, exc: Exception) -> None:
        """Once per subscriber (the rest are counted in `subscriber_errors`), and never raising: the
        report itself may fail (stderr a closed pipe), which must not stop the session either."""
        name = type(subscriber).__name__
        if name in self._failed:
            return
        self._failed.add(name)
        with contextlib.suppress(OSError):
            print(
                f"nao-session: warning: subscriber {name} failed: {exc!r} (further failures not shown)", file=sys.stderr
            )

    def _wake_waiters(self, event: Event) -> None:
        still: list[tuple[Predicate, asyncio.Future[Event]]] = []
        for predicate, future in self._waiters:
            if future.done():
                continue
            if predicate(event):
                future.set_result(event)
            else:
                still.append((predicate, future))
        self._waiters = still

    async def wait_for(self, predicate: Predicate) -> Event:
        """The next event matching `predicate` (cancel the awaiting task to stop waiting)."""
        future: asyncio.Future[Event] = asyncio.get_running_loop().create_future()
        self._waiters.append((predicate, future))
        return await future
