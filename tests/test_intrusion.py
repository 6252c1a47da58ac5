"""Nobody gets in through the screens server (issue 18): the token is never handed out, a page at
another name (DNS rebinding, in a real Chromium whose resolver maps evil.example to 127.0.0.1) is
refused, only a page with the token may replace another and the replaced page comes back, and what
a page sends is validated before it reaches the bus. Real server, real sockets, real Chromium.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from runtime.screens.browser import BrowserScreens, EventCollector
from tests.conftest import CLI, REPO, FakeRobotProcess, free_port
from tests.test_browser_screens import (BRIGHTNESS, CHROMIUM, CHROMIUM_FLAGS, STILL_A, VIEW, assert_colour, browser_test,
                                        dimmed, pixels, scenario_for, story_path)

__all__ = ["story_path"]  # the fixture, shared with the browser tests

EVIL = "evil.example"


@dataclass
class Server:
    backend: BrowserScreens
    events: EventCollector

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.backend.port}"

    def kinds(self, since: int = 0) -> list[str]:
        return [e["kind"] for e in self.events.events[since:]]


@asynccontextmanager
async def server(story: Path, **options: Any) -> AsyncIterator[Server]:
    from runtime.core.clock import SessionClock
    from runtime.provider.story import load_story

    clock = SessionClock(asyncio.get_running_loop(), virtual=False)
    options.setdefault("brightness", BRIGHTNESS)
    backend = BrowserScreens(clock=clock, port=0, media=load_story(story).screen_media(), announce=False, **options)
    await backend.start()
    events = EventCollector(backend).start()
    try:
        yield Server(backend, events)
    finally:
        events.stop()
        await backend.close()


@asynccontextmanager
async def chromium(*extra_flags: str) -> AsyncIterator[Any]:
    from playwright.async_api import async_playwright

    async with async_playwright() as p:
        browser = await p.chromium.launch(executable_path=CHROMIUM, args=[*CHROMIUM_FLAGS, *extra_flags],
                                          headless=True)
        try:
            yield browser
        finally:
            await browser.close()


def run(body: Any) -> None:
    asyncio.run(asyncio.wait_for(body(), 120))


# --- the token is never handed out -----------------------------------------------------------------
@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_nothing_is_served_without_the_token_and_the_index_never_shows_it(story_path: Path, host: str) -> None:
    """Before: GET / needed no token and listed the page links with ?token=…; on loopback there was none."""
    async def body() -> None:
        import aiohttp

        async with server(story_path, host=host) as s, aiohttp.ClientSession() as http:
            token = s.backend.token
            assert token and f"?token={token}" in s.backend.url("left"), "the printed URL carries the token"
            for path in ("/", "/screen/left", "/ws/left", "/media/media/a.png", f"/ws/left?token={token[:-1]}x"):
                async with http.get(s.base + path) as resp:
                    text = await resp.text()
                    assert resp.status == 403, path
                    assert token not in text, path
            async with http.get(f"{s.base}/?token={token}") as resp:
                assert resp.status == 200 and "/screen/left?token=" in await resp.text()
            async with http.get(f"{s.base}/media/media/a.png?token={token}") as resp:
                assert resp.status == 200
            async with http.get(s.base + "/static/page.js") as resp:   # public: no secret in the script
                assert resp.status == 200

    run(body)


# --- DNS rebinding in a real Chromium ----------------------------------------------------------------
ATTACK = """
async () => {
  const out = {};
  const base = location.origin;
  try { const r = await fetch(`${base}/?token=${window.LEAKED}`); out.index = r.status; out.index_text = await r.text(); }
  catch (e) { out.index = "failed"; }
  const stolen = window.LEAKED;
  try { out.media = (await fetch(`${base}/media/media/a.png?token=${stolen}`)).status; }
  catch (e) { out.media = "failed"; }
  out.ws = await new Promise((resolve) => {
    const ws = new WebSocket(`ws://${location.host}/ws/left?token=${stolen}`);
    ws.onopen = () => {
      ws.send(JSON.stringify({type: "report", kind: "image_shown", command_id: 1, presented_at: 1,
                              latency_ms: 1, media: "media/a.png"}));
      setTimeout(() => resolve("open"), 500);
    };
    ws.onerror = () => resolve("refused");
  });
  return out;
}
"""


async def _attack_from(browser: Any, url: str, leaked: str) -> dict[str, Any]:
    """The attacker's script running in the origin of `url` (as after the name re-resolved to this
    machine: the document is whatever this server answered, a refusal included), reaching for the
    index, a media file and the left screen's WebSocket."""
    page = await browser.new_page(viewport=VIEW)
    await page.goto(url)
    await page.evaluate(f"window.LEAKED = {json.dumps(leaked)}")
    result: dict[str, Any] = await page.evaluate(ATTACK)
    await page.close()
    return result


@browser_test
def test_dns_rebinding_is_refused_in_chromium(story_path: Path) -> None:
    """A page at evil.example:PORT (the resolver maps the name to 127.0.0.1) could read /, fetch media,
    open /ws/left and forge a report: its Origin equals its Host, so the old Origin check passed."""
    async def body() -> None:
        async with server(story_path) as s, chromium(f"--host-resolver-rules=MAP {EVIL} 127.0.0.1") as browser:
            port, token = s.backend.port, s.backend.token
            attacked = await _attack_from(browser, f"http://{EVIL}:{port}/", leaked=token)
            # even with a leaked token: the Host names another server
            assert attacked["index"] == 403 and token not in attacked.get("index_text", "")
            assert attacked["media"] == 403 and attacked["ws"] == "refused", attacked
            assert not s.backend.connected("left") and s.kinds() == []
            # the control: the same probe from the server's own origin gets in (the probe is sensitive)
            own = await _attack_from(browser, f"http://127.0.0.1:{port}/static/page.css", leaked=token)
            assert own["index"] == 200 and own["media"] == 200 and own["ws"] == "open", own
            await s.events.wait_for(10, screen="left", kind="connected")
            # and a name the operator allows is served (NAO_SCREENS_HOSTS / allowed_hosts)
        async with server(story_path, allowed_hosts=("screens.lab",)) as s, \
                chromium("--host-resolver-rules=MAP screens.lab 127.0.0.1") as browser:
            page = await browser.new_page(viewport=VIEW)
            await page.goto(f"http://screens.lab:{s.backend.port}/screen/left?token={s.backend.token}")
            await s.events.wait_for(20, screen="left", kind="connected")

    run(body)


def test_host_and_origin_rules() -> None:
    from runtime.screens.guard import PageGuard

    loop = PageGuard("127.0.0.1", token="t")
    loop.bound(8765)
    assert loop.host_ok("127.0.0.1:8765") and loop.host_ok("localhost:8765") and loop.host_ok("[::1]:8765")
    for bad in ("evil.example:8765", "127.0.0.1:8766", "127.0.0.1", "", None, "[::1", "10.0.0.5:8765"):
        assert not loop.host_ok(bad), bad
    anywhere = PageGuard("0.0.0.0", token="t", allowed_names=("Screens.Lab",))
    anywhere.bound(8765)
    assert anywhere.host_ok("192.168.1.20:8765") and anywhere.host_ok("screens.lab:8765")
    assert not anywhere.host_ok("evil.example:8765")
    assert PageGuard.origin_ok(None, "127.0.0.1:1") and PageGuard.origin_ok("http://127.0.0.1:1", "127.0.0.1:1")
    for origin in ("null", "http://evil.example:1", "file://", "http://127.0.0.1:2"):
        assert not PageGuard.origin_ok(origin, "127.0.0.1:1"), origin


# --- a second page -----------------------------------------------------------------------------------------
@browser_test
def test_only_a_page_with_the_token_replaces_a_screen_and_the_replaced_page_comes_back(story_path: Path) -> None:
    """Before: any second connection retired the real page for good (it never reconnected)."""
    async def body() -> None:
        import aiohttp

        async with server(story_path) as s, chromium() as browser, aiohttp.ClientSession() as http:
            real = await browser.new_page(viewport=VIEW)
            await real.goto(s.backend.url("left"))
            await s.events.wait_for(20, screen="left", kind="connected")
            await s.backend.send("left", "image", {"media": "media/a.png"}, 1)
            await s.events.wait_for(20, screen="left", kind="image_shown", command_id=1)
            for intruder in ("/ws/left", "/ws/left?token=wrong"):     # no token: cannot take the screen
                with pytest.raises(aiohttp.WSServerHandshakeError):
                    await http.ws_connect(s.base + intruder)
            with pytest.raises(aiohttp.WSServerHandshakeError):       # a foreign site's page, token or not
                await http.ws_connect(s.backend.url("left").replace("/screen/", "/ws/"),
                                      headers={"Origin": "http://evil.example"})
            assert "replaced" not in s.kinds() and (await real.evaluate("window.screenState()"))["connected"]

            mark = s.events.mark()
            second = await http.ws_connect(s.backend.url("left").replace("/screen/", "/ws/"))   # with the token
            reading = asyncio.ensure_future(_drain(second))   # answers the server's pings, as a page would
            replaced = await s.events.wait_for(10, since=mark, screen="left", kind="replaced")
            assert "took the left screen" in replaced["reason"] and "127.0.0.1:" in replaced["reason"]
            await asyncio.sleep(3)   # the real page asks as a standby and is refused while the screen is taken
            state = await real.evaluate("window.screenState()")
            assert state["retired"] and not state["connected"] and s.backend.connected("left")
            mark = s.events.mark()
            await second.close()
            await reading
            back = await s.events.wait_for(15, since=mark, screen="left", kind="image_shown", restored=True)
            assert back["command_id"] == 1
            assert (await real.evaluate("window.screenState()"))["retired"] is False
            assert_colour(await pixels(real), dimmed(STILL_A), "the real page is back with its still")

    run(body)


async def _drain(ws: Any) -> None:
    async for _ in ws:
        pass


# --- what a page sends ----------------------------------------------------------------------------------------
FORGED = [
    {"type": "report", "kind": "clip_started", "command_id": 4242, "presented_at": 1.0, "latency_ms": 1.0,
     "media": "media/a.webm"},                                                        # never issued
    {"type": "report", "kind": "image_shown", "command_id": 1, "presented_at": 1.0, "latency_ms": 1.0,
     "media": "media/FORGED.png"},                                                    # not the story's
    {"type": "report", "kind": "clip_started", "command_id": 1, "presented_at": 1.0, "latency_ms": 1.0,
     "position_s": "not-a-number"},
    {"type": "report", "kind": "image_shown\x1b[2J", "command_id": 1, "presented_at": 1.0, "latency_ms": 1.0},
    {"type": "report", "kind": "image_shown", "command_id": 1, "presented_at": 1.0, "latency_ms": 1.0,
     "extra": [[[]]]},                                                                 # an unknown field
    {"type": "report", "kind": "image_shown", "command_id": 1, "presented_at": 1.0, "latency_ms": 1.0,
     "media": "media/a.png" * 100},
    {"type": "log", "level": "\x1b[31mhacked", "text": "x"},
    {"type": "hello"},
    [1, 2, 3],
]
NESTED = ('{"type": "report", "kind": "image_shown", "command_id": 1, "presented_at": 1.0, "latency_ms": 1.0,'
          ' "media": "media/a.png", "sync_rtt_ms": ' + "[" * 500 + "]" * 500 + "}")
HUGE_NUMBERS = ['{"type": "echo", "n": 1e999}',
                '{"type": "report", "kind": "image_shown", "command_id": 1e999, "presented_at": 1, "latency_ms": 1}',
                '{"type": "ping", "page_ms": 1e999}', "[" * 30000 + "]" * 30000]


def test_forged_reports_are_refused_and_counted_once(story_path: Path) -> None:
    """Before: anything on /ws/* was logged (a never-issued command id, forged media, a string position,
    ESC characters in the kind); a 500-deep list raised RecursionError in the privacy filter."""
    async def body() -> None:
        import aiohttp

        async with server(story_path) as s, aiohttp.ClientSession() as http:
            await s.backend.send("left", "image", {"media": "media/a.png"}, 1)
            ws = await http.ws_connect(s.backend.url("left").replace("/screen/", "/ws/"))
            await s.events.wait_for(10, screen="left", kind="connected")
            mark = s.events.mark()
            for message in [*(json.dumps(m) for m in FORGED), NESTED, *HUGE_NUMBERS]:
                await ws.send_str(message)
            good = {"type": "report", "kind": "image_shown", "command_id": 1, "presented_at": 2.5, "latency_ms": 3,
                    "media": "media/a.png", "restored": True}
            await ws.send_str(json.dumps(good))                               # the control gets through
            shown = await s.events.wait_for(10, since=mark, kind="image_shown")
            assert shown == {"screen": "left", "kind": "image_shown", "command_id": 1, "presented_at": 2.5,
                             "latency_ms": 3.0, "media": "media/a.png", "restored": True}
            await ws.send_str(json.dumps({"type": "log", "level": "warning", "text": "\x1b[2Jbad\x07 news" * 100}))
            logged = await s.events.wait_for(10, since=mark, kind="page_warning")
            assert "\x1b" not in logged["reason"] and "\x07" not in logged["reason"] and len(logged["reason"]) == 500
            await ws.send_str(json.dumps({"type": "echo", "n": 7}))  # still answering after all that
            assert not ws.closed
            seen = s.events.events[mark:]
            assert [e["kind"] for e in seen] == ["page_refused", "image_shown", "page_warning"], seen
            assert "4242" in seen[0]["reason"], "the first refusal is named"
            await ws.close()

    run(body)


def test_a_flooding_page_is_held_to_its_budget(story_path: Path) -> None:
    """Before: 5,739 log messages of 45 KB in 3 s all went to the log (841 KB → 261 MB)."""
    from runtime.screens.messages import BURST, RATE_PER_S

    async def body() -> None:
        import aiohttp

        async with server(story_path) as s, aiohttp.ClientSession() as http:
            ws = await http.ws_connect(s.backend.url("left").replace("/screen/", "/ws/"))
            await s.events.wait_for(10, screen="left", kind="connected")
            mark = s.events.mark()
            flood = json.dumps({"type": "log", "level": "info", "text": "x" * 1900})
            sent, started = 3000, time.monotonic()
            for _ in range(sent):
                await ws.send_str(flood)
            await ws.close()
            await s.events.wait_for(10, since=mark, kind="disconnected")
            took = time.monotonic() - started
            kinds = s.kinds(mark)
            floods = [e for e in s.events.events[mark:] if e["kind"] == "page_flood"]
            assert kinds.count("page_info") <= BURST + RATE_PER_S * took + 1, (kinds.count("page_info"), took)
            assert len(floods) == 2, floods                         # once when it starts, and the count at the end
            dropped = int(floods[-1]["reason"].split()[0])
            assert dropped + kinds.count("page_info") == sent

    run(body)


def test_huge_numbers_and_deep_nesting_print_no_traceback(story_path: Path) -> None:
    """Before: {"type":"echo","n":1e999} printed an aiohttp traceback on the wizard's terminal."""
    port = free_port()
    token = "numbers-token"
    proc = subprocess.Popen([*CLI, "screens-check", str(scenario_for(story_path)), "--screens", f"browser:{port}",
                             "--wait-s", "30"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "NAO_SCREENS_TOKEN": token})

    async def probe() -> None:
        import aiohttp

        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(f"http://127.0.0.1:{port}/ws/left?token={token}")
            for message in HUGE_NUMBERS + [NESTED]:
                await ws.send_str(message)
            await ws.send_str(json.dumps({"type": "ping", "page_ms": 1}))
            answer = json.loads((await ws.receive(5)).data)
            while answer["type"] != "pong":
                answer = json.loads((await ws.receive(5)).data)
            await ws.close()

    try:
        assert proc.stdout is not None and "waiting for the left screen page" in proc.stdout.readline()
        asyncio.run(asyncio.wait_for(probe(), 30))
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert "Traceback" not in err and "Error handling request" not in err, err
    assert proc.returncode == 130, out + err


def test_the_privacy_filter_takes_any_depth() -> None:
    """Before: a ~1 KB report nesting 500 lists raised RecursionError inside bus.publish."""
    from runtime.core.bus import EventBus, PrivacyFilter
    from runtime.core.clock import SessionClock

    deep: Any = "Quillon waved"
    for _ in range(50_000):
        deep = [deep]
    privacy = PrivacyFilter("Quillon", keep_name=False)
    cleaned = privacy.apply({"kind": "x", "extra": deep, "media": "Quillon.png", "pair": ("Quillon", 1)})
    inner = cleaned["extra"]
    for _ in range(50_000):
        inner = inner[0]
    assert inner == "[Name] waved" and cleaned["media"] == "Quillon.png" and cleaned["pair"] == ["[Name]", 1]

    async def publish() -> Any:
        bus = EventBus(SessionClock(asyncio.get_running_loop(), virtual=True), privacy)
        return bus.publish("/screen/event", {"screen": "left", "kind": "page_info", "reason": deep})

    assert asyncio.run(publish()).data["kind"] == "page_info"


# --- the fake robot: no takeover by a stranger ---------------------------------------------------------
class Dealer:
    """A stranger's DEALER on the robot's port (asyncio), speaking the protocol by hand."""

    def __init__(self, address: str) -> None:
        import zmq
        import zmq.asyncio

        self.ctx = zmq.asyncio.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(address)

    async def send(self, message: dict[str, Any] | bytes) -> None:
        await self.sock.send(message if isinstance(message, bytes) else json.dumps(message).encode())

    async def answer(self, kind: str, timeout: float = 3.0) -> dict[str, Any]:
        async with asyncio.timeout(timeout):
            while True:
                message = json.loads(await self.sock.recv())
                if message.get("type") == kind:
                    return message  # type: ignore[no-any-return]

    def close(self) -> None:
        self.sock.close(0)
        self.ctx.term()


def test_a_strangers_hello_does_not_take_the_robot_and_stop_is_always_obeyed() -> None:
    """Before: one {"type":"hello"} from another client, then heartbeats, and the session's own
    commands (its stop too) were refused as "not the controlling client"."""
    from runtime.robots.fake import ZmqFakeRobot

    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()

    async def main() -> dict[str, Any]:
        runtime = ZmqFakeRobot(robot.address)
        await runtime.connect()
        stranger = Dealer(robot.address)
        try:
            await stranger.send({"type": "hello"})
            hello = await stranger.answer("refused")
            for _ in range(4):
                await stranger.send({"type": "heartbeat", "t": 1})
                await asyncio.sleep(0.1)
            said = await runtime.execute("say", {"text": "still mine"})
            await stranger.send({"type": "command", "id": 7, "op": "say", "args": {"text": "I am in"}})
            theirs = await stranger.answer("reply")
            await stranger.send({"type": "command", "id": 8, "op": "stop", "args": {}})
            their_stop = await stranger.answer("reply")
            ours_stop = await runtime.safe_stop()
            return {"hello": hello, "said": said, "theirs": theirs, "their_stop": their_stop, "ours": ours_stop}
        finally:
            stranger.close()
            await runtime.close()

    try:
        result = asyncio.run(asyncio.wait_for(main(), 30))
        state = robot.state()["state"]
    finally:
        robot.stop()
    assert result["hello"]["error"] == "another client controls the robot"
    assert result["said"]["status"] == "done"
    assert result["theirs"]["status"] == "error" and "not the controlling client" in result["theirs"]["error"]
    assert result["their_stop"]["status"] == "done", "stop is obeyed from anyone who got through"
    assert result["ours"] == {"status": "done"}
    assert state["commands"] == 1 and state["speaking"] is None   # only our say ran (stops are not counted)
    assert state["safe_stops"] >= 2


def test_the_runtime_takes_control_back_after_it_was_lost() -> None:
    """A runtime that hung past the robot's watchdog while a stranger said hello gets the robot back
    once the stranger's heartbeat lapses (a hello until welcomed), instead of failing every command."""
    import threading

    from runtime.robots.fake import ZmqFakeRobot

    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()

    def stranger_takes_over() -> None:
        import zmq

        ctx = zmq.Context()
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(robot.address)
        time.sleep(1.5)                      # the hung runtime's heartbeat has lapsed by now
        sock.send(json.dumps({"type": "hello"}).encode())
        for _ in range(3):
            sock.send(json.dumps({"type": "heartbeat", "t": 1}).encode())
            time.sleep(0.1)
        sock.close(0)
        ctx.term()

    async def main() -> dict[str, Any]:
        runtime = ZmqFakeRobot(robot.address)
        await runtime.connect()
        try:
            thread = threading.Thread(target=stranger_takes_over)
            thread.start()
            time.sleep(2.2)                  # the runtime hangs (its loop blocked: no heartbeat)
            thread.join()
            async with asyncio.timeout(5):
                while not runtime.link_up:
                    await asyncio.sleep(0.05)
            return await runtime.execute("say", {"text": "back"})
        finally:
            await runtime.close()

    try:
        said = asyncio.run(asyncio.wait_for(main(), 30))
    finally:
        robot.stop()
    assert said["status"] == "done"


def test_an_oversized_message_is_not_read_or_echoed() -> None:
    """Before: the ROUTER had no MAXMSGSIZE, and a 64 MB heartbeat was read and echoed back."""
    from runtime.robots.fake import ZmqFakeRobot

    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()

    async def main() -> tuple[bool, dict[str, Any]]:
        stranger = Dealer(robot.address)
        runtime = ZmqFakeRobot(robot.address)
        await runtime.connect()
        try:
            await stranger.send(b'{"type": "heartbeat", "t": "' + b"x" * (64 << 20) + b'"}')
            try:
                await stranger.answer("heartbeat_ack", timeout=3.0)
                echoed = True
            except TimeoutError:
                echoed = False
            return echoed, await runtime.execute("say", {"text": "fine"})
        finally:
            stranger.close()
            await runtime.close()

    try:
        echoed, said = asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        robot.stop()
    assert not echoed and said["status"] == "done"


# --- private files ---------------------------------------------------------------------------------------
def _mode(path: Path) -> int:
    import stat

    return stat.S_IMODE(path.stat().st_mode)


def test_logs_are_private_in_a_folder_made_private(tmp_path: Path) -> None:
    """Before: the log was 0644 in a 0755 folder (the umask's)."""
    from tests.conftest import SCENARIOS, nao_session

    made = tmp_path / "new" / "logs"
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot", "fake", "--clock",
                       "virtual", "--log-dir", str(made), "--seed", "1", "--quiet")
    assert done.returncode == 0, done.stderr
    log = next(made.glob("*.mcap"))
    assert _mode(log) == 0o600 and _mode(made) == 0o700 and _mode(made.parent) == 0o700
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o755)
    shared.chmod(0o755)
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot", "fake", "--clock",
                       "virtual", "--log-dir", str(shared), "--seed", "1", "--quiet")
    assert done.returncode == 0, done.stderr
    assert _mode(next(shared.glob("*.mcap"))) == 0o600 and _mode(shared) == 0o755, "the user's folder is left alone"
    recovered = nao_session("recover", str(log), "-o", str(tmp_path / "copy.mcap"))
    assert recovered.returncode == 0, recovered.stderr
    assert _mode(tmp_path / "copy.mcap") == 0o600


def test_a_crash_report_is_private(tmp_path: Path) -> None:
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions
    from runtime.session.run import execute
    from tests.conftest import SCENARIOS

    def break_the_driver(parts: Any, runner: Any) -> None:
        async def broken(op: str, args: dict[str, Any]) -> dict[str, Any]:
            raise RuntimeError("a driver bug")

        parts.robot.backend.execute = broken

    logs = tmp_path / "made" / "logs"
    result = execute(SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), wizard="simulated",
                                    clock="virtual", log_dir=logs, console=False, on_start=break_the_driver))
    assert result.outcome == "error"
    report = next(logs.glob("*.crash.txt"))
    assert _mode(report) == 0o600 and _mode(logs) == 0o700 and "a driver bug" in report.read_text()


# --- keys generate -----------------------------------------------------------------------------------------
def test_keys_generate_never_writes_through_a_planted_link(tmp_path: Path) -> None:
    """Before: `server.key` planted as a link to another file had that file overwritten."""
    from tests.conftest import nao_session

    folder = tmp_path / "keys"
    folder.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (folder / "server.key").symlink_to(victim)
    done = nao_session("keys", "generate", str(folder))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "server.key" in done.stderr and "already exist" in done.stderr
    assert victim.read_text() == "precious\n"
    forced = nao_session("keys", "generate", str(folder), "--force")   # replaces the link, not its target
    assert forced.returncode == 0, forced.stderr
    assert victim.read_text() == "precious\n" and not (folder / "server.key").is_symlink()
    (folder / "authorized_clients" / "client.key").unlink()
    (folder / "authorized_clients" / "client.key").symlink_to(victim)
    again = nao_session("keys", "generate", str(folder), "--force")
    assert again.returncode == 0 and victim.read_text() == "precious\n"


def test_keys_generate_leaves_a_folder_it_did_not_make_alone(tmp_path: Path) -> None:
    """Before: an existing folder (here 0755) was chmodded to 0700."""
    from tests.conftest import nao_session

    existing = tmp_path / "mine"
    existing.mkdir()
    existing.chmod(0o755)
    assert nao_session("keys", "generate", str(existing)).returncode == 0
    assert _mode(existing) == 0o755 and _mode(existing / "server.key_secret") == 0o600
    made = tmp_path / "new" / "keys"
    assert nao_session("keys", "generate", str(made)).returncode == 0
    assert _mode(made) == 0o700 and _mode(made / "authorized_clients") == 0o700
    assert _mode(made / "client.key_secret") == 0o600


# --- the CURVE rule is an allow-list ---------------------------------------------------------------------------
@pytest.mark.parametrize("address,local", [
    ("ipc:///tmp/robot", True), ("inproc://robot", True), ("tcp://127.0.0.1:5590", True), ("tcp://[::1]:1", True),
    ("tipc://{5560,0,0}", False), ("udp://127.0.0.1:5590", False), ("ws://127.0.0.1:5590", False),
    ("pgm://eth0;239.192.1.1:5555", False), ("vmci://1:5590", False), ("tcp://127.0.0.1;192.168.1.20:5590", False),
    ("127.0.0.1:5590", False)])
def test_only_ipc_inproc_and_loopback_tcp_go_without_keys(address: str, local: bool) -> None:
    """Before: the rule listed schemes that need keys, so tipc:// (and udp://, ws://) passed as loopback."""
    from runtime.core.security import address_is_loopback

    assert address_is_loopback(address) is local


def test_a_tipc_link_without_keys_is_refused() -> None:
    """The command line takes only tcp:// and ipc:// today; the rule itself must not let a new one through."""
    from runtime.core.errors import UserError
    from runtime.core.security import require_curve_off_loopback

    with pytest.raises(UserError, match="need CURVE"):
        require_curve_off_loopback("tipc://{5560,0,0}", None, where="--bind")
    require_curve_off_loopback("ipc:///tmp/robot", None, where="--bind")


# --- --rerun spawn streams only to a viewer of ours --------------------------------------------------------------
def test_spawn_refuses_a_stranger_listening_on_the_viewer_port(tmp_path: Path) -> None:
    """Before: `--rerun spawn` (and `replay --spawn`) streamed into whatever already listened on 9876."""
    import socket
    import threading

    from runtime.viewer.convert import SPAWN_PORT
    from tests.conftest import SCENARIOS, nao_session

    recorded = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot", "fake",
                           "--clock", "virtual", "--log-dir", str(tmp_path), "--seed", "1", "--quiet")
    assert recorded.returncode == 0, recorded.stderr
    stranger = socket.socket()
    try:
        stranger.bind(("127.0.0.1", SPAWN_PORT))
    except OSError:
        stranger.close()
        pytest.skip(f"something already listens on the viewer's port {SPAWN_PORT}")
    stranger.listen(8)
    stranger.settimeout(0.2)
    received: list[bytes] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            try:
                conn, _ = stranger.accept()
            except TimeoutError:
                continue
            conn.settimeout(2.0)
            with contextlib.suppress(OSError):
                received.append(conn.recv(65536))
            conn.close()

    thread = threading.Thread(target=listen)
    thread.start()
    try:
        replayed = nao_session("replay", str(next(tmp_path.glob("*.mcap"))), "--spawn", "--save",
                               str(tmp_path / "copy.rrd"), timeout=120)
    finally:
        done.set()
        thread.join()
        stranger.close()
    assert replayed.returncode == 0, replayed.stderr
    assert f"not streaming to port {SPAWN_PORT}" in replayed.stdout + replayed.stderr, replayed
    assert "not a rerun viewer" in replayed.stdout + replayed.stderr
    assert b"".join(received) == b"", "the session's events went to a stranger's server"


# --- held up: keep it so ----------------------------------------------------------------------------------------
TRAVERSALS = [
    "../story.toml", "..%2fstory.toml", "%2e%2e/story.toml", "%2e%2e%2fstory.toml", "media/../story.toml",
    "media/..%2fstory.toml", "media/%2e%2e/story.toml", "media/../../../../etc/passwd", "/etc/passwd",
    "%2fetc%2fpasswd", "media//../story.toml", "media\\..\\story.toml", "..\\story.toml", "media/a.png%00.toml",
    "%252e%252e%252fstory.toml", "....//story.toml", "media/a.png/../../story.toml", "story.toml",
    "media/%c0%ae%c0%ae/story.toml", "~/.bashrc",
]


async def _raw_get(port: int, target: str) -> tuple[int, bytes]:
    """One HTTP/1.1 request with the path sent exactly as written (no client normalising it)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n".encode())
    await writer.drain()
    data = await reader.read()
    writer.close()
    status = int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/") else 0
    return status, data


def test_held_up_no_path_traversal_on_media(story_path: Path) -> None:
    async def body() -> None:
        async with server(story_path) as s:
            token = s.backend.token
            secret = story_path.read_bytes()
            assert len(TRAVERSALS) == 20
            for variant in TRAVERSALS:
                status, data = await _raw_get(s.backend.port, f"/media/{variant}?token={token}")
                assert status in (400, 403, 404), (variant, status)
                assert secret not in data and b"root:" not in data, variant
            status, data = await _raw_get(s.backend.port, f"/media/media/a.png?token={token}")
            assert status == 200 and data.split(b"\r\n\r\n", 1)[1] == (story_path.parent / "media/a.png").read_bytes()

    run(body)


def test_held_up_frames_and_origins(story_path: Path) -> None:
    async def body() -> None:
        import aiohttp

        async with server(story_path) as s, aiohttp.ClientSession() as http:
            ws_url = s.backend.url("left").replace("/screen/", "/ws/")
            for origin in ("null", "http://evil.example", f"http://localhost:{s.backend.port + 1}"):
                with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                    await http.ws_connect(ws_url, headers={"Origin": origin})
                assert refused.value.status == 403, origin
            ws = await http.ws_connect(ws_url, headers={"Origin": f"http://127.0.0.1:{s.backend.port}"})
            await ws.send_bytes(b"\x00\x01binary")
            await ws.send_str("{not json")
            await ws.send_str("")
            await ws.send_str(json.dumps({"type": "ping", "page_ms": 5}))
            while (answer := json.loads((await ws.receive(5)).data))["type"] != "pong":
                pass
            assert answer["page_ms"] == 5 and not ws.closed, "binary and invalid frames are ignored"
            await ws.send_str("x" * 70_000)
            while (await ws.receive(5)).type not in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED):
                pass
            assert ws.close_code == 1009

    run(body)


@browser_test
def test_held_up_no_token_or_secret_key_in_the_log(tmp_path: Path) -> None:
    """A whole session with CURVE keys and browser screens: the token and the secret keys are nowhere in the
    log's bytes or its decompressed records (the name is checked in test_security.py)."""
    from tests.conftest import nao_session
    from tests.test_browser_screens import smoke_session_with_pages
    from tests.test_security import everything_in

    keys = tmp_path / "keys"
    assert nao_session("keys", "generate", str(keys)).returncode == 0
    token = "held-up-token-9f2c"
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25", "--curve-keys", str(keys)).start()
    try:
        done = smoke_session_with_pages(free_port(), robot.address, tmp_path / "logs", "--curve-keys", str(keys),
                                        token=token)
    finally:
        robot.stop()
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"?token={token}" in done.stderr.splitlines()[0], "the operator's terminal shows the token"
    content = everything_in(next((tmp_path / "logs").glob("*.mcap")))
    assert b"/screen/event" in content and b"image_shown" in content, "the pages' reports are in the log"
    assert token.encode() not in content
    for secret_file in ("server.key_secret", "client.key_secret"):
        secret = [line.split(b'"')[1] for line in (keys / secret_file).read_bytes().splitlines()
                  if b"secret-key" in line][0]
        assert secret not in content, secret_file


def test_a_runtime_that_hung_once_is_still_watched() -> None:
    """Before: a watchdog stop disarmed the robot until a new hello, so a runtime that stalled once past
    the watchdog and died later left the robot speaking: nobody watched it any more."""
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()

    async def main() -> dict[str, Any]:
        runtime = Dealer(robot.address)   # the runtime's side of the protocol, by hand
        try:
            await runtime.send({"type": "hello"})
            await runtime.answer("welcome")
            await asyncio.sleep(1.6)      # hung past the 1 s watchdog: one watchdog stop
            for _ in range(4):            # back: beating again
                await runtime.send({"type": "heartbeat", "t": 1})
                await asyncio.sleep(0.2)
            await runtime.send({"type": "command", "id": 1, "op": "say", "args": {"text": "a long story " * 40}})
            await asyncio.sleep(0.3)      # then it dies (no bye, no heartbeat)
        finally:
            runtime.close()
        await asyncio.sleep(2.0)
        return robot.state()

    try:
        state = asyncio.run(asyncio.wait_for(main(), 30))
    finally:
        robot.stop()
    assert state["state"]["watchdog_stops"] == 2, state
    assert state["still_and_silent"] and state["state"]["speaking"] is None, state
