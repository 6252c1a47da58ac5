"""The ADOS-Sim page (fig. 4.9), served by aiohttp: `nao-session ados-sim --serve [PORT]`.

One page (`page/index.html`, its script and style) and one JSON endpoint, ``POST /simulate``
with ``{"age": …, "severity": …, "speech": "none"|"some"}``, answered with the simulation as
`Simulation.as_json` gives it, or ``400 {"error": …, "field": …}`` for a wrong input (the page
shows the message). ``GET /health`` answers ``ok`` (the bare round trip the benchmark compares
with).

Safe by construction:

* it binds loopback unless told otherwise, and a non-loopback address needs ``allow_network``
  (the CLI's ``--allow-network``): the page has no login;
* on loopback, every request's ``Host`` must name the loopback address and port it was sent to
  (a web page elsewhere cannot reach it by pointing its own host name at 127.0.0.1, i.e. DNS
  rebinding);
* ``POST /simulate`` needs a JSON body and, when the browser sends an ``Origin``, this server's
  own: another site's page cannot make the browser post to it (its cross-origin JSON request
  needs a CORS preflight, which is never granted);
* bodies are capped at 4 KiB; answers carry a strict Content-Security-Policy (no inline script,
  nothing from elsewhere), ``nosniff``, no framing, no referrer;
* only the three page files are served, by fixed name.
"""

from __future__ import annotations

import json
import math
import socket
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np
from aiohttp import web

from runtime.adossim.simulator import Simulator
from runtime.core.errors import UserError
from runtime.core.security import host_is_loopback

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8770
MAX_BODY = 4096
PAGE_FILES = {
    "/": ("index.html", "text/html"),
    "/ados_sim.js": ("ados_sim.js", "text/javascript"),
    "/ados_sim.css": ("ados_sim.css", "text/css"),
}
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
    "img-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def _page_file(name: str) -> bytes:
    return Path(str(files("runtime.adossim") / "page" / name)).read_bytes()


def check_bind(host: str, allow_network: bool) -> None:
    """Refuse a non-loopback address unless the user asked for it explicitly."""
    if not host_is_loopback(host) and not allow_network:
        raise UserError(
            f"{host} is reachable from the network and the page has no login: "
            "serve on loopback (the default) or add --allow-network",
            where="--host",
        )


@dataclass
class _Origins:
    """The Host values a request may carry, and the origins a POST may come from."""

    hosts: frozenset[str] | None  # None: any (network mode, the user allowed it)

    def host_ok(self, host: str | None) -> bool:
        return self.hosts is None or (host or "").lower() in self.hosts

    def origin_ok(self, origin: str | None, host: str | None) -> bool:
        if origin is None:  # not a browser (curl, the benchmark): Host was checked already
            return True
        return host is not None and origin.lower() == f"http://{host.lower()}"  # the page's own origin


def _answer_error(status: int, problem: str, field: str | None = None) -> web.Response:
    return web.json_response({"error": problem, "field": field}, status=status)


def parse_descriptors(data: Any) -> tuple[float, int, str]:
    """The page's fields (strings or numbers) → (age, severity, language); UserError names the field."""
    if not isinstance(data, dict):
        raise UserError('expected {"age": …, "severity": …, "speech": "none"|"some"}')
    age_text = str(data.get("age", "")).strip()
    try:
        age = float(age_text)
    except ValueError:
        raise UserError(f"age must be a number of years (2–14), not {age_text!r}", where="age") from None
    if not math.isfinite(age):
        raise UserError(f"age must be a number of years (2–14), not {age_text!r}", where="age")
    severity_text = str(data.get("severity", "")).strip()
    try:
        severity = int(severity_text)
    except ValueError:
        raise UserError(f"severity must be a whole number 1–10, not {severity_text!r}", where="severity") from None
    speech = str(data.get("speech", "")).strip()
    return age, severity, speech


class AdosSimServer:
    """The page's server: `start()`, `url`, `close()`; one seeded random stream for all runs."""

    def __init__(
        self,
        simulator: Simulator,
        *,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        seed: int | None = None,
        allow_network: bool = False,
    ) -> None:
        check_bind(host, allow_network)
        self.simulator = simulator
        self.host = host
        self.port = port
        self.rng = np.random.default_rng(seed)
        self._origins = _Origins(None)
        self._runner: web.AppRunner | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        if self.host in ("0.0.0.0", "::"):
            host = socket.gethostname()
        return f"http://{host}:{self.port}/"

    def _app(self) -> web.Application:
        app = web.Application(client_max_size=MAX_BODY, middlewares=[self._guard])
        app.router.add_get("/health", self._health)
        app.router.add_post("/simulate", self._simulate)
        for route in PAGE_FILES:
            app.router.add_get(route, self._file)
        return app

    async def start(self) -> None:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise UserError(
                f"cannot serve the ADOS-Sim page on {self.host}:{self.port}: {exc.strerror or exc}", where="--serve"
            ) from None
        self.port = sock.getsockname()[1]
        if host_is_loopback(self.host):
            self._origins = _Origins(frozenset(f"{name}:{self.port}" for name in LOOPBACK_NAMES))
        self._runner = web.AppRunner(self._app(), access_log=None)
        await self._runner.setup()
        await web.SockSite(self._runner, sock).start()

    async def close(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    # --- handlers ---------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        host = request.headers.get("Host")
        if not self._origins.host_ok(host):
            response: web.StreamResponse = _answer_error(403, f"this page is served for 127.0.0.1:{self.port} only")
        elif request.method == "POST" and not self._origins.origin_ok(request.headers.get("Origin"), host):
            response = _answer_error(403, "requests from other sites are refused")
        else:
            try:
                response = await handler(request)
            except web.HTTPException as exc:
                response = _answer_error(exc.status, exc.reason)
        response.headers.update(SECURITY_HEADERS)
        return response

    async def _health(self, request: web.Request) -> web.Response:
        return web.Response(text="ok")

    async def _file(self, request: web.Request) -> web.Response:
        name, content_type = PAGE_FILES[request.path]
        return web.Response(body=_page_file(name), content_type=content_type, charset="utf-8")

    async def _simulate(self, request: web.Request) -> web.Response:
        if request.content_type != "application/json":
            return _answer_error(415, "send the descriptors as JSON (Content-Type: application/json)")
        try:
            data = json.loads(await request.text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            return _answer_error(400, "the request body is not JSON")
        try:
            age, severity, speech = parse_descriptors(data)
            simulation = self.simulator.simulate(age, severity, speech, self.rng)
        except UserError as exc:
            field = exc.where if exc.where in ("age", "severity", "speech") else None
            return _answer_error(400, exc.problem if field else exc.format(), field)
        return web.json_response(simulation.as_json())
