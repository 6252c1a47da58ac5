"""The screens backends by `--screens` value: `parse_screens` reads the option into a
`ScreensSpec`, `make_screen_backend` builds the backend it names (the session calls it).

  fake                       screens kept in the session's memory (tests, simulations)
  browser[:[HOST:]PORT]      two full-screen browser pages served by the session (default port 8765)
"""

from __future__ import annotations

from runtime.core.clock import SessionClock
from runtime.core.errors import UserError
from runtime.screens.port import ScreenBackend
from runtime.screens.spec import DEFAULT_HOST, DEFAULT_PORT, FAKE_SCREENS, ScreenSetup, ScreensSpec


def parse_screens(text: str) -> ScreensSpec:
    """The `--screens` value → a `ScreensSpec`; a malformed one is the user's mistake (exit 2)."""
    spec = text.strip()
    if spec == "fake":
        return FAKE_SCREENS
    if spec != "browser" and not spec.startswith("browser:"):
        raise UserError(f"unknown screens {text!r}: expected fake or browser[:[HOST:]PORT]", where="--screens")
    host, port = parse_screens_address(spec)
    return ScreensSpec("browser", spec, host=host, port=port)


def parse_screens_address(
    spec: str, *, prefix: str = "browser", where: str = "--screens", port: int = DEFAULT_PORT
) -> tuple[str, int]:
    """`browser`, `browser:PORT` or `browser:HOST:PORT` → (host, port); also the web panels'
    `web[:[HOST:]PORT]` (`prefix` "web", `where` "--wizard")."""
    rest = spec.removeprefix(prefix)
    if rest and not rest.startswith(":"):
        raise UserError(f"unknown value {spec!r}: expected {prefix}, {prefix}:PORT or {prefix}:HOST:PORT", where=where)
    host, _, port_text = rest[1:].rpartition(":") if rest else ("", "", str(port))
    host = host.strip("[]") or DEFAULT_HOST
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise UserError(f"bad port {port_text!r} in {spec!r}: expected a number 0-65535", where=where)
    return host, int(port_text)


def make_screen_backend(spec: ScreensSpec, clock: SessionClock, setup: ScreenSetup | None) -> ScreenBackend:
    """The backend `spec` names. A scenario without screens (`setup` None) can only have fake ones."""
    if spec.kind == "fake":
        from runtime.screens.port import FakeScreens

        return FakeScreens(clock)
    if setup is None:
        raise UserError("this scenario kind uses no screens: leave --screens out (or give fake)", where="--screens")
    from runtime.screens.browser import BrowserScreens

    return BrowserScreens(
        clock=clock,
        host=spec.host,
        port=spec.port,
        media=setup.media,
        brightness=setup.brightness,
        jatt_sound=setup.jatt_sound,
    )
