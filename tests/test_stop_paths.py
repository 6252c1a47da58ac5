"""The robot facade's stop paths, case by case, in virtual time.

`Robot.stop()` must log `done` only when the backend confirmed the stop, `unconfirmed` with the
reason (and a warning for the wizard console) otherwise, never raise but for a cancellation, and
after a link loss send the stop again before anything else. The backend here is a scripted one
that answers `safe_stop` as told: the facade's reading of every answer a backend may give is the
thing under test (the real backends' answers are tested in test_robot_stop.py, test_restop.py and
test_naoqi.py against the fake robot process and the NAOqi emulator).
"""
from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import pytest

from runtime.core.bus import EventBus
from runtime.core.clock import SessionClock, run_with_clock
from runtime.core.events import ROBOT_COMMAND, ROBOT_EVENT, SESSION, Event
from runtime.robots import port
from runtime.robots.port import STOP_CANCELLED, Robot, RobotLinkError, stop_outcome, unconfirmed


class ScriptedBackend:
    """Answers each safe_stop with the next scripted answer (an exception is raised)."""

    name = "scripted"

    def __init__(self, *answers: Any, link_up: bool | None = None) -> None:
        self.answers = list(answers)
        self.stops = 0
        self.executed: list[str] = []
        self.queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        if link_up is not None:
            self.link_up = link_up

    async def connect(self) -> None:
        return None

    async def execute(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        self.executed.append(op)
        return {"status": "done"}

    async def safe_stop(self) -> Any:
        self.stops += 1
        answer = self.answers.pop(0) if self.answers else {"status": "done"}
        if answer == "hang":
            await asyncio.sleep(3600)
        if isinstance(answer, BaseException):
            raise answer
        return answer

    async def events(self) -> AsyncIterator[dict[str, Any]]:
        while True:
            yield await self.queue.get()

    async def close(self) -> None:
        return None


class Recorded:
    def __init__(self) -> None:
        self.events: list[Event] = []

    def on_event(self, event: Event) -> None:
        self.events.append(event)

    def of(self, topic: str) -> list[dict[str, Any]]:
        return [e.data for e in self.events if e.topic == topic]


def with_robot(backend_factory: Callable[[], ScriptedBackend],
               body: Callable[[Robot, ScriptedBackend], Awaitable[Any]]) -> tuple[Any, Recorded]:
    seen = Recorded()

    async def main() -> Any:
        bus = EventBus(SessionClock(asyncio.get_running_loop(), virtual=True))
        bus.subscribe(seen)
        backend = backend_factory()
        return await body(Robot(backend, bus), backend)

    return run_with_clock(main, virtual=True), seen


class NoLinkFlag:
    pass


class LinkFlag:
    def __init__(self, up: bool) -> None:
        self.link_up = up


@pytest.mark.parametrize(("backend", "answer", "expected"), [
    (NoLinkFlag(), {"status": "done", "extra": 1}, {"status": "done"}),
    (NoLinkFlag(), {"status": "unconfirmed", "reason": "no answer"}, {"status": "unconfirmed", "reason": "no answer"}),
    (NoLinkFlag(), {"status": "unconfirmed"}, {"status": "unconfirmed", "reason": "no reason given"}),
    (NoLinkFlag(), {"status": "unconfirmed", "reason": ""}, {"status": "unconfirmed", "reason": "no reason given"}),
    (NoLinkFlag(), None, {"status": "done"}),
    (LinkFlag(True), None, {"status": "done"}),
    (LinkFlag(False), None, {"status": "unconfirmed", "reason": "link down"}),
    (LinkFlag(False), {"status": "done"}, {"status": "done"}),
    (NoLinkFlag(), "stopped", {"status": "unconfirmed", "reason": "unexpected safe-stop answer 'stopped'"}),
    (NoLinkFlag(), {"status": "ok"}, {"status": "unconfirmed", "reason": "unexpected safe-stop answer {'status': 'ok'}"}),
])
def test_every_safe_stop_answer_is_read_as_what_it_says(backend: Any, answer: Any, expected: dict[str, Any]) -> None:
    assert stop_outcome(backend, answer) == expected


def test_unconfirmed_always_has_a_reason() -> None:
    assert unconfirmed("gone") == {"status": "unconfirmed", "reason": "gone"}
    assert unconfirmed("") == {"status": "unconfirmed", "reason": "no reason given"}


def test_a_confirmed_stop_is_logged_done_without_a_warning() -> None:
    async def body(robot: Robot, backend: ScriptedBackend) -> Any:
        await robot.say("hello")
        return await robot.stop()

    outcome, seen = with_robot(lambda: ScriptedBackend({"status": "done"}), body)
    assert outcome == {"status": "done"}
    commands = seen.of(ROBOT_COMMAND)
    assert commands[-1] == {"op": "stop", "id": 2, "args": {}}
    assert seen.of(ROBOT_EVENT)[-1] == {"kind": "done", "op": "stop", "id": 2}
    assert seen.of(SESSION) == []


@pytest.mark.parametrize(("answer", "link_up", "reason"), [
    ({"status": "unconfirmed", "reason": "no answer within 1 s"}, None, "no answer within 1 s"),
    (ZeroDivisionError("oops"), None, "ZeroDivisionError: oops"),
    (None, False, "link down"),  # a backend answering None is taken at its link flag (RobotBackend.safe_stop)
])
def test_an_unconfirmed_stop_is_logged_with_its_reason_and_warned(answer: Any, link_up: bool | None,
                                                                  reason: str) -> None:
    async def body(robot: Robot, backend: ScriptedBackend) -> Any:
        return await robot.stop()

    outcome, seen = with_robot(lambda: ScriptedBackend(answer, link_up=link_up), body)
    assert outcome == {"status": "unconfirmed", "reason": reason}
    assert seen.of(ROBOT_EVENT) == [{"kind": "unconfirmed", "op": "stop", "id": 1, "reason": reason}]
    assert seen.of(SESSION) == [{"kind": "warning", "reason": f"robot stop not confirmed ({reason}): "
                                                          "it may still be moving or speaking"}]


def test_a_stop_cancelled_before_the_answer_is_logged_unconfirmed_and_the_cancel_goes_on() -> None:
    async def body(robot: Robot, backend: ScriptedBackend) -> Any:
        task = asyncio.ensure_future(robot.stop())
        await asyncio.sleep(0.5)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return backend.stops

    stops, seen = with_robot(lambda: ScriptedBackend("hang"), body)
    assert stops == 1
    assert seen.of(ROBOT_EVENT) == [{"kind": "unconfirmed", "op": "stop", "id": 1, "reason": STOP_CANCELLED}]
    assert [w["kind"] for w in seen.of(SESSION)] == ["warning"]


def test_after_a_link_loss_the_stop_is_sent_again_before_the_restored_link_is_handed_on() -> None:
    async def body(robot: Robot, backend: ScriptedBackend) -> Any:
        await backend.queue.put({"kind": "link_lost"})
        await backend.queue.put({"kind": "link_restored"})
        handed: list[tuple[str, int]] = []
        events = robot.events()
        for _ in range(2):
            event = await anext(events)
            handed.append((event["kind"], backend.stops))
        assert robot.link_up
        await robot.say("again")  # a stop was confirmed: no second stop first
        return handed

    handed, seen = with_robot(lambda: ScriptedBackend({"status": "done"}), body)
    assert handed == [("link_lost", 0), ("link_restored", 1)]
    ops = [c["op"] for c in seen.of(ROBOT_COMMAND)]
    assert ops == ["stop", "say"]


def test_until_a_stop_is_confirmed_after_a_link_loss_no_command_is_sent() -> None:
    async def body(robot: Robot, backend: ScriptedBackend) -> Any:
        await backend.queue.put({"kind": "link_lost"})
        events = robot.events()
        await anext(events)
        assert not robot.link_up
        with pytest.raises(RobotLinkError, match=r"say not sent: the robot did not confirm the safe stop after "
                                                 r"the link was lost \(link still down\)"):
            await robot.say("refused")
        with pytest.raises(RobotLinkError, match="look_at not sent"):
            await robot.look_at("child")
        assert backend.executed == []  # nothing reached the robot
        await robot.say("now")  # the third stop is confirmed: the command goes out
        await robot.say("and again")  # and no stop is due any more
        return backend.stops

    answers = ({"status": "unconfirmed", "reason": "link still down"},) * 2 + ({"status": "done"},)
    stops, seen = with_robot(lambda: ScriptedBackend(*answers), body)
    assert stops == 3
    assert [c["op"] for c in seen.of(ROBOT_COMMAND)] == ["stop", "stop", "stop", "say", "say"]


def test_a_stop_that_hangs_after_a_link_loss_gives_up_within_its_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    async def body(robot: Robot, backend: ScriptedBackend) -> Any:
        await backend.queue.put({"kind": "link_lost"})
        await backend.queue.put({"kind": "link_restored"})
        events = robot.events()
        await anext(events)
        loop = asyncio.get_running_loop()
        start = loop.time()
        await anext(events)  # handed on even though the stop never answered
        waited = loop.time() - start
        with pytest.raises(RobotLinkError, match=STOP_CANCELLED.replace("(", r"\(")):
            await robot.say("refused")
        return waited

    waited, seen = with_robot(lambda: ScriptedBackend("hang", "hang"), body)
    assert waited == pytest.approx(port.RESTOP_TIMEOUT_S, abs=0.01)
    assert [e["kind"] for e in seen.of(ROBOT_EVENT) if e.get("op") == "stop"] == ["unconfirmed", "unconfirmed"]


def test_a_failed_command_is_logged_failed_and_a_cancelled_one_cancelled() -> None:
    class Failing(ScriptedBackend):
        async def execute(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
            if op == "say":
                raise RobotLinkError("link dropped")
            await asyncio.sleep(10)
            return {"status": "done"}

    async def body(robot: Robot, backend: ScriptedBackend) -> Any:
        with pytest.raises(RobotLinkError):
            await robot.say("x")
        task = asyncio.ensure_future(robot.wave())
        await asyncio.sleep(1)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    _, seen = with_robot(lambda: Failing(), body)
    assert seen.of(ROBOT_EVENT) == [{"kind": "failed", "op": "say", "id": 1, "error": "link dropped"},
                                    {"kind": "cancelled", "op": "wave", "id": 2}]
