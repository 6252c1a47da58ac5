"""The wizard's and the coder's web panels (`--wizard web`, `--coder web`): touch pages for a tablet.

Served by the session's aiohttp server: the browser screens' server when those are on (the routes
are mounted on it), else a server of the panels' own (loopback by default). Every route is behind
the screens' `PageGuard` (runtime/screens/guard.py): the Host and Origin checks and the per-session
token in the URL, on loopback too; a refusal is logged on `/session` (the path and the reason,
never the token).

  /wizard, /ws/wizard     the wizard's page: the keyboard console's status and one large button
                          per input of the runner's keymap (named as the console's legend names
                          them: Success, Pause, … Imitation 1/2/3, Mark, Confirm)
  /coder, /ws/coder       the independent coder's page: the status without the plan, Success and,
                          during an imitation prompt, Imitation 1/2/3 (runtime/session/coder.py)

Protocol (JSON text frames):

  session → page  {"type": "hello", "role": "control" | "read-only" | "coder", "title", "buttons": [...]}
                  {"type": "status", ...}    the status, on every change and every STATUS_S
                  {"type": "role", "role"}   this page's role changed
                  {"type": "end"}            the session ended
  page → session  {"type": "press", "action", "value"}      a wizard input (the controlling page only)
                  {"type": "tap", "action", "value"}        a coder's tap
                  {"type": "echo", "n"}                     answered at once: a bare round trip (benchmarks)

One controlling wizard page at a time: a second one is read-only and says so. A wizard page that
is lost (tab closed, Wi-Fi gone: the WebSocket heartbeat notices within ~1.5 s) for more than
`LOST_AFTER_S` pauses the session as a lost robot link does; the page reconnects by itself and
gets control back, and the session resumes only on the wizard's Resume.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
import socket
import sys
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.core.bus import EventBus
from runtime.core.events import SESSION, WIZARD, Event
from runtime.screens.guard import PageGuard, listening_socket
from runtime.screens.messages import RateLimit, printable
from runtime.session.coder import CoderAction, CoderLog
from runtime.session.console import SessionStatus
from runtime.session.contracts import PanelSpec, Runner
from runtime.session.wizard_control import Key, input_record

if TYPE_CHECKING:
    from aiohttp import web

LOST_AFTER_S = 2.0  # a controlling page gone this long pauses the session
HEARTBEAT_S = 1.0  # WebSocket ping interval: a silent page is dropped after ~1.5x this
STATUS_S = 0.25  # the status is sent at least this often (the timeout countdown)
MAX_FRAME = 4096
LOST_REASON = "wizard page lost"


class _PanelPage:
    def __init__(self, ws: web.WebSocketResponse, page_id: str, role: str, remote: str) -> None:
        self.ws = ws
        self.page_id = page_id
        self.role = role
        self.remote = remote
        self.budget = RateLimit()

    async def send(self, message: dict[str, Any]) -> None:
        with contextlib.suppress(ConnectionError, RuntimeError):
            await self.ws.send_str(json.dumps(message))


class WebPanels:
    """The panels of one session: a bus subscriber (the status), the routes and the pages."""

    def __init__(self, spec: PanelSpec, bus: EventBus, status: SessionStatus, title: str, grace_s: float) -> None:
        self.spec = spec
        self.bus = bus
        self.status = status
        self.title = title
        self.coder = CoderLog(bus, grace_s) if spec.coder else None
        self.guard: PageGuard | None = None
        self._base = ""  # http://host:port of the server the panels are on
        self._runner: Runner | None = None
        self._keymap: tuple[Key, ...] = ()
        self._ready = asyncio.Event()
        self._control_taken = asyncio.Event()
        self._pages: list[_PanelPage] = []
        self._controller: _PanelPage | None = None
        self._lost: asyncio.TimerHandle | None = None
        self._push_due = False
        self._ended = False
        self._own: web.AppRunner | None = None
        self._ticker: asyncio.Task[None] | None = None
        self._sends: set[asyncio.Task[None]] = set()

    # --- where they are served -------------------------------------------------------------------
    def mount(self, app: web.Application) -> None:
        app.router.add_get("/wizard", self._page)
        app.router.add_get("/coder", self._page)
        app.router.add_get("/ws/wizard", self._websocket)
        app.router.add_get("/ws/coder", self._websocket)

    def served_by(self, guard: PageGuard, host: str, port: int) -> None:
        """The server the panels are on is up (the screens' or their own)."""
        self.guard = guard
        guard.on_refused = self._refused
        shown = host if host not in ("0.0.0.0", "::") else socket.gethostname()
        self._base = f"http://{f'[{shown}]' if ':' in shown else shown}:{port}"
        self._ticker = asyncio.ensure_future(self._tick())

    async def start_own_server(self) -> None:
        """No browser screens: the panels' own server at the spec's address, with its own guard."""
        from aiohttp import web

        guard = PageGuard(self.spec.host)
        app = web.Application(middlewares=[guard.middleware()])
        self.mount(app)
        self._own = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await self._own.setup()
        sock = listening_socket(self.spec.host, self.spec.port, serving="the web panels", where="--wizard")
        await web.SockSite(self._own, sock).start()
        port = int(sock.getsockname()[1])
        guard.bound(port)
        self.served_by(guard, self.spec.host, port)

    def url(self, panel: str) -> str:
        assert self.guard is not None, "served_by() first"
        return self._base + self.guard.link(f"/{panel}")

    def announce(self) -> None:
        for panel, on in (("wizard", self.spec.wizard), ("coder", self.spec.coder)):
            if on:
                print(f"nao-session: {panel} page: {self.url(panel)}", file=sys.stderr, flush=True)

    async def wait_for_wizard(self, remind_s: float = 5.0) -> None:
        """`--wizard web` alone: nobody can act before a wizard page controls, so the session waits
        for one (reminding the operator of the URL every `remind_s`), as it waits for its screen pages."""
        while self._controller is None:  # the token only in the URL announced at the start (as the screens do)
            where = f"{self._base}/wizard?token=… (printed at start)"
            print(f"nao-session: waiting for the wizard page: {where}", file=sys.stderr, flush=True)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remind_s):
                    await self._control_taken.wait()
            self._control_taken.clear()

    def attach(self, runner: Runner) -> None:
        """The runner exists: its keys become the wizard page's buttons, its inputs their target."""
        self._runner = runner
        self._keymap = runner.keymap
        if self.coder is not None:
            self.bus.subscribe(self.coder)
        self._ready.set()

    async def close(self) -> None:
        self._ended = True
        if self._lost is not None:
            self._lost.cancel()
        if self._ticker is not None:
            self._ticker.cancel()
        for page in list(self._pages):
            await page.send({"type": "end"})
            with contextlib.suppress(Exception):
                await page.ws.close(code=1001, message=b"session ended")
        if self._own is not None:
            await self._own.cleanup()
            self._own = None

    # --- the status ------------------------------------------------------------------------------
    def on_event(self, event: Event) -> None:
        if not self._push_due and self._pages:
            self._push_due = True
            asyncio.get_running_loop().call_soon(self._push)

    def _push(self) -> None:
        self._push_due = False
        for page in self._pages:
            self._send_soon(page, self.status_message(coder=page.role == "coder"))

    def _send_soon(self, page: _PanelPage, message: dict[str, Any]) -> None:
        task = asyncio.ensure_future(page.send(message))
        self._sends.add(task)
        task.add_done_callback(self._sends.discard)

    async def _tick(self) -> None:
        while True:
            await asyncio.sleep(STATUS_S)
            if self._pages and not self._push_due:
                self._push()

    def status_message(self, *, coder: bool = False) -> dict[str, Any]:
        """What a page shows; the coder's without the plan and the levels (they could bias the coding)."""
        s = self.status
        task = s.task
        message: dict[str, Any] = {
            "type": "status",
            "phase": s.phase,
            "task": f"{task['task']} #{task['index']}" if task else None,
            "mode": task["mode"] if task and not coder else None,
            "screen": task["screen"] if task else None,
            "trial": s.trial or None,
            "timeout_s": s.remaining_s(),
            "acting": bool(task and s.trial and s.deadline is None),
            "link": s.link,
            "screens": dict(s.screens),
            "paused": s.paused,
            "waiting": s.prompt,
            "robot_says": s.last_said,
            "messages": list(s.messages),
        }
        if coder:
            message["imitation"] = self.coder is not None and self.coder.imitation_open
        else:
            message["plan"] = list(s.plan) if task else []
        return message

    # --- HTTP and WebSocket ----------------------------------------------------------------------
    async def _page(self, request: web.Request) -> web.StreamResponse:
        from aiohttp import web

        panel = request.path.strip("/")
        if not (self.spec.wizard if panel == "wizard" else self.spec.coder):
            raise web.HTTPNotFound(text=f"this session has no {panel} page (--{panel} web)")
        html = _asset("index.html").replace("/*CSS*/", _asset("panel.css")).replace("/*JS*/", _asset("panel.js"))
        return web.Response(text=html, content_type="text/html", headers={"Cache-Control": "no-store"})

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        from aiohttp import WSMsgType, web

        panel = request.path.rsplit("/", 1)[-1]
        if not (self.spec.wizard if panel == "wizard" else self.spec.coder):
            raise web.HTTPNotFound()
        ws = web.WebSocketResponse(heartbeat=HEARTBEAT_S, compress=False, max_msg_size=MAX_FRAME)
        await ws.prepare(request)
        await self._ready.wait()
        page = _PanelPage(ws, request.query.get("page", "")[:32] or secrets.token_hex(6), "coder", _peer(request))
        if panel == "wizard":
            page.role = self._take_control(page)
        self._pages.append(page)
        try:
            await page.send(self._hello(page))
            await page.send(self.status_message(coder=page.role == "coder"))
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._on_message(page, msg.data)
        finally:
            self._pages.remove(page)
            if page is self._controller:
                self._controller_lost()
        return ws

    def _hello(self, page: _PanelPage) -> dict[str, Any]:
        buttons: list[dict[str, Any]]
        if page.role == "coder":
            buttons = [{"action": "success", "name": "Success"}]
            buttons += [{"action": "imitation", "value": v, "name": f"Imitation {v}"} for v in (1, 2, 3)]
        else:
            buttons = [
                {"action": k.action, "value": k.value, "name": k.name, "key": k.label, "help": k.help}
                for k in self._keymap
            ]
        return {"type": "hello", "role": page.role, "title": self.title, "buttons": buttons}

    # --- who controls ----------------------------------------------------------------------------
    def _take_control(self, page: _PanelPage) -> str:
        if self._controller is None or self._controller.page_id == page.page_id:  # free, or its own reload
            previous = self._controller
            self._controller = page
            self._control_taken.set()
            if self._lost is not None:
                self._lost.cancel()
                self._lost = None
            if previous is not None:
                previous.role = "replaced"
            return "control"
        return "read-only"

    def _controller_lost(self) -> None:
        self._controller = None
        if self._ended or self._lost is not None:
            return
        self._lost = asyncio.get_running_loop().call_later(LOST_AFTER_S, self._pause_for_lost_page)

    def _pause_for_lost_page(self) -> None:
        """Lost for longer than LOST_AFTER_S: pause like a lost robot link; a read-only page takes over."""
        self._lost = None
        if self._ended or self._runner is None:
            return
        self.bus.publish(
            SESSION, {"kind": "warning", "reason": f"the wizard's page was lost for more than {LOST_AFTER_S:g} s"}
        )
        self._runner.request_pause(LOST_REASON)
        waiting = next((p for p in self._pages if p.role == "read-only"), None)
        if waiting is not None:
            self._controller = waiting
            waiting.role = "control"
            self._send_soon(waiting, {"type": "role", "role": "control"})

    # --- inputs ----------------------------------------------------------------------------------
    def _on_message(self, page: _PanelPage, text: str) -> None:
        if not page.budget.allow():
            return
        try:
            message = json.loads(text)
        except ValueError:
            return
        if not isinstance(message, dict):
            return
        kind, action, value = message.get("type"), message.get("action"), message.get("value")
        if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
            return
        if kind == "echo" and isinstance(message.get("n"), int):
            self._send_soon(page, {"type": "echo", "n": message["n"]})
        elif kind == "press" and page.role != "coder":
            self._press(page, action, value)
        elif kind == "tap" and page.role == "coder" and self.coder is not None:
            if action == "success" and value is None:
                self._tap("success", None, page)
            elif action == "imitation" and value in (1, 2, 3):
                self._tap("imitation", value, page)

    def _tap(self, action: CoderAction, value: int | None, page: _PanelPage) -> None:
        assert self.coder is not None
        record = self.coder.tap(action, value, page=page.page_id)
        self._send_soon(page, {"type": "tapped", "record": record})

    def _press(self, page: _PanelPage, action: object, value: int | None) -> None:
        key = next((k for k in self._keymap if k.action == action and k.value == value), None)
        if key is None or self._runner is None:
            return  # not one of this session's inputs: nothing a page of ours sends
        if page is not self._controller:
            record = input_record(
                key.action, False, source="web", key=key.label, value=value, reason="read-only wizard page"
            )
            self.bus.publish(WIZARD, record)
            return
        self._runner.wizard_input(key.action, source="web", key=key.label, value=value)

    def _refused(self, path: str, reason: str) -> None:
        self.bus.publish(SESSION, {"kind": "warning", "reason": f"page refused: {printable(path)}: {reason}"})


def _peer(request: web.Request) -> str:
    peer = request.transport.get_extra_info("peername") if request.transport else None
    return f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) and len(peer) >= 2 else ""


def _asset(name: str) -> str:
    return Path(str(resources.files("runtime.session").joinpath("panel", name))).read_text(encoding="utf-8")
