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
newer page for the same screen replaces the older one; a page's own connection attempts that
arrive late (queued while the runtime hung) are refused in favour of its newest.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import secrets
import socket
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.core.clock import SessionClock
from runtime.core.errors import UserError
from runtime.core.security import host_is_loopback
from runtime.screens.port import SCREEN_NAMES, SCREEN_OPS
from runtime.screens.spec import DEFAULT_HOST, DEFAULT_PORT, StoryMedia

if TYPE_CHECKING:
    from aiohttp import web
    from aiohttp.typedefs import Handler, Middleware


TOKEN_ENV = "NAO_SCREENS_TOKEN"
CLOSE_REPLACED = 4001  # a newer page took this screen: the old page must not reconnect
CLOSE_STALE = 4002  # an older connection attempt of the page already attached
BEAT_S = 0.5  # the runtime's heartbeat to each page (the page's watchdog: 1.5 s)
HEARTBEAT_S = 2.0  # WebSocket ping interval; a page silent for ~1.5x this is dropped
MAX_PAGE_VIDEOS = 6  # preloaded clips a page keeps decoded (least recently used go first)
DUPLICATE_SOUND_WINDOW_S = 1.0
SCREEN_PAGE_OPS = (*SCREEN_OPS, "pattern")
REPORT_KINDS = (
    "image_shown",
    "black_shown",
    "clip_started",
    "clip_ended",
    "clip_stopped",
    "clip_unmuted",
    "pattern_shown",
)
_REPORT_EXTRAS = (
    "media",
    "muted",
    "paused",
    "loop",
    "pan",
    "position_s",
    "restored",
    "sound_blocked",
    "page_ms",
    "frame_source",
    "sync_rtt_ms",
)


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

    def __init__(self, ws: web.WebSocketResponse, page_id: str = "", conn: int = 0) -> None:
        self.ws = ws
        self.page_id = page_id  # the page's random id ("" for clients that send none)
        self.conn = conn  # its connection attempt number
        self.echo_waiters: dict[int, asyncio.Future[float]] = {}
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
        announce: bool = True,
    ) -> None:
        self.clock = clock
        self.host = host
        self.port = port
        self.media = media
        self.brightness = brightness
        self.jatt_sound = jatt_sound
        self.announce = announce
        self.token = (
            None if host_is_loopback(host) else (token or os.environ.get(TOKEN_ENV) or secrets.token_urlsafe(18))
        )
        self.state: dict[str, ScreenState] = {s: ScreenState() for s in SCREEN_NAMES}
        self._media = media.files
        self._pages: dict[str, _Page] = {}
        self._locks = {s: asyncio.Lock() for s in SCREEN_NAMES}
        self._connected = {s: asyncio.Event() for s in SCREEN_NAMES}
        self._events: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self._runner: web.AppRunner | None = None
        self._echo_n = 0
        self._instance = secrets.token_hex(8)  # a page that meets a new server drops its media cache
        self._replies: set[asyncio.Task[None]] = set()  # pongs being sent (held so they are not collected)
        self._media_loaded = asyncio.Event()  # set (and replaced) whenever a page reports a medium loaded

    # --- the port ---------------------------------------------------------------------------------
    async def start(self) -> None:
        from aiohttp import web

        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/favicon.ico", _no_content)
        app.router.add_get("/screen/{screen}", self._page)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws/{screen}", self._websocket)
        app.router.add_get("/media/{path:.+}", self._media_file)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await self._runner.setup()
        sock = self._bind()
        await web.SockSite(self._runner, sock).start()
        self.port = int(sock.getsockname()[1])
        if self.announce:
            for screen in SCREEN_NAMES:
                print(f"nao-session: {screen} screen page: {self.url(screen)}", file=sys.stderr, flush=True)

    def _bind(self) -> socket.socket:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise UserError(
                f"cannot serve the screen pages on {self.host}:{self.port}: {exc.strerror or exc}", where="--screens"
            ) from None
        sock.listen(16)
        sock.setblocking(False)
        return sock

    def url(self, screen: str) -> str:
        host = self.host if self.host not in ("0.0.0.0", "::") else socket.gethostname()
        host = f"[{host}]" if ":" in host else host
        query = f"?token={self.token}" if self.token else ""
        return f"http://{host}:{self.port}/screen/{screen}{query}"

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
    @property
    def _guard(self) -> Middleware:
        from aiohttp import web

        @web.middleware
        async def guard(request: web.Request, handler: Handler) -> web.StreamResponse:
            needs_token = request.path.startswith(("/ws/", "/media/"))
            if (
                needs_token
                and self.token
                and not secrets.compare_digest(request.query.get("token", "").encode(), self.token.encode())
            ):
                raise web.HTTPForbidden(text="a screen page needs the session's ?token=")
            return await handler(request)

        return guard

    async def _index(self, request: web.Request) -> web.StreamResponse:
        from aiohttp import web

        links = "".join(f'<li><a href="{self.url(s)}">{s} screen</a></li>' for s in SCREEN_NAMES)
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
        if not _same_origin(request):
            raise web.HTTPForbidden(text="cross-origin screen connection refused")
        ws = web.WebSocketResponse(heartbeat=HEARTBEAT_S, compress=False, max_msg_size=1 << 16)
        await ws.prepare(request)
        page = _Page(ws, request.query.get("page", "")[:32], _int_or_zero(request.query.get("conn", "")))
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
            self._pages[screen] = page
            await self._greet(screen, page)
        if old is not None:
            own = old.page_id == page.page_id and bool(page.page_id)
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
        try:
            message = json.loads(text)
            if isinstance(message, dict):
                self._dispatch(screen, page, message)
        except (ValueError, TypeError, KeyError):
            return  # a garbled message from a page is dropped, never fatal

    def _dispatch(self, screen: str, page: _Page, message: dict[str, Any]) -> None:
        kind = message.get("type")
        if kind == "ping":
            reply = {"type": "pong", "page_ms": message.get("page_ms"), "server_ms": self.clock.now() * 1000.0}
            task = asyncio.ensure_future(_send_quietly(page, reply))
            self._replies.add(task)
            task.add_done_callback(self._replies.discard)
        elif kind == "echo":
            future = page.echo_waiters.get(int(message.get("n", -1)))
            if future is not None and not future.done():
                future.set_result(self.clock.now())
        elif kind == "report":
            self._on_report(screen, message)
        elif kind == "loaded":
            media = message.get("media")
            if isinstance(media, str) and media in self._media:
                page.loaded.add(media)
                changed, self._media_loaded = self._media_loaded, asyncio.Event()
                changed.set()
                self._events.put_nowait({"screen": screen, "kind": "media_loaded", "media": media})
        elif kind == "log":
            self._events.put_nowait(
                {
                    "screen": screen,
                    "kind": "page_" + str(message.get("level", "info"))[:16],
                    "reason": str(message.get("text", ""))[:500],
                    **({"media": str(message["media"])} if "media" in message else {}),
                }
            )

    def _on_report(self, screen: str, message: dict[str, Any]) -> None:
        kind = message.get("kind")
        presented_at: Any = message.get("presented_at")
        latency: Any = message.get("latency_ms")
        if kind not in REPORT_KINDS or not _finite(presented_at) or not _finite(latency):
            return
        event: dict[str, Any] = {
            "screen": screen,
            "kind": kind,
            "presented_at": float(presented_at),
            "latency_ms": float(latency),
            "command_id": int(message.get("command_id") or 0),
        }
        event.update({k: message[k] for k in _REPORT_EXTRAS if k in message})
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


def _other(screen: str) -> str:
    return "right" if screen == "left" else "left"


def _unmuted_sound(args: dict[str, Any]) -> str:
    sound = str(args.get("sound", "stereo"))
    return "stereo" if sound == "none" else sound


def _same_origin(request: web.Request) -> bool:
    """Browsers send Origin on WebSocket upgrades: refuse pages of other sites (no Origin: not a browser)."""
    origin = request.headers.get("Origin")
    if not origin:
        return True
    from yarl import URL

    parsed = URL(origin)
    return f"{parsed.host}:{parsed.port}" == f"{request.url.host}:{request.url.port}"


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
