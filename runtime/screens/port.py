"""The screens port: the study's two screens, `left` and `right`.

Screen operations (op → args):
  image(media)                    show a still image
  clip(media, muted, loop, sound) play a clip; `sound` = "localised" plays it on this screen's side
  unmute()                        let the playing clip's sound be heard
  stop()                          stop the clip and hold its current frame
  black()                         blank to black
  preload(media)                  fetch the next media so a later command shows without a load

A backend only *sends*; what the screen actually presented comes back as events
(`image_shown`, `black_shown`, `clip_started`, `clip_ended`) with `presented_at` on the
session clock and `latency_ms` from the command to its presentation. `FakeScreens` is the
recording-only backend (virtual clock, tests); `browser_screens.BrowserScreens` drives real pages.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any, Protocol

from runtime.core.bus import EventBus
from runtime.core.clock import SessionClock
from runtime.core.concurrency import Mailbox, run_together
from runtime.core.events import SCREEN_COMMAND, SCREEN_EVENT, SESSION

SCREEN_NAMES = ("left", "right")
REMIND_S = 5.0  # while a page the session needs is missing, the waiting message is repeated this often
# Loading the first part's media takes 0.1-0.2 s on a working page: only a longer wait is worth a message.
MEDIA_GRACE_S = 1.0
SCREEN_OPS = ("image", "clip", "unmute", "stop", "black", "preload")


class ScreenBackend(Protocol):
    name: str

    async def start(self) -> None: ...

    async def send(self, screen: str, op: str, args: dict[str, Any], command_id: int) -> None: ...

    def events(self) -> AsyncIterator[dict[str, Any]]:
        """{"screen", "kind", "presented_at", "latency_ms", ...} and {"kind": "disconnected"|"connected"}."""
        ...

    def connected(self, screen: str) -> bool: ...

    def page_url(self, screen: str) -> str | None:
        """The address a screen's page is opened at (None for backends without pages)."""
        ...

    async def wait_connected(self, screen: str) -> None:
        """Return once `screen` has a page connected (at once for backends without pages)."""
        ...

    def missing_media(self, screen: str, media: list[str]) -> list[str]:
        """Which of `media` the screen's page has not reported loaded and decoded (all of them
        without a page; none for backends without pages)."""
        ...

    async def wait_media(self, screen: str, media: list[str]) -> None:
        """Return once the screen's page has reported every one of `media` loaded and decoded."""
        ...

    async def close(self) -> None: ...


def waiting_text(backend: ScreenBackend, screen: str) -> str:
    """'waiting for the left screen to connect; not connected: left screen http://…, right screen http://…'.

    A URL's token (pages on a non-loopback address) is left out: the text goes into the log.
    """
    missing = [f"{s} screen" + _address(backend.page_url(s)) for s in SCREEN_NAMES if not backend.connected(s)]
    return f"waiting for the {screen} screen to connect; not connected: " + ", ".join(missing)


def media_waiting_text(missing: dict[str, list[str]]) -> str:
    """'waiting for the screens to load the first part's media; not loaded yet: left screen media/p01.webm'."""
    parts = [f"{screen} screen {', '.join(media)}" for screen, media in missing.items() if media]
    return "waiting for the screens to load the first part's media; not loaded yet: " + "; ".join(parts)


def _address(url: str | None) -> str:
    return f" {_without_token(url)}" if url else ""


def _without_token(url: str) -> str:
    base, sep, _ = url.partition("?")
    return f"{base}?token=… (printed at start)" if sep else base


class Screens:
    """The facade the behaviours call; every command is logged on `/screen/command`."""

    def __init__(self, backend: ScreenBackend, bus: EventBus, clip_durations: dict[str, float] | None = None) -> None:
        self.backend = backend
        self.bus = bus
        self.clip_durations = clip_durations or {}
        self._next_id = 0
        self.showing: dict[str, dict[str, Any]] = {s: {"op": "black"} for s in SCREEN_NAMES}

    async def command(self, screen: str, op: str, **args: Any) -> None:
        self._next_id += 1
        self._track(screen, op, args)
        self.bus.publish(SCREEN_COMMAND, {"screen": screen, "op": op, "id": self._next_id, "args": args})
        await self.backend.send(screen, op, args, self._next_id)

    def _track(self, screen: str, op: str, args: dict[str, Any]) -> None:
        """Remember what each screen should show, to restore a page that reconnects."""
        if op == "unmute":
            self.showing[screen] = {**self.showing[screen], "muted": False}
        elif op == "stop":
            self.showing[screen] = {**self.showing[screen], "stopped": True}
        elif op != "preload":
            self.showing[screen] = {"op": op, **args}

    async def wait_connected(self, screen: str) -> None:
        """Before a task that needs `screen`: wait for its page, telling the wizard why, and again
        every `REMIND_S` with the pages' URLs until it is there (one message is easily missed)."""
        if self.backend.connected(screen):
            return
        while True:  # ends when the backend's own wait does (its notion of "connected" may lag `connected()`)
            self.bus.publish(SESSION, {"kind": "warning", "reason": waiting_text(self.backend, screen)})
            try:
                async with asyncio.timeout(REMIND_S):
                    await self.backend.wait_connected(screen)  # the session logs the connection (session/run.py)
                return
            except TimeoutError:
                continue

    async def wait_first_media(self, media: list[str]) -> None:
        """Before the session begins: wait until both pages are connected and have loaded and
        decoded `media` (the first part's still and clip), so that the first still is shown as
        fast as every later one. The waiting message names what is missing: the pages not
        connected (at once, as before a task), the media not loaded yet (after MEDIA_GRACE_S),
        and again every REMIND_S."""
        patience = 0.0
        while True:
            absent = [s for s in SCREEN_NAMES if not self.backend.connected(s)]
            missing = {s: self.backend.missing_media(s, media) for s in SCREEN_NAMES}
            if not absent and not any(missing.values()):
                return
            waits = [self.backend.wait_connected(s) for s in absent] or [
                self.backend.wait_media(s, m) for s, m in missing.items() if m
            ]
            if absent and patience == 0.0:
                self.bus.publish(SESSION, {"kind": "warning", "reason": waiting_text(self.backend, absent[0])})
            try:
                async with asyncio.timeout(patience or (REMIND_S if absent else MEDIA_GRACE_S)):
                    await asyncio.gather(*waits)
            except TimeoutError:
                self.bus.publish(SESSION, {"kind": "warning", "reason": self._first_media_missing(media)})
                patience = REMIND_S

    def _first_media_missing(self, media: list[str]) -> str:
        absent = [s for s in SCREEN_NAMES if not self.backend.connected(s)]
        if absent:
            return waiting_text(self.backend, absent[0])
        return media_waiting_text({s: self.backend.missing_media(s, media) for s in SCREEN_NAMES})

    async def both(self, op: str, **args: Any) -> None:
        await run_together([self.command(s, op, **args) for s in SCREEN_NAMES])

    async def image(self, screen: str, media: str) -> None:
        await self.command(screen, "image", media=media)

    async def clip(self, screen: str, media: str, *, muted: bool, loop: bool = False, sound: str = "stereo") -> None:
        await self.command(
            screen,
            "clip",
            media=media,
            muted=muted,
            loop=loop,
            sound=sound,
            duration_s=self.clip_durations.get(media, 12.0),
        )

    async def black(self, screen: str) -> None:
        await self.command(screen, "black")


class FakeScreens:
    """Recording-only screens: presents every command at once and ends clips on time."""

    name = "fake"

    def __init__(self, clock: SessionClock) -> None:
        self._clock = clock
        self._events: Mailbox[dict[str, Any]] = Mailbox()
        self._clip_end: dict[str, asyncio.TimerHandle] = {}
        self.state: dict[str, dict[str, Any]] = {s: {"op": "black"} for s in SCREEN_NAMES}

    async def start(self) -> None:
        return None

    def connected(self, screen: str) -> bool:
        return True

    def page_url(self, screen: str) -> str | None:
        return None  # no pages

    async def wait_connected(self, screen: str) -> None:
        return None

    def missing_media(self, screen: str, media: list[str]) -> list[str]:
        return []

    async def wait_media(self, screen: str, media: list[str]) -> None:
        return None

    async def send(self, screen: str, op: str, args: dict[str, Any], command_id: int) -> None:
        now = self._clock.now()
        if op == "preload":
            return
        if op in ("image", "black", "clip"):
            self._cancel_clip_end(screen)
            self.state[screen] = {"op": op, **args}
            kind = {"image": "image_shown", "black": "black_shown", "clip": "clip_started"}[op]
            self._emit(screen, kind, now, command_id, media=args.get("media"))
            if op == "clip" and not args.get("loop"):
                duration = float(args.get("duration_s", 12.0))
                loop = asyncio.get_running_loop()
                self._clip_end[screen] = loop.call_later(
                    duration,
                    lambda: self._emit(screen, "clip_ended", self._clock.now(), command_id, media=args.get("media")),
                )
        elif op == "stop":
            self._cancel_clip_end(screen)
            self.state[screen] = {**self.state[screen], "stopped": True}
        elif op == "unmute":
            self.state[screen] = {**self.state[screen], "muted": False}

    def _cancel_clip_end(self, screen: str) -> None:
        handle = self._clip_end.pop(screen, None)
        if handle is not None:
            handle.cancel()

    def _emit(self, screen: str, kind: str, at: float, command_id: int, **extra: Any) -> None:
        self._events.put(
            {"screen": screen, "kind": kind, "presented_at": at, "latency_ms": 0.0, "command_id": command_id, **extra}
        )

    async def events(self) -> AsyncIterator[dict[str, Any]]:
        while True:
            yield await self._events.get()

    async def close(self) -> None:
        for screen in SCREEN_NAMES:
            self._cancel_clip_end(screen)


def publish_screen_event(bus: EventBus, event: dict[str, Any]) -> None:
    bus.publish(SCREEN_EVENT, event)
