"""Who may use the pages the session serves: one guard for every route of the session's web server.

The screens pages are served now; the wizard's and the coder's panels will be served by the
same aiohttp server. Every route of an app built with `PageGuard.middleware()` is guarded, so
a new page is protected by being added to that app (and links to it with `guard.link(path)`):

* **Host** must name this server: the bound address, a loopback name when bound to loopback,
  the machine's own names (and any IP literal) when bound to all interfaces, or a name the
  operator allows (`NAO_SCREENS_HOSTS=name1,name2`). This stops DNS rebinding: a page at
  `evil.example:PORT` whose name re-resolves to this machine sends `Host: evil.example:PORT`.
* **Origin**, when a browser sends one, must be this very server (`Origin: null` is refused),
  so another site's page cannot open a WebSocket or read a response through a visitor's browser.
* **The token** (random per session, or `NAO_SCREENS_TOKEN`) must be in the query (`?token=`),
  on loopback too: another local user or process cannot drive or read the screens without the
  URL printed on the operator's terminal. Compared in constant time. Only the listed public
  paths (the page's script and style, which hold no secret) are served without it.

Refusals are plain 403/421 responses with a one-line reason; they never name the token.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import socket
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

from runtime.core.errors import UserError
from runtime.core.security import host_is_loopback

if TYPE_CHECKING:
    from aiohttp import web
    from aiohttp.typedefs import Handler, Middleware

TOKEN_ENV = "NAO_SCREENS_TOKEN"
HOSTS_ENV = "NAO_SCREENS_HOSTS"
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})


class PageGuard:
    """The token, Host and Origin checks of the session's web server (see the module docstring)."""

    def __init__(self, bound_host: str, *, token: str | None = None, allowed_names: Iterable[str] = ()) -> None:
        self.bound_host = bound_host
        self.port = 0  # set once the server is bound (`bound()`)
        self.token = token or os.environ.get(TOKEN_ENV) or secrets.token_urlsafe(18)
        from_env = [n for n in os.environ.get(HOSTS_ENV, "").split(",") if n.strip()]
        self._names = {_plain(n) for n in (*allowed_names, *from_env)} | self._own_names()
        # Told of every refusal (the path, never the query, and the reason): the session logs them.
        self.on_refused: Callable[[str, str], None] | None = None

    def bound(self, port: int) -> None:
        self.port = port

    def _own_names(self) -> set[str]:
        host = _plain(self.bound_host)
        if host_is_loopback(host):
            return set(LOOPBACK_NAMES) | {host}
        if host in WILDCARD_HOSTS:
            names = {socket.gethostname(), socket.getfqdn()}
            return {_plain(n) for n in names if n} | set(LOOPBACK_NAMES)
        return {host}

    # --- the three checks ---------------------------------------------------------------------
    def host_ok(self, host_header: str | None) -> bool:
        """Does the Host header name this server (name allowed, port ours)?"""
        if not host_header:
            return False
        try:
            parts = urlsplit(f"//{host_header}")
            name, port = parts.hostname, parts.port or 80
        except ValueError:
            return False
        if name is None or port != self.port:
            return False
        if name in self._names:
            return True
        return _plain(self.bound_host) in WILDCARD_HOSTS and _is_ip(name)

    @staticmethod
    def origin_ok(origin: str | None, host_header: str | None) -> bool:
        """No Origin (not a browser) or exactly this server's; `null` (sandboxed, file:) is refused."""
        if origin is None:
            return True
        try:
            parts = urlsplit(origin)
            return parts.scheme in ("http", "https") and parts.netloc.lower() == (host_header or "").lower()
        except ValueError:
            return False

    def token_ok(self, given: str | None) -> bool:
        return secrets.compare_digest((given or "").encode(), self.token.encode())

    def refusal(self, request: web.Request, *, public: bool = False) -> str | None:
        """Why `request` is refused, or None. `public` paths skip only the token."""
        host = request.headers.get("Host")
        if not self.host_ok(host):
            return "this server answers only to its own address (Host refused)"
        if not self.origin_ok(request.headers.get("Origin"), host):
            return "cross-origin request refused"
        if not public and not self.token_ok(request.query.get("token")):
            return "this page needs the session's ?token= (open the URL printed on the session's terminal)"
        return None

    def link(self, path: str) -> str:
        """`path` with the token, for links the operator opens."""
        return f"{path}{'&' if '?' in path else '?'}token={self.token}"

    def middleware(self, public: tuple[str, ...] = ()) -> Middleware:
        """An aiohttp middleware applying `refusal` to every route; `public` are path prefixes
        served without the token (never the WebSocket or data)."""
        from aiohttp import web

        @web.middleware
        async def guard(request: web.Request, handler: Handler) -> web.StreamResponse:
            reason = self.refusal(request, public=request.path.startswith(public) if public else False)
            if reason is not None:
                if self.on_refused is not None:
                    self.on_refused(request.path, reason)
                raise web.HTTPForbidden(text=reason)
            return await handler(request)

        return guard


def _plain(host: str) -> str:
    return host.strip().strip("[]").lower().rstrip(".")


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def listening_socket(host: str, port: int, *, serving: str, where: str) -> socket.socket:
    """A non-blocking TCP socket listening on host:port for one of our page servers; a port that
    cannot be had is the user's error (`serving` says what was to be served, `where` the option)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise UserError(f"cannot serve {serving} on {host}:{port}: {exc.strerror or exc}", where=where) from None
    sock.listen(16)
    sock.setblocking(False)
    return sock
