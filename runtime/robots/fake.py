"""The fake robot: a simulated NAO with realistic durations, in-process or as its own process.

`FakeRobotCore` holds the robot's state (posture, head angles, LEDs, speaking, breathing) and
runs primitives with realistic durations (speech length from the text). It is used

* in-process by `InProcessFakeRobot` (virtual-time simulations and tests), and
* behind a ZeroMQ ROUTER socket by `serve()` (`nao-session fake-robot --bind tcp://…`), driven
  by `ZmqFakeRobot` over the JSON protocol documented in docs/fake-robot-protocol.md.

The server keeps a watchdog: when the controlling runtime's heartbeat stops for
`watchdog_s`, it stops speech and motion and holds its posture by itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import secrets
import signal
import sys
import time
import weakref
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, TextIO

from runtime.core.clock import sleep as clock_sleep
from runtime.core.errors import UserError
from runtime.robots.perception import validate_perception
from runtime.robots.port import PRIMITIVES, PerceptionInput, RobotLinkError

PROTOCOL_VERSION = 1
SPEECH_CHARS_PER_S = 14.0  # NAO's TTS at normal speed speaks about 14 characters a second
SPEECH_MIN_S = 0.4
DURATIONS_S = {"look_at": 0.4, "point": 1.6, "wave": 2.2, "gesture": 1.5, "posture": 2.0}
HEARTBEAT_S = 0.25
LINK_TIMEOUT_S = 1.0
STOP_ANSWER_S = 2.0  # under the session's 3 s safe-stop bound (runtime.session.run.SAFE_STOP_TIMEOUT_S)
WATCHDOG_S = 1.0
MAX_MESSAGE_BYTES = 256 * 1024  # ZeroMQ drops a peer that sends more (the longest say is a few KB)
NOT_CONTROLLER = "not the controlling client (send hello first)"

if TYPE_CHECKING:
    import zmq.asyncio

    from runtime.core.security import CurveKeys

Sleep = Callable[[float], Awaitable[None]]


COMPLETION_MARGIN_S = 5.0  # a primitive not done this long after it should have been: the robot is stuck


def completion_deadline(op: str, args: dict[str, Any]) -> float:
    """How long to wait for a primitive to finish before treating the robot as stuck."""
    if op == "say":
        expected = speech_duration(str(args.get("text", "")), _speed(args))
    elif op == "leds":
        expected = _float(args.get("duration_s"), 1.0)
    else:
        expected = DURATIONS_S.get(op, 0.0) + _float(args.get("hold_s"), 0.0)
    return 2 * expected + COMPLETION_MARGIN_S


def _float(value: Any, default: float) -> float:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else default


def _speed(args: dict[str, Any]) -> float:
    return _float(args.get("speed"), 100.0)


def speech_duration(text: str, speed: float = 100.0) -> float:
    """Seconds NAO needs to say `text` (speed in percent, 100 = normal)."""
    return max(SPEECH_MIN_S, len(text) / SPEECH_CHARS_PER_S * 100.0 / max(speed, 10.0))


@dataclass
class RobotState:
    posture: str = "Stand"
    head_yaw_deg: float = 0.0
    head_pitch_deg: float = 0.0
    gaze_target: str = "front"
    leds: str = "off"
    speaking: str | None = None
    moving: list[str] = field(default_factory=list)
    breathing: bool = False
    stiff: bool = True
    safe_stops: int = 0
    watchdog_stops: int = 0
    commands: int = 0


# Gaze angles (degrees; yaw positive to the robot's left, pitch positive down as NAOqi's
# HeadPitch and the scenario's [calibration]) for the named places of the study's layout
# (SPEC §2, fig. 2.1), the same defaults as runtime.provider.scenario.Calibration.
DEFAULT_PLACES_DEG: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0),
    "child": (0.0, 5.0),
    "screen_left": (35.0, 0.0),
    "screen_right": (-35.0, 0.0),
    "familiar": (55.0, -10.0),
    "therapist": (-55.0, -10.0),
    "object": (0.0, 20.0),
    "snack_left": (20.0, 25.0),
    "snack_right": (-20.0, 25.0),
}


_PRIMITIVES = frozenset(PRIMITIVES)
WATCHDOG_TRIPPED = "refused: the robot was stopped by its watchdog (heartbeat lost); send a heartbeat first"
STOP_UNWIND_S = 1.0  # a stopped command that has not unwound by then is counted stopped anyway


class FakeRobotCore:
    """The simulated robot itself, independent of transport and clock."""

    def __init__(self, sleep: Sleep = clock_sleep, time_scale: float = 1.0) -> None:
        self.state = RobotState()
        self._raw_sleep = sleep
        self.time_scale = time_scale  # < 1 makes every primitive faster (quick real-clock tests)
        self._running: set[asyncio.Task[Any]] = set()
        self._interrupted: weakref.WeakSet[asyncio.Task[Any]] = weakref.WeakSet()  # cancelled by a safe stop
        self.perception: asyncio.Queue[dict[str, Any]] = asyncio.Queue()

    async def execute(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        if op not in _PRIMITIVES:
            raise ValueError(f"unknown op {op!r}")
        if op == "stop":
            await self.safe_stop()
            return {"status": "done"}
        self.state.commands += 1
        task = asyncio.current_task()
        if task is not None:
            self._running.add(task)
        try:
            return await self._run(op, args)
        except asyncio.CancelledError:
            self._settle(op)
            if task is not None and task in self._interrupted:
                self._interrupted.discard(task)
                task.uncancel()
                return {"status": "interrupted"}
            raise
        finally:
            if task is not None:
                self._running.discard(task)

    async def _run(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        state = self.state
        if op == "say":
            text = str(args.get("text", ""))
            duration = speech_duration(text, float(args.get("speed", 100.0)))
            state.speaking = text
            await self._sleep(duration)
            state.speaking = None
            return {"status": "done", "duration": duration}
        if op == "breathing":
            state.breathing = bool(args.get("enabled", False))
            return {"status": "done", "duration": 0.0}
        if op == "leds":
            pattern = str(args.get("pattern", "on"))
            duration = float(args.get("duration_s", 1.0)) if pattern == "blink" else 0.0
            state.leds = pattern
            await self._sleep(duration)
            if pattern == "blink":
                state.leds = "on"
            return {"status": "done", "duration": duration}
        if op == "look_at":
            yaw, pitch = _angles(args.get("target", "front"))
            distance = math.hypot(yaw - state.head_yaw_deg, pitch - state.head_pitch_deg)
            duration = DURATIONS_S["look_at"] * min(1.0, 0.3 + distance / 60.0)
            await self._sleep(duration)
            state.head_yaw_deg, state.head_pitch_deg = yaw, pitch
            state.gaze_target = str(args.get("target")) if isinstance(args.get("target"), str) else "angles"
            return {"status": "done", "duration": duration}
        if op == "posture":
            name = str(args.get("name", "Stand"))
            duration = 0.0 if name == state.posture else DURATIONS_S["posture"]
            await self._sleep(duration)
            state.posture = name
            return {"status": "done", "duration": duration}
        duration = float(args.get("hold_s", 0.0)) + DURATIONS_S[op]  # point, wave, gesture
        state.moving.append(op)
        try:
            await self._sleep(duration)
        finally:
            if op in state.moving:
                state.moving.remove(op)
        return {"status": "done", "duration": duration}

    def _sleep(self, seconds: float) -> Awaitable[None]:
        return self._raw_sleep(seconds * self.time_scale)

    def _settle(self, op: str) -> None:
        if op == "say":
            self.state.speaking = None
        if op in self.state.moving:
            self.state.moving.remove(op)

    async def safe_stop(self, *, watchdog: bool = False) -> None:
        """Stop speech and motion; keep standing and stiff (never remove stiffness standing).

        The stop is counted once the stopped commands have ended: whoever sees the count (a
        `state` request) finds the robot still, even on a loaded machine where a cancelled
        command needs more than one loop turn to unwind."""
        stopped = [task for task in self._running if task is not asyncio.current_task()]
        for task in stopped:
            self._interrupted.add(task)
            task.cancel()
        self.state.speaking = None
        self.state.moving.clear()
        self.state.breathing = False
        self.state.leds = "off"
        if stopped:
            await asyncio.wait(stopped, timeout=STOP_UNWIND_S)
        else:
            await asyncio.sleep(0)
        self.state.safe_stops += 1
        if watchdog:
            self.state.watchdog_stops += 1

    def inject(self, event: object) -> dict[str, Any]:
        """Add a perception event (word heard, head touched, sound located) to the robot's world.

        `event` is checked here (a ValueError names the problem): the server passes on what a client sent."""
        clean = validate_perception(event)
        self.perception.put_nowait(clean)
        return clean

    @property
    def still_and_silent(self) -> bool:
        return self.state.speaking is None and not self.state.moving and not self._running


def _angles(target: Any) -> tuple[float, float]:
    if isinstance(target, dict):
        return float(target.get("yaw", 0.0)), float(target.get("pitch", 0.0))
    return DEFAULT_PLACES_DEG.get(str(target), (0.0, 0.0))


# --- in-process backend -----------------------------------------------------------------------


class InProcessFakeRobot:
    """The fake robot in the session's own process (works in virtual time)."""

    name = "fake"

    def __init__(self) -> None:
        self.core = FakeRobotCore()

    async def connect(self) -> None:
        return None

    def execute(self, op: str, args: dict[str, Any]) -> Coroutine[Any, Any, dict[str, Any]]:
        return self.core.execute(op, args)  # the core's coroutine itself: one frame less per command

    async def safe_stop(self) -> None:
        await self.core.safe_stop()

    async def events(self) -> AsyncIterator[dict[str, Any]]:
        while True:
            yield await self.core.perception.get()

    @property
    def perception_input(self) -> PerceptionInput:
        return self

    @property
    def link_up(self) -> bool:
        return True  # in the session's own process: never lost

    async def inject_perception(self, event: dict[str, Any]) -> None:
        self.core.inject(event)

    async def close(self) -> None:
        await self.core.safe_stop()


# --- ZeroMQ server ----------------------------------------------------------------------------


class FakeRobotServer:
    """Serves a `FakeRobotCore` on a ZeroMQ ROUTER socket (see docs/fake-robot-protocol.md)."""

    def __init__(
        self,
        bind: str,
        *,
        watchdog_s: float = WATCHDOG_S,
        curve: CurveKeys | None = None,
        time_scale: float = 1.0,
        receipts: TextIO | None = None,
    ) -> None:
        import zmq
        import zmq.asyncio

        self.bind = bind
        # `--receipts FILE`: a JSON line per command as it arrives, stamped with CLOCK_MONOTONIC (one
        # clock for every process on Linux), so benchmarks time what the robot sees, not what was sent.
        self.receipts = receipts
        self.core = FakeRobotCore(time_scale=time_scale)
        self.watchdog_s = watchdog_s
        self._ctx = zmq.asyncio.Context()
        self._sock = self._ctx.socket(zmq.ROUTER)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
        self._sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)  # a 64 MB "heartbeat" must not stall the loop
        self._curve = curve
        if curve is not None:
            curve.apply_server(self._sock, self._ctx)
        try:
            self._sock.bind(bind)
        except zmq.ZMQError as exc:
            raise UserError(f"cannot bind the fake robot to {bind}: {exc}") from None
        self._clients: dict[bytes, float] = {}
        self._controller: bytes | None = None
        self._last_heartbeat = time.monotonic()
        self._armed = False
        self._left = False  # the controller said bye: its late heartbeats do not re-arm the watchdog
        # The watchdog stopped the robot and no heartbeat came since: commands sent before the
        # silence (still unread, or read but not yet started, on a starved machine) must not move
        # the robot again after its safe stop. Cleared by the controller's next heartbeat or hello.
        self._tripped = False
        self._tripped_at = 0.0  # when (this process's monotonic clock)
        # The controller's clock against ours: the largest `t - received` of its heartbeats (the one
        # that waited least). Tells a heartbeat sent before a trip, read late, from a fresh one.
        self._controller_offset: float | None = None
        self.rejected = 0
        self.boot = secrets.token_hex(4)  # changes with every start: clients notice a restarted robot
        self._tasks: set[asyncio.Task[Any]] = set()
        self._refused: set[bytes] = set()  # clients refused as a second controller (told on the terminal once)

    async def run(self) -> None:
        watchdog = asyncio.create_task(self._watchdog())
        forward = asyncio.create_task(self._forward_perception())
        try:
            while True:
                frames = await self._sock.recv_multipart()
                if len(frames) != 2:
                    self.rejected += 1
                    continue
                if self.receipts is not None:
                    self._stamp(frames[1], time.monotonic())
                await self._handle(frames[0], frames[1])
        finally:
            for task in (watchdog, forward, *self._tasks):
                task.cancel()
            await self.core.safe_stop()
            self._sock.close(0)
            if self._curve is not None:
                self._curve.close()  # the ZAP authenticator's socket would block ctx.term()
            self._ctx.term()

    async def _send(self, ident: bytes, message: dict[str, Any]) -> None:
        import zmq

        try:
            body = json.dumps(message).encode()
        except (TypeError, ValueError, RecursionError):  # an echoed field we cannot encode again
            body = json.dumps({"type": "error", "error": "the answer could not be encoded"}).encode()
        with contextlib.suppress(zmq.ZMQError):
            await self._sock.send_multipart([ident, body])

    def _stamp(self, body: bytes, received: float) -> None:
        assert self.receipts is not None
        with contextlib.suppress(ValueError, UnicodeDecodeError, RecursionError):
            message = json.loads(body)
            if isinstance(message, dict) and message.get("type") == "command":
                receipt = {
                    "id": message.get("id"),
                    "op": str(message.get("op"))[:40],
                    "monotonic": received,
                    "wall": time.time(),  # to compare with a log's event.wall (benchmarks' breakdowns)
                }
                self.receipts.write(json.dumps(receipt) + "\n")
                self.receipts.flush()

    async def _handle(self, ident: bytes, body: bytes) -> None:
        try:
            message = json.loads(body)
            if not isinstance(message, dict):
                raise ValueError("message must be a JSON object")
            kind = message.get("type")
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # RecursionError: [[[[…]]]]
            self.rejected += 1
            await self._send(ident, {"type": "error", "error": f"bad message: {exc}"})
            return
        self._clients[ident] = time.monotonic()
        if kind == "hello":
            await self._hello(ident, message)
        elif kind == "heartbeat":
            sent = self._sent_at(message.get("t")) if ident == self._controller else None
            if sent is not None:
                self._last_heartbeat = max(self._last_heartbeat, sent)
                self._trip_if_silent()  # a heartbeat read late shows the controller was silent meanwhile
            if sent is not None and (not self._tripped or sent >= self._tripped_at):
                # A controller that stalled past the watchdog and beats again is watched again: else a
                # runtime that hung once and later died would leave the robot unwatched.
                self._armed = self._armed or not self._left
                self._tripped = False
            await self._send(ident, {"type": "heartbeat_ack", "t": message.get("t"), "boot": self.boot})
        elif kind == "command":
            if ident == self._controller:
                self._trip_if_silent()  # a command read after a silence longer than the watchdog's
            # `stop` is always obeyed, from anyone who got through (CURVE off loopback): stopping is never a risk.
            if ident != self._controller and message.get("op") != "stop":
                self.rejected += 1
                await self._send(
                    ident, {"type": "reply", "id": message.get("id"), "status": "error", "error": NOT_CONTROLLER}
                )
                return
            task = asyncio.create_task(self._command(ident, message))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        else:
            await self._other(ident, kind, message)

    def _sent_at(self, t: object) -> float:
        """When the controller sent a heartbeat stamped `t`, on this process's clock: `t` less the
        controller's clock offset (the largest `t - received` seen, the beat that waited least). A
        starved process reads beats late; judged by when they were sent, a beat sent before a trip
        neither re-arms the watchdog nor lets the commands sent with it move the robot after its
        safe stop. A heartbeat without a time counts as sent now."""
        now = time.monotonic()
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
            return now
        offset = t - now if self._controller_offset is None else max(self._controller_offset, t - now)
        self._controller_offset = offset
        return min(now, t - offset)

    def _trip_if_silent(self) -> bool:
        """The watchdog's decision, also taken the moment a message is read: the controller's last
        heartbeat was sent longer ago than the watchdog allows. Trips at once (commands refused
        from here on) and starts the safe stop; True if tripped now."""
        if not self._armed or time.monotonic() - self._last_heartbeat <= self.watchdog_s:
            return False
        self._armed = False
        self._tripped, self._tripped_at = True, time.monotonic()
        task = asyncio.create_task(self._watchdog_stop())
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return True

    async def _watchdog_stop(self) -> None:
        await self.core.safe_stop(watchdog=True)
        print("fake-robot: controller heartbeat lost: safe stop (still, silent, standing)", file=sys.stderr, flush=True)

    def _controlled_by_another(self, ident: bytes) -> bool:
        """Is a live controller (armed, its heartbeat fresh) someone other than `ident`?"""
        fresh = time.monotonic() - self._last_heartbeat <= self.watchdog_s
        return self._armed and fresh and self._controller is not None and self._controller != ident

    async def _hello(self, ident: bytes, message: dict[str, Any]) -> None:
        role = message.get("role", "controller")
        if role == "controller" and self._controlled_by_another(ident):
            # A stranger's hello must not take the robot from a runtime that is still driving it.
            self.rejected += 1
            if ident not in self._refused:  # once per client: a stranger repeating hello cannot flood the terminal
                self._refused.add(ident)
                print("fake-robot: refused a second controller while the runtime's heartbeat is alive", flush=True)
            await self._send(ident, {"type": "refused", "error": "another client controls the robot"})
            return
        if role == "controller":
            self._controller, self._armed, self._left, self._tripped = ident, True, False, False
            self._controller_offset = None
            self._last_heartbeat = time.monotonic()
            print("fake-robot: a runtime connected and controls the robot", flush=True)
        else:
            print(f"fake-robot: a client connected as {str(role)[:40]!r} (no commands but stop)", flush=True)
        await self._send(
            ident,
            {
                "type": "welcome",
                "robot": "fake",
                "protocol": PROTOCOL_VERSION,
                "boot": self.boot,
                "state": asdict(self.core.state),
            },
        )

    async def _other(self, ident: bytes, kind: Any, message: dict[str, Any]) -> None:
        if kind == "inject":
            try:
                event = self.core.inject(message.get("event"))
                await self._send(ident, {"type": "injected", "event": event})
            except ValueError as exc:
                self.rejected += 1
                await self._send(ident, {"type": "error", "error": str(exc)})
        elif kind == "state":
            await self._send(
                ident,
                {"type": "state", "state": asdict(self.core.state), "still_and_silent": self.core.still_and_silent},
            )
        elif kind == "bye":
            if ident == self._controller:
                self._armed, self._left = False, True
                print("fake-robot: the runtime left (the robot stays still, silent, standing)", flush=True)
        else:
            self.rejected += 1
            await self._send(ident, {"type": "error", "error": f"unknown message type {kind!r}"})

    async def _command(self, ident: bytes, message: dict[str, Any]) -> None:
        command_id = message.get("id")
        op, args = message.get("op"), message.get("args", {})
        if not isinstance(op, str) or not isinstance(args, dict):
            await self._send(
                ident,
                {
                    "type": "reply",
                    "id": command_id,
                    "status": "error",
                    "error": "a command needs 'op' (string) and 'args' (object)",
                },
            )
            return
        if self._tripped and op != "stop":  # checked when the command starts, not when it was read
            self.rejected += 1
            await self._send(ident, {"type": "reply", "id": command_id, "status": "error", "error": WATCHDOG_TRIPPED})
            return
        try:
            result = await self.core.execute(op, args)
        except (ValueError, TypeError, OverflowError) as exc:  # OverflowError: float() of a 400-digit number
            result = {"status": "error", "error": str(exc)}
        await self._send(ident, {"type": "reply", "id": command_id, **result})

    async def _forward_perception(self) -> None:
        while True:
            event = await self.core.perception.get()
            for ident in list(self._clients):
                await self._send(ident, {"type": "event", "event": event})

    async def _watchdog(self) -> None:
        import zmq

        while True:
            await asyncio.sleep(self.watchdog_s / 4)
            silent = time.monotonic() - self._last_heartbeat
            if not self._armed or silent <= self.watchdog_s:
                continue
            # Messages already received and not yet read (this process was starved on a loaded
            # machine) may hold the heartbeat, and the commands sent before it: read them first,
            # or a command read after the stop would move the robot again. A flood cannot hold
            # the watchdog off for more than one more period.
            if int(self._sock.get(zmq.EVENTS)) & zmq.POLLIN and silent <= 2 * self.watchdog_s:
                continue
            self._trip_if_silent()


# --- ZeroMQ client backend ----------------------------------------------------------------------


class ZmqFakeRobot:
    """Drives a fake robot process over ZeroMQ; detects link loss by heartbeat."""

    name = "fake+tcp"

    def __init__(
        self, address: str, *, connect_timeout_s: float = 3.0, curve: CurveKeys | None = None, role: str = "controller"
    ) -> None:
        self.address = address
        self._connect_timeout = connect_timeout_s
        self._curve = curve
        self._role = role
        self._pending: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._events: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self._next_id = 0
        self._last_ack = 0.0
        self.link_up = False
        self._tasks: list[asyncio.Task[Any]] = []
        self._welcome: asyncio.Future[dict[str, Any]] | None = None
        self._replies: dict[str, asyncio.Future[dict[str, Any]]] = {}
        self._boot: str | None = None  # the server's boot id: a new one means the robot restarted
        self._sock: zmq.asyncio.Socket | None = None  # while connected

    async def connect(self) -> None:
        import zmq
        import zmq.asyncio

        self._ctx = zmq.asyncio.Context()
        self._sock = self._ctx.socket(zmq.DEALER)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
        if self._curve is not None:
            self._curve.apply_client(self._sock)
        self._sock.connect(self.address)
        self._tasks.append(asyncio.create_task(self._receive()))
        try:
            await self._say_hello(self._connect_timeout)
        except TimeoutError:
            await self.close()
            raise RobotLinkError(
                f"cannot reach the fake robot at {self.address} "
                f"(no answer in {self._connect_timeout:g} s; is `nao-session fake-robot` running "
                f"there, with the same CURVE keys if it uses them?)"
            ) from None
        assert self._welcome is not None  # set by _say_hello
        self._boot = self._welcome.result().get("boot")
        self.link_up = True
        self._last_ack = time.monotonic()
        if self._role == "controller":
            self._tasks.append(asyncio.create_task(self._heartbeat()))

    async def _say_hello(self, timeout_s: float) -> None:
        """`hello` until welcomed (TimeoutError after `timeout_s`). A robot refuses a controller while
        another one's heartbeat is alive — our own previous connection after a quick reconnect, or a
        stranger — so the hello is repeated until that heartbeat has lapsed."""
        self._welcome = asyncio.get_running_loop().create_future()
        async with asyncio.timeout(timeout_s):
            while not self._welcome.done():
                await self._send({"type": "hello", "role": self._role})
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(HEARTBEAT_S):
                        await asyncio.shield(self._welcome)

    async def _reassert(self) -> bool:
        """Take control again (after the robot said we are not its controller); did it work?"""
        try:
            await self._say_hello(WATCHDOG_S + LINK_TIMEOUT_S)
        except TimeoutError:
            return False
        return True

    async def _send(self, message: dict[str, Any]) -> None:
        assert self._sock is not None, "not connected"
        await self._sock.send(json.dumps(message).encode())

    async def _receive(self) -> None:
        while True:
            assert self._sock is not None, "not connected"
            try:
                message = json.loads(await self._sock.recv())
            except ValueError:
                continue
            kind = message.get("type") if isinstance(message, dict) else None
            if kind == "reply":
                future = self._pending.pop(message.get("id"), None)
                if future is not None and not future.done():
                    future.set_result(message)
            elif kind == "heartbeat_ack":
                self._last_ack = time.monotonic()
                if self.link_up and message.get("boot") != self._boot:
                    # Restarted faster than the link timeout: its replies to our pending commands are gone.
                    self._link_lost("restarted")
                if not self.link_up:
                    self._boot = message.get("boot")
                    self.link_up = True
                    self._tasks.append(asyncio.create_task(self._reassert()))  # a hello until welcomed
                    self._events.put_nowait({"kind": "link_restored", "address": self.address})
            elif kind == "event":
                self._events.put_nowait(message.get("event", {}))
            elif kind == "welcome" and self._welcome is not None and not self._welcome.done():
                self._welcome.set_result(message)
            elif kind in ("state", "injected", "error"):
                future = self._replies.pop(kind, None) or self._replies.pop("any", None)
                if future is not None and not future.done():
                    future.set_result(message)

    async def _heartbeat(self) -> None:
        while True:
            await self._send({"type": "heartbeat", "t": time.monotonic()})
            await asyncio.sleep(HEARTBEAT_S)
            if self.link_up and time.monotonic() - self._last_ack > LINK_TIMEOUT_S:
                self._link_lost("lost")

    def _link_lost(self, how: str) -> None:
        """Fail every pending command and report the link as lost (`how`: lost | restarted)."""
        self.link_up = False
        for future in self._pending.values():
            if not future.done():
                future.set_exception(RobotLinkError(f"link to the fake robot at {self.address} {how}"))
        self._pending.clear()
        self._events.put_nowait({"kind": "link_lost", "address": self.address, "reason": how})

    async def execute(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        reply = await self._execute_once(op, args)
        # The robot lost us as its controller (its watchdog fired while we were slow, and another client
        # said hello meanwhile): take control back and send the command once more.
        lost_control = reply.get("status") == "error" and reply.get("error") == NOT_CONTROLLER
        if lost_control and self._role == "controller" and await self._reassert():
            if self._welcome is not None and self._welcome.result().get("boot") != self._boot:
                # Not lost control: a restarted robot that knows nobody. Its state is gone, so this is
                # the link's "restarted", as a heartbeat would have told a moment later; never a quiet retry.
                if self.link_up:  # a heartbeat may have told it first
                    self._link_lost("restarted")
                raise RobotLinkError(f"link to the fake robot at {self.address} restarted")
            reply = await self._execute_once(op, args)
        if reply.get("status") == "error":
            raise RobotLinkError(f"fake robot refused {op}: {reply.get('error')}")
        return {k: v for k, v in reply.items() if k not in ("type", "id")}

    async def _execute_once(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        if not self.link_up:
            raise RobotLinkError(f"link to the fake robot at {self.address} is down")
        self._next_id += 1
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending[self._next_id] = future
        command_id = self._next_id
        await self._send({"type": "command", "id": command_id, "op": op, "args": args})
        deadline = completion_deadline(op, args)
        try:
            # asyncio.wait, not wait_for: Python 3.11's wait_for can drop a cancellation (pause,
            # Ctrl-C) that arrives in the same loop pass as the reply.
            done, _ = await asyncio.wait({future}, timeout=deadline)
        finally:
            if not future.done():
                self._pending.pop(command_id, None)
                future.cancel()
            elif not future.cancelled():
                future.exception()  # seen: a link loss in the same pass as a pause must not surface later
        if not done:
            raise RobotLinkError(
                f"the fake robot at {self.address} did not finish {op} within {deadline:.0f} s "
                f"(it answers heartbeats but not this command)"
            ) from None
        return future.result()

    @property
    def perception_input(self) -> PerceptionInput:
        return self

    async def inject_perception(self, event: dict[str, Any]) -> None:
        await self.request({"type": "inject", "event": event}, expect="injected")

    async def request(self, message: dict[str, Any], expect: str, timeout_s: float = 2.0) -> dict[str, Any]:
        """Send a non-command message (state, inject) and await its answer."""
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._replies[expect] = future
        await self._send(message)
        async with asyncio.timeout(timeout_s):
            return await future

    async def safe_stop(self) -> dict[str, Any]:
        """The stop command, waited for up to STOP_ANSWER_S; says whether the robot confirmed it
        (never raises). A dead or frozen robot is known sooner: the heartbeat declares the link
        lost after LINK_TIMEOUT_S and that fails the wait. The longer bound is for a robot that
        still answers heartbeats, on a loaded machine where a stop's answer can come after 1 s
        (it was logged unconfirmed although the robot had stopped)."""
        if not getattr(self, "_sock", None):
            return {"status": "unconfirmed", "reason": f"not connected to the fake robot at {self.address}"}
        try:
            async with asyncio.timeout(STOP_ANSWER_S):
                await self.execute("stop", {})
        except TimeoutError:
            return {
                "status": "unconfirmed",
                "reason": f"no answer from the fake robot at {self.address} within {STOP_ANSWER_S:g} s",
            }
        except Exception as exc:  # RobotLinkError: the link is down or dropped while waiting
            return {"status": "unconfirmed", "reason": str(exc)}
        return {"status": "done"}

    async def events(self) -> AsyncIterator[dict[str, Any]]:
        while True:
            yield await self._events.get()

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()
        if self._sock is not None:
            with contextlib.suppress(Exception):
                async with asyncio.timeout(0.2):
                    await self._send({"type": "bye"})
            self._sock.close(0)
            self._ctx.term()
            self._sock = None


# --- the fake robot as its own process (`nao-session fake-robot`) ---------------------------------


async def serve(
    bind: str, watchdog_s: float, curve: CurveKeys | None, time_scale: float, receipts: TextIO | None = None
) -> int:
    """Serve the fake robot on `bind` until SIGINT/SIGTERM (or cancellation); returns the exit code."""
    server = FakeRobotServer(bind, watchdog_s=watchdog_s, curve=curve, time_scale=time_scale, receipts=receipts)
    loop = asyncio.get_running_loop()
    main = asyncio.current_task()
    assert main is not None  # a coroutine the loop runs is always in a task
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, main.cancel)
    print(f"fake-robot: listening on {bind}", flush=True)
    with contextlib.suppress(asyncio.CancelledError):
        await server.run()
    print("fake-robot: stopped (still, silent, standing)", flush=True)
    return 0
