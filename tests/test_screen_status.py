"""What the session says about its screen pages: who is missing (with the address), lost, restored.

A real `nao-session run` process serves the pages; Debian's chromium (headless, through Playwright)
opens, closes and reopens them; the assertions are on the MCAP log read back with `read_log`.
A page's first connection is not a restoration: `screen_restored` follows a `screen_lost` only.
"""
from __future__ import annotations

import asyncio
import os
import queue
import subprocess
import threading
from pathlib import Path
from typing import IO, Any

from runtime.core.clock import SessionClock
from runtime.log.reader import read_log
from runtime.screens.port import waiting_text
from tests.conftest import CLI, REPO, SCENARIOS, FakeRobotProcess, end_session, free_port
from tests.test_browser_screens import CHROMIUM, CHROMIUM_FLAGS, VIEW, browser_test

LINE_TIMEOUT_S = 90.0   # generous: a busy 2-core machine


def test_waiting_text_names_every_missing_screen_without_the_token() -> None:
    from runtime.screens.browser import BrowserScreens
    from runtime.provider.story import load_story

    async def body() -> str:
        clock = SessionClock(asyncio.get_running_loop(), virtual=False)
        story = load_story(REPO / "stories" / "pip-learns-to-fly" / "story.toml")
        backend = BrowserScreens(clock=clock, host="0.0.0.0", port=8765, media=story.screen_media(), token="s3cret-token",
                                 announce=False)
        return waiting_text(backend, "right")

    text = asyncio.run(body())
    assert text.startswith("waiting for the right screen to connect; not connected: left screen http://")
    assert ":8765/screen/left?token=… (printed at start), right screen http://" in text
    assert "s3cret-token" not in text   # the text goes into the log


class Lines:
    """The process's stdout, line by line, read in a thread (no blocking reads in the test)."""

    def __init__(self, stream: IO[str]) -> None:
        self.seen: list[str] = []
        self._queue: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: IO[str]) -> None:
        try:
            for line in stream:
                self._queue.put(line)
        except ValueError:  # the test closed the pipe (process ended) while this thread was reading
            pass

    def wait_for(self, text: str) -> str:
        while True:
            try:
                line = self._queue.get(timeout=LINE_TIMEOUT_S)
            except queue.Empty:
                raise AssertionError(f"no line with {text!r} within {LINE_TIMEOUT_S} s; saw: {self.seen}") from None
            self.seen.append(line)
            if text in line:
                return line


def session_reasons(log: Any, kind: str) -> list[tuple[float, str]]:
    return [(e.t, e.data.get("reason", "")) for e in log.events if e.topic == "/session" and e.data["kind"] == kind]


@browser_test
def test_missing_screens_are_named_and_only_a_lost_page_is_restored(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    port = free_port()
    token = "status-test-token"  # the session's token, known to the test through NAO_SCREENS_TOKEN
    opened = {s: f"http://127.0.0.1:{port}/screen/{s}?token={token}" for s in ("left", "right")}
    urls = {s: f"http://127.0.0.1:{port}/screen/{s}?token=… (printed at start)" for s in ("left", "right")}
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()   # its own process, 4× faster
    proc = subprocess.Popen([*CLI, "run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot",
                             f"fake+{robot.address}", "--clock", "real", "--screens", f"browser:{port}", "--log-dir", str(tmp_path),
                             "--seed", "3"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "NAO_SCREENS_TOKEN": token})
    try:
        assert proc.stdout is not None
        lines = Lines(proc.stdout)
        waiting = lines.wait_for("waiting for the left screen")   # neither page is open: the first JATT waits
        assert f"not connected: left screen {urls['left']}, right screen {urls['right']}" in waiting
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            left = browser.new_page(viewport=VIEW)
            left.goto(opened["left"])
            browser.new_page(viewport=VIEW).goto(opened["right"])
            lines.wait_for("JATT assessment #1")   # the session went on past the wait, both pages are up
            left.close()
            lines.wait_for("session screen_lost: left screen")
            browser.new_page(viewport=VIEW).goto(opened["left"])
            lines.wait_for("session screen_restored: left screen")
            out, err = proc.communicate(timeout=150)
            browser.close()
    finally:
        end_session(proc, robot)
    assert proc.returncode == 0, "".join(lines.seen) + out + err
    log = read_log(next(tmp_path.glob("*.mcap")))
    warnings = [r for _, r in session_reasons(log, "warning") if r.startswith("waiting for")]
    assert warnings[0] == (f"waiting for the left screen to connect; not connected: left screen {urls['left']}, "
                           f"right screen {urls['right']}")
    # repeated every 5 s while pages are missing; a main-phase JATT on the left may come while its page
    # is closed: then only the left one is missing; before the greeting the session waits for both
    # pages (and their first media, issue 13), so the right one may be the one still missing
    allowed = {warnings[0], f"waiting for the left screen to connect; not connected: left screen {urls['left']}",
               f"waiting for the right screen to connect; not connected: right screen {urls['right']}"}
    assert {w for w in warnings[1:] if not w.startswith("waiting for the screens to load")} <= allowed
    lost, restored = session_reasons(log, "screen_lost"), session_reasons(log, "screen_restored")
    assert [r for _, r in lost] == ["left screen"] and [r for _, r in restored] == ["left screen"]
    assert lost[0][0] <= restored[0][0]
    page_events = [(e.data["screen"], e.data["kind"]) for e in log.events
                   if e.topic == "/screen/event" and e.data["kind"] in ("connected", "disconnected")]
    assert sorted(page_events[:2]) == [("left", "connected"), ("right", "connected")]   # first connections
    assert page_events[2:] == [("left", "disconnected"), ("left", "connected")]


def test_the_waiting_message_is_repeated_until_the_page_is_there() -> None:
    """Issue 20: one warning at 8.5 s, then silence. Now every REMIND_S, with the URLs, until it connects."""
    from runtime.core.bus import EventBus
    from runtime.core.clock import SessionClock, run_with_clock
    from runtime.screens.port import REMIND_S, Screens

    class LatePage:  # a screens backend whose left page connects 12 s into the session
        name = "late"

        def __init__(self, clock: SessionClock) -> None:
            self.clock = clock
            self.up = asyncio.Event()

        def page_url(self, screen: str) -> str | None:
            return f"http://127.0.0.1:1/screen/{screen}"

        def connected(self, screen: str) -> bool:
            return self.up.is_set()

        async def wait_connected(self, screen: str) -> None:
            await self.up.wait()

    async def main() -> list[tuple[float, str]]:
        clock = SessionClock(asyncio.get_running_loop(), virtual=True)
        bus = EventBus(clock)
        seen: list[tuple[float, str]] = []

        class Warnings:
            def on_event(self, event: Any) -> None:
                if event.topic == "/session" and event.data.get("kind") == "warning":
                    seen.append((event.t, event.data["reason"]))

        bus.subscribe(Warnings())
        backend = LatePage(clock)
        asyncio.get_running_loop().call_later(12.0, backend.up.set)
        await Screens(backend, bus, {}).wait_connected("left")  # type: ignore[arg-type]
        seen.append((clock.now(), "connected"))
        return seen

    seen = run_with_clock(main, virtual=True)
    assert [round(t, 3) for t, _ in seen] == [0.0, REMIND_S, 2 * REMIND_S, 12.0]
    assert all("http://127.0.0.1:1/screen/left" in reason for _, reason in seen[:-1])
