"""The robot port: what the session asks of a robot, whatever the backend.

A backend (`fake_robot.InProcessFakeRobot`, `fake_robot.ZmqFakeRobot`, `naoqi_robot.NaoqiRobot`)
implements `RobotBackend`: `execute(op, args)` is an awaitable that completes when the robot
has *finished* (speech spoken, motion done), so trial timeouts start at the right moment;
robot state and perception arrive as an async iterator of events (`events()`), consumed by a
background task the session owns and cancels.

`Robot` is the facade the behaviours use. Every command goes through `Robot.run()`, which
records `/robot/command` before sending and `/robot/event` (done, interrupted, failed) after,
so logging is structured and in one place rather than sprinkled through behaviour code.
`Robot.stop()` logs `done` only when the robot confirmed the stop; otherwise `unconfirmed`
with the reason (link down, no answer, cancelled first) and a `/session` warning for the
wizard console, because the robot may still be finishing what it was doing.

The facade also follows the robot's link (`Robot.events()`, the one place the session reads the
backend's events): while the link is down the robot may go on speaking or moving out of reach
(NAOqi has no robot-side watchdog), so once it is back the safe stop is sent again, logged like
any stop, before the event is handed on and before any other command. Until a stop is confirmed
after a link loss, every command first sends the stop again and is refused (`RobotLinkError`)
if the robot still does not confirm it.

Primitives (op → args):
  say(text, [speed])                   speak; completes when spoken
  look_at(target)                      gaze shift; target = a named place or {"yaw","pitch"} degrees
  point(target, [arm], [hold_s])       point at a place and lower the arm again
  wave([arm])                          wave an arm
  leds(pattern, [color], [duration_s]) eye/chest LEDs: "blink", "on", "off"
  gesture(name, [side])                storyteller gestures ("explain", "open", ...)
  breathing(enabled)                   idle weight shift (about 30 per minute)
  posture(name)                        "Stand", "StandInit", "Crouch", ...
  stop()                               stop speech and motion at once, hold posture
Places: screen_left, screen_right, child, familiar, therapist, object, snack_left, snack_right.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Coroutine
from typing import Any, Protocol

from runtime.core.bus import EventBus
from runtime.core.events import ROBOT_COMMAND, ROBOT_EVENT, SESSION

PRIMITIVES = ("say", "look_at", "point", "wave", "leds", "gesture", "breathing", "posture", "stop")
PLACES = (
    "screen_left",
    "screen_right",
    "child",
    "familiar",
    "therapist",
    "object",
    "snack_left",
    "snack_right",
    "front",
)


Command = Coroutine[Any, Any, dict[str, Any]]  # a robot command not yet awaited
StopOutcome = dict[str, Any]  # {"status": "done"} | {"status": "unconfirmed", "reason": str}
STOP_CANCELLED = "cancelled before the robot confirmed the stop"
RESTOP_TIMEOUT_S = 3.0  # a backend's stop that hangs must not hold up the robot's events for longer


class RobotLinkError(RuntimeError):
    """The robot cannot be reached, or the link dropped while a command was running."""


class PerceptionInput(Protocol):
    """Where perception events can be put into a robot's world: the fake robots, for a receiver
    scenario's script and the simulated therapist. A NAO perceives for itself and has none."""

    @property
    def link_up(self) -> bool:
        """False while the link to the robot is down (then nothing is injected)."""
        ...

    async def inject_perception(self, event: dict[str, Any]) -> None:
        """Add `event` (see runtime/robots/perception.py) to the robot's world; RobotLinkError or
        TimeoutError when the robot did not confirm it."""
        ...


class RobotBackend(Protocol):
    name: str

    @property
    def perception_input(self) -> PerceptionInput | None:
        """Where perception events can be injected, or None (a robot that perceives for itself)."""
        ...

    async def connect(self) -> None: ...

    async def execute(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        """Run one primitive; return {"status": "done"|"interrupted", ...} when finished."""
        ...

    async def safe_stop(self) -> StopOutcome | None:
        """Stop speech and motion, hold a safe standing posture, LEDs neutral. Never raises
        (except CancelledError).

        Returns {"status": "done"} once the robot confirmed the stop, or {"status":
        "unconfirmed", "reason": …} when it could not be delivered or was not answered. A
        backend that returns None is taken at its `link_up` attribute (done if it has none).
        """
        ...

    def events(self) -> AsyncIterator[dict[str, Any]]:
        """Perception and link events: {"kind": "touch"|"word"|"sound"|"link_lost"|"link_restored", ...}."""
        ...

    async def close(self) -> None: ...


class Robot:
    """The facade behaviours call. Commands are awaitables; every one is logged."""

    def __init__(self, backend: RobotBackend, bus: EventBus) -> None:
        self.backend = backend
        self.bus = bus
        self._next_id = 0
        self.link_up = True
        self._restop_due = False  # the link was lost: no stop confirmed since
        self._restop_lock = asyncio.Lock()

    async def events(self) -> AsyncIterator[dict[str, Any]]:
        """The backend's events, each logged on `/robot/event`, with the link followed.

        A `link_restored` is handed on only after the safe stop was sent again (and answered or
        given up on), so whoever resumes on it finds the robot told to be still and silent.
        """
        async for event in self.backend.events():
            self.bus.publish(ROBOT_EVENT, dict(event))
            kind = event.get("kind")
            if kind in ("link_lost", "link_restored"):
                self.link_up = kind == "link_restored"
                self._restop_due = True
            if kind == "link_restored":
                await self._restop()
            yield event

    async def _restop(self) -> StopOutcome | None:
        """The safe stop again, if no stop was confirmed since the link was lost (None: none due)."""
        async with self._restop_lock:  # concurrent callers: one stop, the others see its outcome
            if not self._restop_due:
                return None
            try:
                async with asyncio.timeout(RESTOP_TIMEOUT_S):
                    return await self.stop()
            except TimeoutError:  # logged by stop() as cancelled: unconfirmed
                return unconfirmed(STOP_CANCELLED)

    async def _stopped_before(self, op: str) -> None:
        """Refuse `op` while the robot has not confirmed a stop since the link was lost."""
        outcome = await self._restop()
        if outcome is not None and outcome["status"] != "done":
            raise RobotLinkError(
                f"{op} not sent: the robot did not confirm the safe stop after the link was lost ({outcome['reason']})"
            )

    async def run(self, op: str, **args: Any) -> dict[str, Any]:
        if self._restop_due:
            await self._stopped_before(op)
        self._next_id += 1
        command_id = self._next_id
        self.bus.publish(ROBOT_COMMAND, {"op": op, "id": command_id, "args": args})
        try:
            result = await self.backend.execute(op, args)
        except asyncio.CancelledError:
            self.bus.publish(ROBOT_EVENT, {"kind": "cancelled", "op": op, "id": command_id})
            raise
        except RobotLinkError as exc:
            self.bus.publish(ROBOT_EVENT, {"kind": "failed", "op": op, "id": command_id, "error": str(exc)})
            raise
        done = {"kind": result.get("status", "done"), "op": op, "id": command_id, **result}
        done.pop("status", None)  # reported as the kind
        self.bus.publish(ROBOT_EVENT, done)
        return result

    # The primitives hand back `run`'s own coroutine (await it): one frame less per command.
    def say(self, text: str, **options: Any) -> Command:
        return self.run("say", text=text, **options)

    def look_at(self, target: str | dict[str, float]) -> Command:
        return self.run("look_at", target=target)

    def point(self, target: str, arm: str = "auto") -> Command:
        return self.run("point", target=target, arm=arm)

    def wave(self, arm: str = "right") -> Command:
        return self.run("wave", arm=arm)

    def leds(self, pattern: str, color: str = "white", duration_s: float = 1.0) -> Command:
        return self.run("leds", pattern=pattern, color=color, duration_s=duration_s)

    def gesture(self, name: str, side: str = "right") -> Command:
        return self.run("gesture", name=name, side=side)

    def breathing(self, enabled: bool) -> Command:
        return self.run("breathing", enabled=enabled)

    def posture(self, name: str) -> Command:
        return self.run("posture", name=name)

    async def stop(self) -> StopOutcome:
        """Safe stop: logged, then the backend's own safe stop; never raises (except CancelledError).

        The `/robot/event` says what is known: `done` when the robot confirmed it, `unconfirmed`
        with the reason when the link was down, the robot did not answer, or the stop was
        cancelled first (then the event is logged before the cancellation goes on).
        """
        self._next_id += 1
        command_id = self._next_id
        self.bus.publish(ROBOT_COMMAND, {"op": "stop", "id": command_id, "args": {}})
        try:
            outcome = stop_outcome(self.backend, await self.backend.safe_stop())
        except asyncio.CancelledError:
            self._log_stop(command_id, unconfirmed(STOP_CANCELLED))
            raise
        except Exception as exc:  # a backend broke its promise never to raise: still say so
            outcome = unconfirmed(f"{type(exc).__name__}: {exc}")
        self._log_stop(command_id, outcome)
        if outcome["status"] == "done":
            self._restop_due = False
        return outcome

    def _log_stop(self, command_id: int, outcome: StopOutcome) -> None:
        status = outcome["status"]
        extra = {"reason": outcome["reason"]} if status != "done" else {}
        self.bus.publish(ROBOT_EVENT, {"kind": status, "op": "stop", "id": command_id, **extra})
        if status != "done":
            self.bus.publish(
                SESSION,
                {
                    "kind": "warning",
                    "reason": f"robot stop not confirmed ({outcome['reason']}): it may still be moving or speaking",
                },
            )


def unconfirmed(reason: str) -> StopOutcome:
    return {"status": "unconfirmed", "reason": reason or "no reason given"}


def stop_outcome(backend: Any, result: Any) -> StopOutcome:
    """A backend's safe_stop() answer as a StopOutcome (None: judged by the backend's link flag)."""
    if isinstance(result, dict) and result.get("status") == "done":
        return {"status": "done"}
    if isinstance(result, dict) and result.get("status") == "unconfirmed":
        return unconfirmed(str(result.get("reason", "")))
    if result is None and getattr(backend, "link_up", True) is not False:
        return {"status": "done"}
    if result is None:
        return unconfirmed("link down")
    return unconfirmed(f"unexpected safe-stop answer {result!r}")
