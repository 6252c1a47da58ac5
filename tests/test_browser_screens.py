"""The browser screens in a real headless Chromium: pages, pixels, clips, sound routing, reconnection.

Every check drives the real server (aiohttp, real sockets) and the real page in Debian's
chromium through Playwright (never a downloaded browser); the test skips when no chromium
binary is installed. Waits are for the page's own reports, with generous timeouts.
"""
from __future__ import annotations

import asyncio
import importlib.util
import io
import os
import shutil
import signal
import subprocess
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from runtime.screens.browser import (HEADLESS_CHROMIUM_FLAGS, BrowserScreens, EventCollector, ScreenState,
                                     audio_for, find_chromium)
from runtime.core.security import host_is_loopback
from runtime.screens.factory import parse_screens_address
from runtime.core.errors import UserError
from tests.conftest import CLI, REPO, SCENARIOS, FakeRobotProcess, free_port

STORY_MEDIA = REPO / "stories" / "pip-learns-to-fly" / "media"
STILL_A = (200, 120, 40)
STILL_B = (40, 160, 220)
BRIGHTNESS = 0.5
VIEW: Any = {"width": 320, "height": 180}
CHROMIUM_FLAGS = list(HEADLESS_CHROMIUM_FLAGS)
CHROMIUM = find_chromium()
TOKEN = "test-session-token"  # a session's screens token, known to a test through NAO_SCREENS_TOKEN
TOKEN_ENV = {**os.environ, "NAO_SCREENS_TOKEN": TOKEN}
NO_BROWSER = ("no chromium binary (apt-get install chromium)" if CHROMIUM is None else
              "no playwright package" if importlib.util.find_spec("playwright") is None else "")


def browser_test(fn: Callable[..., None]) -> Callable[..., None]:
    return pytest.mark.browser(pytest.mark.skipif(bool(NO_BROWSER), reason=NO_BROWSER)(fn))


# --- a small story with known still colours -----------------------------------------------------
STORY_TOML = """
title = "Screens test"
theme_clip = "media/theme.webm"
theme_duration_s = 15.0
[greeting]
introduction = "Hello!"
ask_name = "What is your name?"
[farewell]
text = "Goodbye!"
[[parts]]
id = "a"
still = "media/a.png"
clip = "media/a.webm"
narration = ["One."]
[[parts]]
id = "b"
still = "media/b.png"
clip = "media/b.webm"
narration = ["Two."]
"""


@pytest.fixture
def story_path(tmp_path: Path) -> Path:
    from PIL import Image

    media = tmp_path / "story" / "media"
    media.mkdir(parents=True)
    Image.new("RGB", (64, 36), STILL_A).save(media / "a.png")
    Image.new("RGB", (64, 36), STILL_B).save(media / "b.png")
    for name, source in (("a.webm", "p01.webm"), ("b.webm", "p02.webm"), ("theme.webm", "theme.webm")):
        shutil.copy(STORY_MEDIA / source, media / name)
    path = tmp_path / "story" / "story.toml"
    path.write_text(STORY_TOML, encoding="utf-8")
    return path


def scenario_for(story: Path, jatt_sound: str = "panned") -> Path:
    path = story.parent / "scenario.toml"
    path.write_text(f'[session]\ntitle = "Screens check"\nstory = "{story.name}"\n'
                    f'[assessment]\nparts = 1\n[main]\nparts = 1\n'
                    f'[screens]\nbrightness = {BRIGHTNESS}\njatt_sound = "{jatt_sound}"\n', encoding="utf-8")
    return path


# --- harness: the server and a browser on one loop -----------------------------------------------
@dataclass
class Rig:
    backend: BrowserScreens
    events: EventCollector
    browser: Any
    next_id: int = 0

    async def open(self, screen: str, url: str | None = None) -> Any:
        mark = self.events.mark()
        page = await self.browser.new_page(viewport=VIEW)
        await page.goto(url or self.backend.url(screen))
        await self.events.wait_for(20, since=mark, screen=screen, kind="connected")
        return page

    async def command(self, screen: str, op: str, kind: str | None, **args: Any) -> dict[str, Any] | None:
        self.next_id += 1
        mark = self.events.mark()
        await self.backend.send(screen, op, args, self.next_id)
        if kind is None:
            return None
        return await self.events.wait_for(20, since=mark, screen=screen, command_id=self.next_id, kind=kind)


@asynccontextmanager
async def rig(story: Path, **options: Any) -> AsyncIterator[Rig]:
    from playwright.async_api import async_playwright

    from runtime.core.clock import SessionClock
    from runtime.provider.story import load_story

    clock = SessionClock(asyncio.get_running_loop(), virtual=False)
    options.setdefault("brightness", BRIGHTNESS)
    backend = BrowserScreens(clock=clock, port=0, media=load_story(story).screen_media(), announce=False, **options)
    await backend.start()
    events = EventCollector(backend).start()
    try:
        async with async_playwright() as p:
            browser = await p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            try:
                yield Rig(backend, events, browser)
            finally:
                await browser.close()
    finally:
        events.stop()
        await backend.close()


def run(body: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(asyncio.wait_for(body(), 90))


async def pixels(page: Any) -> Any:
    from PIL import Image

    return Image.open(io.BytesIO(await page.screenshot())).convert("RGB")


def assert_colour(image: Any, expected: tuple[int, int, int], where: str, tolerance: int = 6) -> None:
    w, h = image.size
    for x, y in ((w // 2, h // 2), (w // 4, h // 4), (3 * w // 4, 3 * h // 4)):
        got = image.getpixel((x, y))
        assert all(abs(g - e) <= tolerance for g, e in zip(got, expected)), \
            f"{where}: pixel {(x, y)} is {got}, expected {expected}"


def dimmed(colour: tuple[int, int, int]) -> tuple[int, int, int]:
    return tuple(round(c * BRIGHTNESS) for c in colour)  # type: ignore[return-value]


async def clip_state(page: Any) -> dict[str, Any]:
    return (await page.evaluate("window.screenState()"))["clip"]


# --- without a browser ----------------------------------------------------------------------------
def test_screens_address_parsing() -> None:
    assert parse_screens_address("browser") == ("127.0.0.1", 8765)
    assert parse_screens_address("browser:9000") == ("127.0.0.1", 9000)
    assert parse_screens_address("browser:0.0.0.0:9001") == ("0.0.0.0", 9001)
    assert parse_screens_address("browser:[::1]:9002") == ("::1", 9002)
    for bad in ("browser:", "browser:port", "browser:70000", "browserx"):
        with pytest.raises(UserError):
            parse_screens_address(bad)
    assert host_is_loopback("127.0.0.1") and host_is_loopback("::1") and host_is_loopback("localhost")
    assert not host_is_loopback("0.0.0.0") and not host_is_loopback("192.168.1.20")


def test_sound_routing_rules() -> None:
    localised = {"media": "m.webm", "muted": False, "sound": "localised"}
    assert audio_for("left", localised, "panned") == {"muted": False, "pan": -1.0}
    assert audio_for("right", localised, "panned") == {"muted": False, "pan": 1.0}
    assert audio_for("right", localised, "screen_speakers") == {"muted": False, "pan": None}
    assert audio_for("left", {"muted": True, "sound": "none"}, "panned")["muted"] is True
    assert audio_for("left", {"muted": False, "sound": "none"}, "screen_speakers")["muted"] is True
    theme = {"media": "t.webm", "muted": False, "sound": "stereo"}
    playing = ScreenState(op="clip", args={**theme, "_sent_at": 10.0})
    second = audio_for("right", theme, "panned", playing, now=10.01)
    assert second["muted"] is True and second["pan"] == 0.0      # the theme is not heard twice
    assert audio_for("right", theme, "panned", playing, now=30.0) == {"muted": False, "pan": 0.0}
    assert audio_for("right", theme, "screen_speakers", playing, now=10.01) == {"muted": False, "pan": None}


def test_clip_position_for_restoring() -> None:
    state = ScreenState(op="clip", args={"duration_s": 12.0, "loop": False}, started_at=100.0)
    assert state.clip_position(105.0) == (5.0, False)
    assert state.clip_position(200.0) == (12.0, True)                    # ended: hold the last frame
    looping = ScreenState(op="clip", args={"duration_s": 12.0, "loop": True}, started_at=100.0)
    assert looping.clip_position(125.0) == pytest.approx((1.0, False))
    stopped = ScreenState(op="clip", args={"duration_s": 12.0}, started_at=100.0, held_at_s=3.5)
    assert stopped.clip_position(150.0) == (3.5, True)


# --- in Chromium ----------------------------------------------------------------------------------
@browser_test
def test_page_connects_and_shows_still_then_black(story_path: Path) -> None:
    async def body() -> None:
        async with rig(story_path) as r:
            page = await r.open("left")
            assert r.backend.connected("left") and not r.backend.connected("right")
            before = r.backend.clock.now()
            shown = await r.command("left", "image", "image_shown", media="media/a.png")
            assert shown is not None
            assert before <= shown["presented_at"] <= r.backend.clock.now()
            assert 0 <= shown["latency_ms"] < 5000 and shown["media"] == "media/a.png"
            assert_colour(await pixels(page), dimmed(STILL_A), "still a at brightness 0.5")
            await r.command("left", "image", "image_shown", media="media/b.png")
            assert_colour(await pixels(page), dimmed(STILL_B), "still b")
            black = await r.command("left", "black", "black_shown")
            assert black is not None and black["presented_at"] >= shown["presented_at"]
            assert_colour(await pixels(page), (0, 0, 0), "black", tolerance=1)
            state = await page.evaluate("window.screenState()")
            assert state["shown"] == [] and state["brightness"] == pytest.approx(BRIGHTNESS)

    run(body)


@browser_test
def test_loaded_stills_are_painted_transparent_layers_that_never_show_through(story_path: Path) -> None:
    """A loaded still is already in the page, painted as a transparent layer (showing it changes
    only its opacity: docs/screens.md): the screen stays black until a command shows it, a still
    loaded later does not show through the one on screen, and black hides them all."""
    async def body() -> None:
        async with rig(story_path) as r:
            mark = r.events.mark()
            page = await r.open("left")
            for medium in ("media/a.png", "media/a.webm"):
                await r.events.wait_for(20, since=mark, screen="left", kind="media_loaded", media=medium)
            assert_colour(await pixels(page), (0, 0, 0), "loaded, nothing shown yet", tolerance=1)
            style = "[...document.querySelectorAll('img.layer')].map((e) => getComputedStyle(e).opacity)"
            assert await page.evaluate(style) == ["0"]
            mark = r.events.mark()
            await r.command("left", "image", "image_shown", media="media/a.png")
            await r.events.wait_for(20, since=mark, screen="left", kind="media_loaded", media="media/b.png")
            assert_colour(await pixels(page), dimmed(STILL_A), "still a, with b loaded behind it")
            await r.command("left", "image", "image_shown", media="media/b.png")
            assert_colour(await pixels(page), dimmed(STILL_B), "still b")
            await r.command("left", "image", "image_shown", media="media/a.png")
            assert_colour(await pixels(page), dimmed(STILL_A), "still a again, over b")
            assert sorted(await page.evaluate(style)) == ["0", "1"]
            await r.command("left", "black", "black_shown")
            assert_colour(await pixels(page), (0, 0, 0), "black over both loaded stills", tolerance=1)

    run(body)

@browser_test
def test_clips_play_muted_or_localised_stop_and_end(story_path: Path) -> None:
    async def body() -> None:
        async with rig(story_path, jatt_sound="panned") as r:
            left, right = await r.open("left"), await r.open("right")
            muted = await r.command("left", "clip", "clip_started", media="media/a.webm", muted=True,
                                    loop=False, sound="none", duration_s=12.0)
            assert muted is not None and muted["muted"] is True and muted["paused"] is False
            assert max((await pixels(left)).getpixel((160, 90))) > 10        # a video frame, not black
            t0 = (await clip_state(left))["currentTime"]
            await asyncio.sleep(0.5)
            playing = await clip_state(left)
            assert playing["currentTime"] > t0 and not playing["paused"] and playing["muted"]

            loud = await r.command("right", "clip", "clip_started", media="media/b.webm", muted=False,
                                   loop=True, sound="localised", duration_s=12.0)
            assert loud is not None and loud["muted"] is False and loud["pan"] == 1.0 and loud["loop"] is True
            state = await right.evaluate("window.screenState()")
            assert state["clip"]["pan"] == 1.0 and not state["clip"]["muted"] and state["audio"] == "running"

            await r.command("left", "unmute", "clip_unmuted")
            assert (await clip_state(left))["muted"] is False
            stopped = await r.command("left", "stop", "clip_stopped")
            assert stopped is not None and stopped["paused"] is True
            held = await clip_state(left)
            await asyncio.sleep(0.3)
            assert (await clip_state(left))["currentTime"] == held["currentTime"]    # holds its frame
            assert held["paused"]

            ending = await r.command("left", "clip", "clip_started", media="media/a.webm", muted=True,
                                     loop=False, sound="none", from_s=11.0, duration_s=12.0)
            assert ending is not None
            ended = await r.events.wait_for(20, screen="left", kind="clip_ended", command_id=r.next_id)
            assert ended["presented_at"] > ending["presented_at"] + 0.5
            assert (await clip_state(left))["ended"] is True
            image = await pixels(left)
            assert max(image.getpixel((160, 90))) > 10      # the last frame stays, not black

    run(body)


@browser_test
def test_reconnecting_page_gets_the_current_state(story_path: Path) -> None:
    async def body() -> None:
        async with rig(story_path) as r:
            page = await r.open("left")
            await r.command("left", "image", "image_shown", media="media/a.png")
            mark = r.events.mark()
            await page.close()
            await r.events.wait_for(20, since=mark, screen="left", kind="disconnected")
            assert not r.backend.connected("left")
            await r.command("left", "image", None, media="media/b.png")   # sent while no page is there
            mark = r.events.mark()
            page = await r.open("left")
            restored = await r.events.wait_for(20, since=mark, screen="left", kind="image_shown")
            assert restored["restored"] is True and restored["command_id"] == r.next_id
            assert_colour(await pixels(page), dimmed(STILL_B), "restored still")

            started = await r.command("left", "clip", "clip_started", media="media/a.webm", muted=True, loop=False,
                                      sound="none", duration_s=12.0)
            assert started is not None
            await asyncio.sleep(1.0)
            await page.close()
            mark = r.events.mark()
            page = await r.open("left")
            again = await r.events.wait_for(20, since=mark, screen="left", kind="clip_started")
            assert again["restored"] is True and again["position_s"] >= 0.9
            state = await clip_state(page)
            assert state["media"] == "media/a.webm" and not state["paused"] and state["currentTime"] >= 0.9

            newer = await r.browser.new_page(viewport=VIEW)          # a second page takes over the screen
            mark = r.events.mark()
            await newer.goto(r.backend.url("left"))
            await r.events.wait_for(20, since=mark, screen="left", kind="clip_started", restored=True)
            await asyncio.sleep(1.5)
            assert (await page.evaluate("window.screenState()"))["connected"] is False
            assert r.backend.connected("left")

    run(body)


@browser_test
def test_non_loopback_needs_the_token(story_path: Path) -> None:
    async def body() -> None:
        import aiohttp

        async with rig(story_path, host="0.0.0.0", token="s3cret-token") as r:
            base = f"http://127.0.0.1:{r.backend.port}"
            assert r.backend.url("left").endswith("/screen/left?token=s3cret-token")
            async with aiohttp.ClientSession() as http:
                for path in ("/ws/left", "/media/media/a.png", "/ws/left?token=wrong"):
                    async with http.get(base + path) as resp:
                        assert resp.status == 403, path
                async with http.get(base + "/media/media/a.png?token=s3cret-token") as resp:
                    assert resp.status == 200
                async with http.get(base + "/media/story.toml?token=s3cret-token") as resp:
                    assert resp.status == 404         # only the story's media are served
            page = await r.open("left", url=f"{base}/screen/left?token=s3cret-token")
            await r.command("left", "image", "image_shown", media="media/a.png")
            assert_colour(await pixels(page), dimmed(STILL_A), "still through the token")

    run(body)


@contextmanager
def screens_check_with_pages(story: Path, *options: str) -> Iterator[tuple[subprocess.Popen[str], list[Any]]]:
    """`nao-session screens-check` in its own process with both pages open in headless Chromium."""
    from playwright.sync_api import sync_playwright

    port = free_port()
    proc = subprocess.Popen([*CLI, "screens-check", str(scenario_for(story)), "--screens", f"browser:{port}",
                             "--wait-s", "60", *options],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=TOKEN_ENV)
    try:
        assert proc.stdout is not None
        assert "waiting for the left screen page" in proc.stdout.readline()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            pages = [browser.new_page(viewport=VIEW) for _ in range(2)]
            for page, screen in zip(pages, ("left", "right")):
                page.goto(f"http://127.0.0.1:{port}/screen/{screen}?token={TOKEN}")
            try:
                yield proc, pages
            finally:
                browser.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
        proc.wait()


@browser_test
def test_screens_check_command(story_path: Path) -> None:
    with screens_check_with_pages(story_path, "--pattern-s", "0.3", "--still-s", "0.2", "--clip-max-s", "0.5"
                                  ) as (proc, _):
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, out + err
    for label in ("test pattern", "media/a.png", "media/b.png", "media/a.webm (localised sound)",
                  "media/b.webm (localised sound)", "media/theme.webm (stereo sound)"):
        assert f"  {label}: " in out, out
    assert "NOT SHOWN" not in out and "screens check: ok" in out


def wait_playing(page: Any, media: str) -> None:
    page.wait_for_function("m => { const s = window.screenState(); return s.live && s.clip && s.clip.media === m"
                           " && !s.clip.paused && s.clip.currentTime > 0; }", arg=media, timeout=30_000)


def wait_blacked_out(page: Any, where: str) -> float:
    """Seconds until the page's pixels are black with every clip paused and muted (fails after 10 s)."""
    start = time.monotonic()
    while time.monotonic() - start < 10:
        state = page.evaluate("window.screenState()")
        image = pixels_sync(page)
        if not state["live"] and max(max(image.getpixel((x, y))) for x in (40, 160, 280) for y in (30, 90, 150)) <= 1:
            assert state["shown"] == [] and state["clip"] is None, where
            assert state["videos"] and all(v["paused"] and v["muted"] for v in state["videos"]), (where, state)
            return time.monotonic() - start
        time.sleep(0.1)
    raise AssertionError(f"{where}: still lit 10 s later: {state}")


@browser_test
def test_pages_black_out_when_the_runtime_hangs_or_dies(story_path: Path) -> None:
    """The page's watchdog: a hung runtime (SIGSTOP, socket open) or a killed one (kill -9) leaves no
    still and no sounding clip on a screen; a runtime that comes back restores what should be shown."""
    with screens_check_with_pages(story_path, "--pattern-s", "0", "--still-s", "0", "--clip-max-s", "5"
                                  ) as (proc, (left, right)):
        wait_playing(left, "media/a.webm")
        assert max(pixels_sync(left).getpixel((160, 90))) > 10          # a lit video frame
        os.kill(proc.pid, signal.SIGSTOP)
        hung = wait_blacked_out(left, "left, runtime hung")
        os.kill(proc.pid, signal.SIGCONT)
        wait_playing(left, "media/a.webm")                                # reconnected and restored
        assert max(pixels_sync(left).getpixel((160, 90))) > 10
        wait_playing(right, "media/b.webm")                               # the check went on
        proc.kill()
        proc.wait(10)
        killed = wait_blacked_out(right, "right, runtime killed")
        wait_blacked_out(left, "left, runtime killed")
    print(f"black after the runtime hung: {hung:.2f} s, after kill -9: {killed:.2f} s")
    assert proc.returncode == -signal.SIGKILL


@browser_test
def test_screens_check_blanks_both_pages_on_sigterm(story_path: Path) -> None:
    with screens_check_with_pages(story_path, "--pattern-s", "0", "--still-s", "0") as (proc, pages):
        wait_playing(pages[0], "media/a.webm")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        for page, screen in zip(pages, ("left", "right")):
            wait_blacked_out(page, screen)
        commands = [page.evaluate("window.screenState()")["last_command"] for page in pages]
    assert proc.returncode == 130, out + err
    assert "nao-session: SIGTERM: screens check stopped; both screens black" in err, err
    assert "Traceback" not in err
    assert [c["op"] for c in commands] == ["black", "black"]     # blanked by the runtime, then closed


def test_screens_check_ctrl_c_while_waiting_for_pages(story_path: Path) -> None:
    proc = subprocess.Popen([*CLI, "screens-check", str(scenario_for(story_path)), "--screens",
                             f"browser:{free_port()}"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stdout is not None and "waiting for the left screen page" in proc.stdout.readline()
    assert "waiting for the right screen page: http://127.0.0.1:" in proc.stdout.readline()  # both named at once
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "nao-session: SIGINT: screens check stopped" in err, out + err
    assert "Traceback" not in err


def pixels_sync(page: Any) -> Any:
    from PIL import Image

    return Image.open(io.BytesIO(page.screenshot())).convert("RGB")


def test_screens_check_without_pages_fails_clearly(story_path: Path) -> None:
    port = free_port()
    result = subprocess.run([*CLI, "screens-check", str(scenario_for(story_path)), "--screens", f"browser:{port}",
                             "--wait-s", "0.5"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert result.returncode == 2
    assert "the left screen page did not connect within 0.5 s" in result.stderr
    assert "Traceback" not in result.stderr
    for screen in ("left", "right"):  # issue 20: each page's URL once, not twice in two formats
        assert result.stdout.count(f"127.0.0.1:{port}/screen/{screen}") == 1, result
    assert "screen page: http" not in result.stderr  # the session's announcement is not repeated here


# --- a whole session with real screens ---------------------------------------------------------------
def smoke_session_with_pages(port: int, robot: str, log_dir: Path, *options: str,
                             token: str = TOKEN) -> subprocess.CompletedProcess[str]:
    """The smoke scenario run to its end on the fake robot at `robot`, with both pages open in Chromium
    (the session's token given by NAO_SCREENS_TOKEN); the first stderr line, the announcement, is kept."""
    from playwright.sync_api import sync_playwright

    proc = subprocess.Popen([*CLI, "run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot",
                             f"fake+{robot}", "--clock", "real", "--screens", f"browser:{port}",
                             "--log-dir", str(log_dir), "--quiet", "--seed", "3", *options],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "NAO_SCREENS_TOKEN": token})
    try:
        assert proc.stderr is not None  # a session announces its pages on stderr
        announced = proc.stderr.readline()
        assert "left screen page" in announced
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            for screen in ("left", "right"):
                browser.new_page(viewport=VIEW).goto(f"http://127.0.0.1:{port}/screen/{screen}?token={token}")
            out, err = proc.communicate(timeout=150)
            browser.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, announced + err)
@browser_test
def test_smoke_session_logs_what_the_screens_presented(tmp_path: Path) -> None:
    from runtime.log.reader import read_log

    port = free_port()
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()
    try:
        done = smoke_session_with_pages(port, robot.address, tmp_path)
    finally:
        robot.stop()
    assert done.returncode == 0, done.stdout + done.stderr
    log = read_log(next(tmp_path.glob("*.mcap")))
    commands = {e.data["id"]: e for e in log.events if e.topic == "/screen/command"}
    reports = [e for e in log.events if e.topic == "/screen/event" and "presented_at" in e.data]
    kinds = {e.data["kind"] for e in reports}
    assert {"image_shown", "black_shown", "clip_started"} <= kinds, kinds
    end = max(e.t for e in log.events)
    for event in reports:
        command = commands[event.data["command_id"]]
        assert command.data["screen"] == event.data["screen"]
        assert command.t - 0.05 <= event.data["presented_at"] <= end + 0.05
        assert 0 <= event.data["latency_ms"] < 5000
    shown = {(e.data["screen"], e.data["kind"]) for e in reports}
    assert ("left", "black_shown") in shown and ("right", "black_shown") in shown
    assert any(m.get("screens") == f"browser:{port}" for m in log.metadata.values())


def test_bad_or_busy_screens_port_is_a_clear_user_error() -> None:
    import socket

    base = ["run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--clock", "real", "--quiet"]
    bad = subprocess.run([*CLI, *base, "--screens", "browser:eighty"], capture_output=True, text=True,
                         timeout=60, cwd=REPO)
    assert bad.returncode == 2 and "--screens: bad port 'eighty'" in bad.stderr and "Traceback" not in bad.stderr
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        taken = subprocess.run([*CLI, *base, "--screens", f"browser:{port}"], capture_output=True, text=True,
                               timeout=60, cwd=REPO)
    assert taken.returncode == 2 and "Traceback" not in taken.stderr
    assert f"--screens: cannot serve the screen pages on 127.0.0.1:{port}" in taken.stderr
