"""`--robot`, parsed once (`runtime.robots.factory.parse_robot`) into the `RobotSpec` the
session's options carry.

  fake                       the fake robot in the session's own process (works in virtual time)
  fake+tcp://HOST:PORT       the fake robot as its own process, over ZeroMQ (also fake+ipc://PATH)
  naoqi://HOST[:PORT]        a NAO through libqi (default port 9559)
"""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import urlsplit

from runtime.core.errors import UserError

NAOQI_PORT = 9559


@dataclass(frozen=True)
class RobotSpec:
    kind: str  # fake | zmq | naoqi: the backend `runtime.robots.factory` builds
    text: str  # as the operator wrote it (logged in the metadata)
    address: str = ""  # zmq: the ZeroMQ endpoint; naoqi: naoqi://HOST:PORT
    host: str = ""
    port: int = 0

    @property
    def in_process(self) -> bool:
        return self.kind == "fake"

    @property
    def feeds_perception_scripts(self) -> bool:
        """Perception scripts inject events into the fake robot, in the process or over ZeroMQ."""
        return self.kind in ("fake", "zmq")


FAKE_ROBOT = RobotSpec("fake", "fake")


def parse_naoqi_url(url: str) -> tuple[str, int]:
    """`naoqi://HOST[:PORT]` → (host, port); a bad address is the user's mistake."""
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = -1
    if (
        parts.scheme != "naoqi"
        or not parts.hostname
        or port == -1
        or parts.path not in ("", "/")
        or parts.query
        or parts.username
    ):
        raise UserError(
            f"bad robot address {url!r}: expected naoqi://HOST[:PORT] (default port {NAOQI_PORT})", where="--robot"
        )
    return parts.hostname, port or NAOQI_PORT
