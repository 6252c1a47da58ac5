"""Real screens: each of the two screens is a browser page, driven over a WebSocket.

The runtime serves (aiohttp, one port, 127.0.0.1 unless told otherwise):

  /screen/left, /screen/right     the screen page (runtime/screens/page/), full-screen in kiosk mode
  /ws/left, /ws/right             the page's WebSocket: commands in, presentation reports out
                                  (?page=ID&conn=N: the page's random id and its attempt number)
  /media/<story-relative path>    the story's media files (only those the story names)

Protocol (JSON text frames):

  runtime → page  {"type": "hello", "screen", "brightness", "jatt_sound", "preload": [...], "keep": [...]}
                  {"type": "cmd", "id", "op", "args", "sent_at"}      sent_at: session seconds
                  {"type": "preload", "media": [...], "keep": [...]}
                  {"type": "pong", "page_ms", "server_ms"}            clock sync reply
                  {"type": "echo", "n"}                               bare round trip (benchmarks)
                  {"type": "beat"}                                    every BEAT_S: the runtime is alive
  page → runtime  {"type": "ping", "page_ms"}
                  {"type": "report", "kind", "command_id", "presented_at", "latency_ms", ...}
                  {"type": "log", "level", "text", "media"?}
                  {"type": "loaded", "media"}                         a preloaded medium is fetched and decoded
                  {"type": "echo", "n"}

Who may connect: every route is behind `PageGuard` (runtime/screens/guard.py): the Host must name
this server, a browser's Origin must be this server, and the session's token must be in the
query — on loopback too (the printed URLs carry it). What a page sends is validated against
runtime/screens/messages.py before it reaches the bus: known types and report kinds only, typed
and bounded fields, command ids this screen was sent, the story's media names, and a per-page
message budget (the excess dropped, counted and logged once).

The page keeps its own clock (`performance.now()`) in step with the session clock by NTP-style
pings (the offset of the fastest of the last pings), so it reports `presented_at` directly on
the session clock and `latency_ms` from the command's `sent_at` (taken just before the frame
leaves the runtime) to the presentation it measured: the frame after the change was painted
(two `requestAnimationFrame`s) for stills and black, the first video frame's expected display
time (`requestVideoFrameCallback`) for clips.

Sound (`jatt_sound`): with "screen_speakers" each page plays its clips' sound on its own output
(its display's speakers); with "panned" both pages share one stereo output, so a clip with
`sound="localised"` is panned fully to its screen's side (left screen → left channel) and other
sounding clips play centred (the second of two identical clips started together on both screens
stays silent, so the theme song is not heard twice).

Watchdog: a page that has heard nothing from the runtime for 1.5 s (three beats), or whose socket
closed, blacks out at once (black, clips paused and muted, reports dropped) and keeps reconnecting,
so a killed or hung runtime never leaves a still or a sounding clip on a screen. A page that
(re)connects gets the current state again: the still, black, or the clip at the
position it should have reached (held if it was stopped or has ended). One page per screen: a
newer page for the same screen replaces the older one (it has the token too: strangers cannot),
and the operator is told; the replaced page keeps asking, as a standby (`?standby=1`), and takes
the screen back as soon as it is free again. A page's own connection attempts that arrive late
(queued while the runtime hung) are refused in favour of its newest.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import secrets
import socket
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.core.clock import SessionClock
from runtime.screens.guard import TOKEN_ENV, PageGuard, listening_socket
from runtime.screens.messages import (
    Echo,
    InvalidPageMessage,
    Loaded,
    Log,
    Ping,
    RateLimit,
    Report,
    parse_page_message,
    printable,
    report_fields,
)
from runtime.screens.port import SCREEN_NAMES, SCREEN_OPS
from runtime.screens.spec import DEFAULT_HOST, DEFAULT_PORT, StoryMedia

if TYPE_CHECKING:
    from aiohttp import web


__all__ = ["TOKEN_ENV", "BrowserScreens", "EventCollector"]

CLOSE_REPLACED = 4001  # a newer page took this screen: the old page must not reconnect
CLOSE_STALE = 4002  # an older connection attempt of the page already attached
BEAT_S = 0.5  # the runtime's heartbeat to each page (the page's watchdog: 1.5 s)
HEARTBEAT_S = 2.0  # WebSocket ping interval; a page silent for ~1.5x this is dropped
MAX_PAGE_VIDEOS = 6  # preloaded clips a page keeps decoded (least recently used go first)
DUPLICATE_SOUND_WINDOW_S = 1.0
SCREEN_PAGE_OPS = (*SCREEN_OPS, "pattern")
PUBLIC_PATHS = ("/static/", "/favicon.ico")  # the page's script and style: no secret in them


# How tests and benchmarks start Debian's chromium (never a downloaded browser build).
HEADLESS_CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--autoplay-policy=no-user-gesture-required",
)


def find_chromium() -> str | None:
    """The system's chromium binary, or None."""
    import shutil

    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None


def media_kind(media: str) -> str:
    return "image" if Path(media).suffix.lower() in (".png", ".jpg", ".jpeg", ".webp", ".gif") else "video"


@dataclass
class ScreenState:
    """What one screen should be showing now (to restore a page that reconnects)."""

    op: str = "black"
    args: dict[str, Any] = field(default_factory=dict)
    command_id: int = 0
    started_at: float | None = None  # session time at which the clip was at position 0
    held_at_s: float | None = None  # clip position where it was stopped or ended

    def clip_position(self, now: float) -> tuple[float, bool]:
        """(position in seconds, held?) of the clip now."""
        if self.held_at_s is not None:
            return self.held_at_s, True
        from_s = float(self.args.get("from_s", 0.0))
        position = from_s if self.started_at is None else max(0.0, now - self.started_at)
        duration = float(self.args.get("duration_s") or 0.0)
        if duration <= 0:
            return position, False
        if self.args.get("loop"):
            return position % duration, False
        return (duration, True) if position >= duration else (position, False)


def audio_for(
    screen: str, args: dict[str, Any], jatt_sound: str, other: ScreenState | None = None, now: float = 0.0
) -> dict[str, Any]:
    """How the page should play a clip's sound: {"muted": bool, "pan": float | None}.

    `pan` None plays through the element (the page's own output); a number routes the sound
    through a stereo panner (-1 left … +1 right) on the shared output.
    """
    sound = args.get("sound", "stereo")
    muted = bool(args.get("muted", False)) or sound == "none"
    if jatt_sound != "panned":
        return {"muted": muted, "pan": None}
    if sound == "localised":
        return {"muted": muted, "pan": -1.0 if screen == "left" else 1.0}
    if not muted and other is not None and _same_sound_just_started(args, other, now):
        return {"muted": True, "pan": 0.0, "duplicate_sound": True}
    return {"muted": muted, "pan": 0.0}


def _same_sound_just_started(args: dict[str, Any], other: ScreenState, now: float) -> bool:
    if other.op != "clip" or other.held_at_s is not None or other.args.get("media") != args.get("media"):
        return False
    if other.args.get("muted") or other.args.get("sound") == "localised":
        return False
    sent_at = float(other.args.get("_sent_at", -math.inf))
    return now - sent_at <= DUPLICATE_SOUND_WINDOW_S


class _Page:
    """One connected page."""

    def __init__(
        self, ws: web.WebSocketResponse, page_id: str = "", conn: int = 0, *, standby: bool = False, remote: str = ""
    ) -> None:
        self.ws = ws
        self.page_id = page_id  # the page's random id ("" for clients that send none)
        self.conn = conn  # its connection attempt number
        self.standby = standby  # a replaced page asking whether the screen is free again
        self.remote = remote  # the peer's address, to tell the operator who took a screen
        self.echo_waiters: dict[int, asyncio.Future[float]] = {}
        self.budget = RateLimit()
        self.refused = 0  # messages that failed validation (the first one is logged)
        self.loaded: set[str] = set()  # media this page reported fetched and decoded (ready to show at once)

    def older_than(self, other: _Page) -> bool:
        """Is this an earlier connection of the same page as `other` (so this one is stale)?"""
        return bool(self.page_id) and self.page_id == other.page_id and other.conn > self.conn


async def _beat(page: _Page) -> None:
    """The heartbeat the page's watchdog waits for (it blacks out after three missed beats)."""
    beat = json.dumps({"type": "beat"})
    while not page.ws.closed:
        with contextlib.suppress(ConnectionError, RuntimeError):
            await page.ws.send_str(beat)
        await asyncio.sleep(BEAT_S)


class BrowserScreens:
    """The screens port on real browser pages (see the module docstring for the protocol)."""

    name = "browser"

    def __init__(
        self,
        *,
        clock: SessionClock,
        port: int = DEFAULT_PORT,
        media: StoryMedia,
        brightness: float = 0.4,
        jatt_sound: str = "screen_speakers",
        host: str = DEFAULT_HOST,
        token: str | None = None,
        allowed_hosts: tuple[str, ...] = (),
        announce: bool = True,
    ) -> None:
        self.clock = clock
        self.host = host
        self.port = port
        self.media = media
        self.brightness = brightness
        self.jatt_sound = jatt_sound
        self.announce = announce
        self.guard = PageGuard(host, token=token, allowed_names=allowed_hosts)
        self.token = self.guard.token
        self.state: dict[str, ScreenState] = {s: ScreenState() for s in SCREEN_NAMES}
        self._media = media.files
        self._pages: dict[str, _Page] = {}
        self._locks = {s: asyncio.Lock() for s in SCREEN_NAMES}
        self._connected = {s: asyncio.Event() for s in SCREEN_NAMES}
        self._events: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self._issued: dict[str, set[int]] = {s: set() for s in SCREEN_NAMES}  # command ids each screen was sent
        self._runner: web.AppRunner | None = None
        self._echo_n = 0
        self._instance = secrets.token_hex(8)  # a page that meets a new server drops its media cache
        self._replies: set[asyncio.Task[None]] = set()  # pongs being sent (held so they are not collected)
        self._media_loaded = asyncio.Event()  # set (and replaced) whenever a page reports a medium loaded
        # More routes on this server, behind the same guard (the session's wizard and coder panels);
        # each is called with the app before the server starts.
        self.mounts: list[Callable[[web.Application], None]] = []

    # --- the port ---------------------------------------------------------------------------------
    async def start(self) -> None:
        from aiohttp import web

        app = web.Application(middlewares=[self.guard.middleware(public=PUBLIC_PATHS)])
        app.router.add_get("/", self._index)
        app.router.add_get("/favicon.ico", _no_content)
        app.router.add_get("/screen/{screen}", self._page)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws/{screen}", self._websocket)
        app.router.add_get("/media/{path:.+}", self._media_file)
        for mount in self.mounts:
            mount(app)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await self._runner.setup()
        sock = listening_socket(self.host, self.port, serving="the screen pages", where="--screens")
        await web.SockSite(self._runner, sock).start()
        self.port = int(sock.getsockname()[1])
        self.guard.bound(self.port)
        if self.announce:
            for screen in SCREEN_NAMES:
                print(f"nao-session: {screen} screen page: {self.url(screen)}", file=sys.stderr, flush=True)

    def url(self, screen: str) -> str:
        host = self.host if self.host not in ("0.0.0.0", "::") else socket.gethostname()
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}{self.guard.link(f'/screen/{screen}')}"

    def page_url(self, screen: str) -> str | None:
        return self.url(screen)

    def connected(self, screen: str) -> bool:
        return screen in self._pages

    async def wait_connected(self, screen: str) -> None:
        await self._connected[screen].wait()

    async def events(self) -> Any:
        while True:
            yield await self._events.get()

    def missing_media(self, screen: str, media: list[str]) -> list[str]:
        page = self._pages.get(screen)
        loaded = page.loaded if page is not None else set()
        return [m for m in media if m not in loaded]

    async def wait_media(self, screen: str, media: list[str]) -> None:
        while True:
            changed = self._media_loaded
            if not self.missing_media(screen, media):
                return
            await changed.wait()

    async def send(self, screen: str, op: str, args: dict[str, Any], command_id: int) -> None:
        if screen not in SCREEN_NAMES or op not in SCREEN_PAGE_OPS:
            raise ValueError(f"unknown screen command {screen!r} {op!r}")
        async with self._locks[screen]:
            if op == "preload":
                await self._send_preload(screen, [str(args["media"])])
                return
            page_args = self._page_args(screen, op, args)
            self._issued[screen].add(command_id)
            self._remember(screen, op, page_args, command_id)
            page = self._pages.get(screen)
            if page is not None:
                await self._command(page, command_id, op, page_args)
                await self._send_preload(screen, self._following(str(args.get("media", ""))))

    async def close(self) -> None:
        for page in list(self._pages.values()):
            with contextlib.suppress(Exception):
                await page.ws.close(code=1001, message=b"session ended")
        self._pages.clear()
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    # --- extras: benchmarks and the screens check ------------------------------------------------
    async def echo(self, screen: str, timeout: float = 5.0) -> float:
        """A bare WebSocket round trip to the page (no rendering), in milliseconds."""
        page = self._pages[screen]
        self._echo_n += 1
        n = self._echo_n
        future: asyncio.Future[float] = asyncio.get_running_loop().create_future()
        page.echo_waiters[n] = future
        sent = self.clock.now()
        await page.ws.send_str(json.dumps({"type": "echo", "n": n}))
        try:
            async with asyncio.timeout(timeout):
                received = await future
        finally:
            page.echo_waiters.pop(n, None)
        return (received - sent) * 1000.0

    # --- commands ---------------------------------------------------------------------------------
    def _page_args(self, screen: str, op: str, args: dict[str, Any]) -> dict[str, Any]:
        page_args = {k: v for k, v in args.items() if not k.startswith("_")}
        now = self.clock.now()
        if op == "clip":
            other = self.state[_other(screen)]
            page_args.update(audio_for(screen, args, self.jatt_sound, other, now))
            page_args["_sent_at"] = now
            still = self._still_of(str(args.get("media", "")))
            if still:
                page_args["still"] = still
        elif op == "unmute":
            current = self.state[screen].args
            page_args.update(
                audio_for(screen, {**current, "muted": False, "sound": _unmuted_sound(current)}, self.jatt_sound)
            )
        return page_args

    def _remember(self, screen: str, op: str, args: dict[str, Any], command_id: int) -> None:
        state = self.state[screen]
        if op in ("image", "black", "clip", "pattern"):
            self.state[screen] = ScreenState(
                op=op,
                args=dict(args),
                command_id=command_id,
                started_at=self.clock.now() - float(args.get("from_s", 0.0)) if op == "clip" else None,
            )
        elif op == "stop" and state.op == "clip" and state.held_at_s is None:
            state.held_at_s = state.clip_position(self.clock.now())[0]
        elif op == "unmute" and state.op == "clip":
            state.args.update(muted=args.get("muted", False), pan=args.get("pan"), sound=_unmuted_sound(state.args))

    async def _command(
        self, page: _Page, command_id: int, op: str, args: dict[str, Any], restored: bool = False
    ) -> None:
        public = {k: v for k, v in args.items() if not k.startswith("_")}
        message = {"type": "cmd", "id": command_id, "op": op, "args": public, "restored": restored}
        message["sent_at"] = self.clock.now()
        with contextlib.suppress(ConnectionError, RuntimeError):  # the page is going away; its handler reports it
            await page.ws.send_str(json.dumps(message))

    async def _send_preload(self, screen: str, media: list[str]) -> None:
        page = self._pages.get(screen)
        media = [m for m in media if m in self._media]
        if page is None or not media:
            return
        with contextlib.suppress(ConnectionError, RuntimeError):
            await page.ws.send_str(json.dumps({"type": "preload", "media": media, "keep": self._keep()}))

    def _still_of(self, clip: str) -> str | None:
        for still, part_clip in self.media.parts:
            if part_clip == clip:
                return still
        return None

    def _following(self, media: str) -> list[str]:
        """What to preload once `media` is shown: its part's clip, then the next part's still and clip,
        and the theme clip (kept; a page that has it only reports it again)."""
        parts = self.media.parts
        for i, (still, clip) in enumerate(parts):
            if media in (still, clip):
                upcoming = [clip, *(parts[i + 1] if i + 1 < len(parts) else ()), self.media.theme_clip]
                return [m for m in upcoming if m != media]
        return []

    def _keep(self) -> list[str]:
        return [self.media.theme_clip]

    def _first_media(self, screen: str) -> list[str]:
        """What a page loads when it connects: what it should show now and the first part's still
        and clip. Not the theme: loading it at the same time slowed the first still (p50 36 → 20 ms
        without it, `make bench`); it follows the first command's preloads."""
        still, clip = self.media.parts[0]
        current = self.state[screen].args.get("media")
        first = [str(current)] if current else []
        return [*first, still, clip]

    def _restore_command(self, screen: str) -> tuple[str, dict[str, Any]] | None:
        state = self.state[screen]
        if state.op == "clip":
            position, held = state.clip_position(self.clock.now())
            return "clip", {**state.args, "from_s": position, "hold": held}
        return state.op, dict(state.args)

    # --- HTTP and WebSocket handlers --------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.StreamResponse:
        from aiohttp import web

        links = "".join(f'<li><a href="{self.guard.link(f"/screen/{s}")}">{s} screen</a></li>' for s in SCREEN_NAMES)
        return web.Response(
            text=f"<!doctype html><title>nao-session screens</title><ul>{links}</ul>", content_type="text/html"
        )

    async def _page(self, request: web.Request) -> web.StreamResponse:
        from aiohttp import web

        if request.match_info["screen"] not in SCREEN_NAMES:
            raise web.HTTPNotFound(text="screens are /screen/left and /screen/right")
        return web.FileResponse(_page_file("index.html"), headers={"Cache-Control": "no-store"})

    async def _static(self, request: web.Request) -> web.StreamResponse:
        from aiohttp import web

        name = request.match_info["name"]
        if name not in ("page.js", "page.css"):
            raise web.HTTPNotFound()
        return web.FileResponse(_page_file(name), headers={"Cache-Control": "no-store"})

    async def _media_file(self, request: web.Request) -> web.StreamResponse:
        from aiohttp import web

        path = self._media.get(request.match_info["path"])
        if path is None or not path.is_file():
            raise web.HTTPNotFound(text="not a media file of this story")
        return web.FileResponse(path)

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        from aiohttp import WSMsgType, web

        screen = request.match_info["screen"]
        if screen not in SCREEN_NAMES:
            raise web.HTTPNotFound()
        standby = request.query.get("standby") == "1"
        if standby and screen in self._pages:
            raise web.HTTPConflict(text="this screen has a page; a replaced page waits until it is free")
        ws = web.WebSocketResponse(heartbeat=HEARTBEAT_S, compress=False, max_msg_size=1 << 16)
        await ws.prepare(request)
        page_id = request.query.get("page", "")[:32]
        page = _Page(ws, page_id, _int_or_zero(request.query.get("conn", "")), standby=standby, remote=_peer(request))
        beat = asyncio.ensure_future(_beat(page))
        try:
            if await self._attach(screen, page):
                async for msg in ws:
                    if msg.type == WSMsgType.TEXT:
                        self._on_message(screen, page, msg.data)
        except (ConnectionError, RuntimeError):
            pass  # the page went away while being greeted
        finally:
            beat.cancel()
            self._detach(screen, page)
        return ws

    async def _attach(self, screen: str, page: _Page) -> bool:
        async with self._locks[screen]:
            old = self._pages.get(screen)
            if old is not None and page.older_than(old):
                await page.ws.close(code=CLOSE_STALE, message=b"a newer connection of this page is attached")
                return False
            if old is not None and page.standby:  # taken again while this standby page was connecting
                await page.ws.close(code=CLOSE_REPLACED, message=b"this screen has a page")
                return False
            self._pages[screen] = page
            await self._greet(screen, page)
        if old is not None:
            own = old.page_id == page.page_id and bool(page.page_id)
            if not own:
                self._events.put_nowait(
                    {
                        "screen": screen,
                        "kind": "replaced",
                        "reason": f"a new page{f' from {page.remote}' if page.remote else ''} took the {screen} "
                        "screen; the page it replaced waits to take it back",
                    }
                )
            with contextlib.suppress(Exception):
                await old.ws.close(
                    code=CLOSE_STALE if own else CLOSE_REPLACED,
                    message=b"superseded" if own else b"replaced by a newer page",
                )
        else:
            self._connected[screen].set()
            self._events.put_nowait({"screen": screen, "kind": "connected"})
        return True

    def _detach(self, screen: str, page: _Page) -> None:
        for future in page.echo_waiters.values():
            future.cancel()
        if page.budget.dropped:
            self._events.put_nowait(
                {"screen": screen, "kind": "page_flood", "reason": f"{page.budget.dropped} messages over the budget"}
            )
        if self._pages.get(screen) is not page:
            return
        del self._pages[screen]
        if self._connected[screen].is_set():
            self._connected[screen].clear()
            self._events.put_nowait({"screen": screen, "kind": "disconnected"})

    async def _greet(self, screen: str, page: _Page) -> None:
        hello = {
            "type": "hello",
            "instance": self._instance,
            "screen": screen,
            "brightness": self.brightness,
            "jatt_sound": self.jatt_sound,
            "max_videos": MAX_PAGE_VIDEOS,
            "server_ms": self.clock.now() * 1000.0,
            "preload": [m for m in self._first_media(screen) if m in self._media],
            "keep": self._keep(),
        }
        await page.ws.send_str(json.dumps(hello))
        restore = self._restore_command(screen)
        if restore is not None and self.state[screen].command_id:
            op, args = restore
            await self._command(page, self.state[screen].command_id, op, args, restored=True)

    def _on_message(self, screen: str, page: _Page, text: str) -> None:
        """One frame from a page: valid, within its budget, then acted on; anything else dropped, never fatal.

        The answer to an echo the runtime asked for (one per request, the waiter is taken by the
        first) is not charged to the page's budget: a round-trip measurement may ask hundreds."""
        try:
            message = parse_page_message(text)
        except InvalidPageMessage as exc:
            message = None
            problem = str(exc)
        asked_for = isinstance(message, Echo) and message.n in page.echo_waiters
        if not asked_for and not page.budget.allow():
            if page.budget.dropped == 1:  # logged once per connection; the count when it goes
                self._events.put_nowait(
                    {"screen": screen, "kind": "page_flood", "reason": "the page sends more than its budget: dropping"}
                )
            return
        if message is None:
            page.refused += 1
            if page.refused == 1:
                self._events.put_nowait({"screen": screen, "kind": "page_refused", "reason": printable(problem)})
            return
        self._dispatch(screen, page, message)

    def _dispatch(self, screen: str, page: _Page, message: Ping | Echo | Report | Log | Loaded) -> None:
        if isinstance(message, Ping):
            reply = {"type": "pong", "page_ms": message.page_ms, "server_ms": self.clock.now() * 1000.0}
            task = asyncio.ensure_future(_send_quietly(page, reply))
            self._replies.add(task)
            task.add_done_callback(self._replies.discard)
        elif isinstance(message, Echo):
            future = page.echo_waiters.get(message.n)
            if future is not None and not future.done():
                future.set_result(self.clock.now())
        elif isinstance(message, Report):
            self._on_report(screen, page, message)
        elif isinstance(message, Loaded):
            if message.media in self._media:
                page.loaded.add(message.media)
                changed, self._media_loaded = self._media_loaded, asyncio.Event()
                changed.set()
                self._events.put_nowait({"screen": screen, "kind": "media_loaded", "media": message.media})
        elif message.media is None or message.media in self._media:
            event = {"screen": screen, "kind": f"page_{message.level}", "reason": printable(message.text)}
            self._events.put_nowait({**event, **({"media": message.media} if message.media else {})})

    def _on_report(self, screen: str, page: _Page, report: Report) -> None:
        """A valid report, if it is about a command this screen was sent and media of the story."""
        problem = (
            f"command_id: {report.command_id} was never sent to the {screen} screen"
            if report.command_id not in self._issued[screen]
            else f"media: not a media file of this story: {report.media[:80]!r}"
            if report.media is not None and report.media not in self._media
            else None
        )
        if problem is not None:
            page.refused += 1
            if page.refused == 1:
                self._events.put_nowait({"screen": screen, "kind": "page_refused", "reason": printable(problem)})
            return
        event: dict[str, Any] = {"screen": screen, **report_fields(report)}
        self._track_report(screen, event)
        self._events.put_nowait(event)

    def _track_report(self, screen: str, event: dict[str, Any]) -> None:
        state = self.state[screen]
        if state.op != "clip" or event["command_id"] != state.command_id:
            return
        position: Any = event.get("position_s")
        if event["kind"] == "clip_started" and not event.get("restored"):
            state.started_at = event["presented_at"] - float(state.args.get("from_s", 0.0))
        elif event["kind"] in ("clip_stopped", "clip_ended") and _finite(position):
            state.held_at_s = float(position)


async def _no_content(request: web.Request) -> web.StreamResponse:
    from aiohttp import web

    return web.Response(status=204)


async def _send_quietly(page: _Page, message: dict[str, Any]) -> None:
    with contextlib.suppress(Exception):
        await page.ws.send_str(json.dumps(message))


def _int_or_zero(text: str) -> int:
    return int(text) if text.isdigit() and len(text) < 10 else 0


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _peer(request: web.Request) -> str:
    peer = request.transport.get_extra_info("peername") if request.transport else None
    return f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) and len(peer) >= 2 else ""


def _other(screen: str) -> str:
    return "right" if screen == "left" else "left"


def _unmuted_sound(args: dict[str, Any]) -> str:
    sound = str(args.get("sound", "stereo"))
    return "stereo" if sound == "none" else sound


def _page_file(name: str) -> Path:
    return Path(str(resources.files("runtime.screens").joinpath("page", name)))


class EventCollector:
    """Follows a backend's events and lets a caller await the one it expects (checks, tests, benchmarks)."""

    def __init__(self, backend: BrowserScreens) -> None:
        self.backend = backend
        self.events: list[dict[str, Any]] = []
        self._changed = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    def start(self) -> EventCollector:
        self._task = asyncio.ensure_future(self._follow())
        return self

    async def _follow(self) -> None:
        async for event in self.backend.events():
            self.events.append(event)
            self._changed.set()

    def mark(self) -> int:
        """A position in the events seen so far, for `wait_for(since=...)`."""
        return len(self.events)

    async def wait_for(self, timeout: float = 10.0, since: int = 0, **match: Any) -> dict[str, Any]:
        """The first event from position `since` (already seen or to come) whose fields equal `match`."""

        async def find() -> dict[str, Any]:
            checked = since
            while True:
                for event in self.events[checked:]:
                    if all(event.get(k) == v for k, v in match.items()):
                        return event
                checked = max(checked, len(self.events))
                self._changed.clear()
                await self._changed.wait()

        async with asyncio.timeout(timeout):
            return await find()

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
