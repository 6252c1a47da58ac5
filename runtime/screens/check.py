"""The screens check: both displays and the sound checked before the child comes in (the command,
`nao-session screens-check SCENARIO`, is in `runtime.cli.screens_commands`).

Serves the screen pages exactly as a session would (same port, brightness and sound settings),
waits for both pages, shows the test pattern on both, then every still of the story on both
screens and every clip once — each part's clip on one screen, alternating, with its sound
localised on that screen, and the theme on both — and ends on black. It prints what each page
reported (and how long the page took to present it), so a missing display, a file the browser
cannot decode or a blocked sound shows up here rather than in front of the child.

Every exit path — the end, an error, Ctrl-C, SIGTERM — blanks both pages (and waits briefly for
their black reports) before it closes them; after Ctrl-C or SIGTERM the result names the signal
(the command then exits 130 with a one-line message).
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from runtime.core.errors import UserError
from runtime.screens.spec import ScreenSetup, StoryMedia

if TYPE_CHECKING:
    from runtime.screens.browser import BrowserScreens, EventCollector

DEFAULT_WAIT_S = 300.0
BLANK_WAIT_S = 2.0  # how long the exit path waits for the pages' black reports


@dataclass
class CheckOptions:
    screens: str = "browser"
    pattern_s: float = 5.0
    still_s: float = 2.0
    clip_max_s: float | None = None
    wait_s: float = DEFAULT_WAIT_S


@dataclass
class CheckResult:
    lines: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    interrupted: str | None = None  # the signal's name (SIGINT, SIGTERM) when one ended the check
    unblanked: list[str] = field(default_factory=list)  # connected screens that did not confirm black


async def check_screens(setup: ScreenSetup, durations: Mapping[str, float], options: CheckOptions) -> CheckResult:
    """Check both pages with the story's media (`setup`, as the scenario asks for its screens) and
    its clips' lengths (`durations`, by media name)."""
    from runtime.core.clock import SessionClock
    from runtime.screens.browser import BrowserScreens, EventCollector
    from runtime.screens.factory import parse_screens_address

    host, port = parse_screens_address(options.screens)
    clock = SessionClock(asyncio.get_running_loop(), virtual=False)
    backend = BrowserScreens(  # not announced: the check's own waiting lines name each page's URL once
        announce=False,
        clock=clock,
        host=host,
        port=port,
        media=setup.media,
        brightness=setup.brightness,
        jatt_sound=setup.jatt_sound,
    )
    with _StopOnSignals() as stop:
        await backend.start()
        events = EventCollector(backend).start()
        check = _Check(backend, events, options)
        work = stop.cancels(asyncio.ensure_future(check.wait_and_run(setup.media, durations)))
        try:
            await work
        except asyncio.CancelledError:
            if stop.fired is None or not work.cancelled():
                raise
        finally:
            check.result.interrupted = stop.fired  # a signal ends the check even if its work had just finished
            await check.blank()
            events.stop()
            await backend.close()
    return check.result


class _StopOnSignals:
    """SIGINT/SIGTERM cancel the check's work once, so the exit path blanks the pages (a second is ignored)."""

    def __init__(self) -> None:
        self.fired: str | None = None
        self._work: asyncio.Future[None] | None = None
        self._loop = asyncio.get_running_loop()
        self._installed: list[signal.Signals] = []

    def cancels(self, work: asyncio.Future[None]) -> asyncio.Future[None]:
        self._work = work
        if self.fired is not None:
            work.cancel()
        return work

    def __enter__(self) -> _StopOnSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                self._loop.add_signal_handler(sig, self._on_signal, sig.name)
                self._installed.append(sig)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig in self._installed:
            self._loop.remove_signal_handler(sig)

    def _on_signal(self, name: str) -> None:
        if self.fired is not None:
            return
        self.fired = name
        print(f"\nnao-session: {name}: blanking the screens…", file=sys.stderr, flush=True)
        if self._work is not None:
            self._work.cancel()


class _Check:
    def __init__(self, backend: BrowserScreens, events: EventCollector, options: CheckOptions) -> None:
        self.backend = backend
        self.events = events
        self.options = options
        self.result = CheckResult()
        self._id = 0

    async def wait_and_run(self, media: StoryMedia, durations: Mapping[str, float]) -> None:
        await self.wait_for_pages()
        await self.run(media, durations)

    async def wait_for_pages(self) -> None:
        for screen in ("left", "right"):  # every missing page named up front, with the URL to open
            if not self.backend.connected(screen):
                print(f"waiting for the {screen} screen page: {self.backend.url(screen)}", flush=True)
        for screen in ("left", "right"):
            try:
                async with asyncio.timeout(self.options.wait_s):
                    await self.backend.wait_connected(screen)
            except TimeoutError:
                raise UserError(
                    f"the {screen} screen page did not connect within {self.options.wait_s:g} s "
                    f"(open {self.backend.url(screen)})",
                    where="screens-check",
                ) from None

    async def run(self, media: StoryMedia, durations: Mapping[str, float]) -> None:
        await self.both("pattern", {}, "pattern_shown", "test pattern")
        await asyncio.sleep(self.options.pattern_s)
        for still, _ in media.parts:
            await self.both("image", {"media": still}, "image_shown", still)
            await asyncio.sleep(self.options.still_s)
        for i, (_, clip) in enumerate(media.parts):
            screen = "left" if i % 2 == 0 else "right"
            await self.both("black", {}, "black_shown", None, quiet=True)
            await self.clip([screen], clip, "localised", durations[clip])
        await self.clip(["left", "right"], media.theme_clip, "stereo", durations[media.theme_clip])
        await self.both("black", {}, "black_shown", "black")

    async def blank(self) -> None:
        """Black on every connected page, waiting briefly for each page's report (never raising)."""
        screens = [s for s in ("left", "right") if self.backend.connected(s)]
        with contextlib.suppress(Exception):
            reports = await asyncio.gather(
                *(self._present(s, "black", {}, "black_shown", BLANK_WAIT_S) for s in screens)
            )
            self.result.unblanked = [s for s, r in zip(screens, reports, strict=True) if r is None]

    async def _present(
        self, screen: str, op: str, args: dict[str, Any], kind: str, timeout: float
    ) -> dict[str, Any] | None:
        """Send a command; the page's report of it, or None when none came in time."""
        command_id = self.next_id()
        await self.backend.send(screen, op, args, command_id)
        try:
            return await self.events.wait_for(timeout, screen=screen, command_id=command_id, kind=kind)
        except TimeoutError:
            return None

    def next_id(self) -> int:
        self._id += 1
        return self._id

    async def show(
        self, screen: str, op: str, args: dict[str, Any], kind: str, timeout: float = 10.0
    ) -> dict[str, Any] | None:
        report = await self._present(screen, op, args, kind, timeout)
        if report is None:
            errors = [
                e.get("reason", "")
                for e in self.events.events
                if e.get("screen") == screen
                and str(e.get("kind", "")).startswith("page_")
                and e.get("media") == args.get("media")
            ]
            detail = f": {errors[-1]}" if errors else ""
            self.result.problems.append(f"{screen}: {op} {args.get('media', '')} was not presented{detail}")
        return report

    async def both(self, op: str, args: dict[str, Any], kind: str, label: str | None, quiet: bool = False) -> None:
        reports = await asyncio.gather(*(self.show(s, op, args, kind) for s in ("left", "right")))
        if label is not None and not quiet:
            self._line(label, dict(zip(("left", "right"), reports, strict=True)))

    async def clip(self, screens: list[str], media: str, sound: str, duration_s: float) -> None:
        args = {"media": media, "muted": False, "loop": False, "sound": sound, "duration_s": duration_s}
        started = {screen: await self.show(screen, "clip", args, "clip_started") for screen in screens}
        self._line(f"{media} ({sound} sound)", started)
        for screen, report in started.items():
            if report is not None and report.get("sound_blocked"):
                self.result.problems.append(f"{screen}: the browser blocked the sound of {media}")
        limit = duration_s + 5.0 if self.options.clip_max_s is None else self.options.clip_max_s
        ended = await asyncio.gather(*(self._ended(s, int(r["command_id"]), limit) for s, r in started.items() if r))
        if self.options.clip_max_s is None and not all(ended):
            self.result.problems.append(f"{media}: the end of the clip was not reported")
        for screen in screens:
            await self.backend.send(screen, "stop", {}, self.next_id())

    async def _ended(self, screen: str, command_id: int, limit: float) -> bool:
        try:
            await self.events.wait_for(limit, screen=screen, command_id=command_id, kind="clip_ended")
            return True
        except TimeoutError:
            return False

    def _line(self, label: str, reports: dict[str, dict[str, Any] | None]) -> None:
        shown = ", ".join(f"{s} {r['latency_ms']:.0f} ms" if r else f"{s} NOT SHOWN" for s, r in reports.items())
        self.result.lines.append(f"  {label}: {shown}")
        print(self.result.lines[-1], flush=True)
