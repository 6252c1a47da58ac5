"""The robot backends by `--robot` scheme: `parse_robot` reads the option into a `RobotSpec`,
`make_robot_backend` builds the backend it names (the session calls it). A new backend is its
own module here plus its scheme and construction in this file.

  fake                       the fake robot in the session's own process (works in virtual time)
  fake+tcp://HOST:PORT       the fake robot as its own process, over ZeroMQ (also fake+ipc://PATH)
  naoqi://HOST[:PORT]        a NAO through libqi (default port 9559)
"""

from __future__ import annotations

import ipaddress
from collections.abc import Sequence
from typing import TYPE_CHECKING

from runtime.core.errors import UserError
from runtime.robots.places import Calibration
from runtime.robots.port import RobotBackend
from runtime.robots.spec import FAKE_ROBOT, RobotSpec, parse_naoqi_url

if TYPE_CHECKING:
    from runtime.core.security import CurveKeys

EXPECTED = "expected fake, fake+tcp://HOST:PORT, fake+ipc://PATH or naoqi://HOST[:PORT]"


def parse_robot(text: str) -> RobotSpec:
    """The `--robot` value → a `RobotSpec`; a malformed one is the user's mistake (exit 2)."""
    spec = text.strip()
    if spec == "fake":
        return FAKE_ROBOT
    if spec.startswith("fake+"):
        return _zmq(spec)
    if spec.startswith("naoqi://"):
        host, port = parse_naoqi_url(spec)
        return RobotSpec("naoqi", spec, address=f"naoqi://{host}:{port}", host=host, port=port)
    raise UserError(f"unknown robot {text!r}: {EXPECTED}", where="--robot")


def _zmq(spec: str) -> RobotSpec:
    address = spec.removeprefix("fake+")
    host, port = zmq_endpoint(address, where="--robot", expected=EXPECTED, given=spec)
    return RobotSpec("zmq", spec, address=address, host=host, port=port)


def zmq_endpoint(address: str, *, where: str, expected: str, given: str = "") -> tuple[str, int]:
    """`tcp://HOST:PORT` → (host, port), `ipc://PATH` → ("", 0); anything else is the user's
    mistake, named before ZeroMQ sees it (its own message is a bare "Invalid argument"). `given`:
    the option as the user wrote it, when it is more than the address."""
    given = given or address
    if address.startswith("ipc://") and len(address) > len("ipc://"):
        return "", 0
    host, sep, port = address.removeprefix("tcp://").rpartition(":")
    host = host.strip("[]")
    if not address.startswith("tcp://") or not sep or not host:
        raise UserError(f"bad ZeroMQ address {given!r}: {expected}", where=where)
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise UserError(f"bad port {port!r} in {given!r}: expected a number 1-65535", where=where)
    if host.replace(".", "").isdigit():  # meant as an IPv4 address: it must be one
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise UserError(f"{host!r} in {given!r} is not an IPv4 address", where=where) from None
    return host, int(port)


def make_robot_backend(
    spec: RobotSpec, *, calibration: Calibration, language: str, vocabulary: Sequence[str], curve_keys: CurveKeys | None
) -> RobotBackend:
    """The backend `spec` names. `curve_keys` authenticate a ZeroMQ link (required off loopback)."""
    if spec.kind == "fake":
        from runtime.robots.fake import InProcessFakeRobot

        return InProcessFakeRobot()
    if spec.kind == "zmq":
        from runtime.core.security import require_curve_off_loopback
        from runtime.robots.fake import ZmqFakeRobot

        require_curve_off_loopback(spec.address, curve_keys, where="--robot")
        return ZmqFakeRobot(spec.address, curve=curve_keys)
    try:
        from runtime.robots.naoqi import NaoqiRobot
    except ImportError as exc:
        raise UserError(
            f"the NAOqi backend needs the 'qi' package ({exc}); install nao-session[naoqi]", where="--robot"
        ) from None
    return NaoqiRobot(spec.host, spec.port, calibration=calibration, language=language, vocabulary=vocabulary)
