"""`Robot.stop` says honestly whether the robot stopped, and the session's safe stop always ends.

Against the real fake robot process (`nao-session fake-robot`): a stop it answers is logged
`done`; a stop sent to a killed process (before or after the heartbeat notices) or cut short by
the caller is logged `unconfirmed` with the reason, plus a `/session` warning for the wizard
console. Every check reads the MCAP log back with `runtime.log.reader.read_log`.
"""
from __future__ import annotations

import asyncio
import os
import signal
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

from conftest import SCENARIOS, FakeRobotProcess, free_port
from runtime.core.bus import EventBus
from runtime.core.clock import SessionClock, run_with_clock
from runtime.core.events import ROBOT_COMMAND, ROBOT_EVENT, SCHEMAS, SESSION, TASK_PROGRESS, Event
from runtime.robots.fake import ZmqFakeRobot
from runtime.log.writer import McapRecorder
from runtime.log.reader import LogContents, read_log
from runtime.robots.port import STOP_CANCELLED, Robot
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions
from runtime.robots.factory import parse_robot

from runtime.session.run import SAFE_STOP_TIMEOUT_S, SessionResult, run_session

pytestmark = pytest.mark.timeout(120)


def stops(log: LogContents, after: int = 0) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """Each stop command logged from event `after` on, with the /robot/event of the same id (one each)."""
    commands = [e.data for e in log.events[after:] if e.topic == ROBOT_COMMAND and e.data["op"] == "stop"]
    outcomes = {d["id"]: d for d in log.topic(ROBOT_EVENT) if d.get("op") == "stop"}
    assert len(outcomes) == len([d for d in log.topic(ROBOT_EVENT) if d.get("op") == "stop"])
    assert {c["id"] for c in commands} <= set(outcomes), "every stop command has one outcome"
    return [(c, outcomes[c["id"]]) for c in commands]


def warnings(log: LogContents) -> list[str]:
    return [d["reason"] for d in log.topic(SESSION) if d["kind"] == "warning"]


def with_facade(tmp_path: Path, robot: FakeRobotProcess,
                body: Callable[[Robot, ZmqFakeRobot], Awaitable[Any]]) -> tuple[Any, LogContents]:
    """Run `body` with a Robot facade over the fake robot process; return its result and the log."""
    return with_backend(tmp_path, lambda: ZmqFakeRobot(robot.address), body)


def with_backend(tmp_path: Path, make: Callable[[], Any],
                 body: Callable[[Robot, Any], Awaitable[Any]]) -> tuple[Any, LogContents]:
    """Run `body` with a Robot facade over `make()`'s connected backend, on a real-clock bus
    recorded to MCAP; return its result and the log read back."""
    path = tmp_path / "stop.mcap"

    async def main() -> Any:
        bus = EventBus(SessionClock(asyncio.get_running_loop(), virtual=False))
        recorder = McapRecorder(path, metadata={"session_id": "stop-test"})
        bus.subscribe(recorder)
        backend = make()
        await backend.connect()
        try:
            return await body(Robot(backend, bus), backend)
        finally:
            await backend.close()
            recorder.close()

    result = run_with_clock(main, virtual=False)
    return result, read_log(path)


async def _until_link_down(backend: ZmqFakeRobot, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while backend.link_up:
        assert time.monotonic() < deadline, "the heartbeat never noticed the killed robot"
        await asyncio.sleep(0.05)


def test_a_stop_is_done_only_when_the_robot_confirmed_it(tmp_path: Path, fake_robot: FakeRobotProcess) -> None:
    async def body(robot: Robot, backend: ZmqFakeRobot) -> list[dict[str, Any]]:
        confirmed = await robot.stop()
        fake_robot.proc.kill()           # type: ignore[union-attr]
        fake_robot.proc.wait(5)          # type: ignore[union-attr]
        unanswered = await robot.stop()  # sent at once: the link still looks up, nobody answers
        await _until_link_down(backend)
        refused = await robot.stop()     # the link is known to be down: nothing can be sent
        return [confirmed, unanswered, refused]

    returned, log = with_facade(tmp_path, fake_robot, body)
    assert not log.damaged
    outcomes = [event for _, event in stops(log)]
    assert [o["kind"] for o in outcomes] == ["done", "unconfirmed", "unconfirmed"]
    assert returned[0] == {"status": "done"} and [r["status"] for r in returned[1:]] == ["unconfirmed"] * 2
    assert "reason" not in outcomes[0]
    # Sent into the void: no answer (or the heartbeat's verdict, if it came first). Then: down.
    assert any(word in outcomes[1]["reason"] for word in ("no answer", "lost")), outcomes[1]
    assert "is down" in outcomes[2]["reason"] and fake_robot.address in outcomes[2]["reason"]
    assert [r["reason"] for r in returned[1:]] == [o["reason"] for o in outcomes[1:]]
    said = warnings(log)
    assert len(said) == 2 and all("robot stop not confirmed" in w for w in said)
    assert outcomes[2]["reason"] in said[1]
    assert "reason" in SCHEMAS[ROBOT_EVENT]["properties"]    # the field is part of the log contract


def test_the_robot_really_stopped_when_the_log_says_done(tmp_path: Path, fake_robot: FakeRobotProcess) -> None:
    async def body(robot: Robot, backend: ZmqFakeRobot) -> dict[str, Any]:
        speech = asyncio.ensure_future(robot.say("A long sentence that the stop must cut short " * 4))
        await asyncio.sleep(0.3)
        outcome = await robot.stop()
        said = await asyncio.gather(speech, return_exceptions=True)
        return {"outcome": outcome, "speech": said[0]}

    before = fake_robot.state()["state"]
    result, log = with_facade(tmp_path, fake_robot, body)
    after = fake_robot.state()["state"]
    assert result["outcome"] == {"status": "done"}
    assert after["safe_stops"] == before["safe_stops"] + 1 and after["speaking"] is None
    assert [event["kind"] for _, event in stops(log)] == ["done"] and not warnings(log)
    assert result["speech"]["status"] == "interrupted"


def test_a_stop_cut_short_by_its_caller_is_logged_unconfirmed(tmp_path: Path, fake_robot: FakeRobotProcess) -> None:
    """A frozen robot (SIGSTOP) never answers; the caller gives up first; the log says so."""
    pid = fake_robot.proc.pid  # type: ignore[union-attr]

    async def body(robot: Robot, backend: ZmqFakeRobot) -> bool:
        os.kill(pid, signal.SIGSTOP)
        try:
            with pytest.raises(TimeoutError):
                async with asyncio.timeout(0.3):     # shorter than the backend's own 1 s
                    await robot.stop()
        finally:
            os.kill(pid, signal.SIGCONT)
        return True

    _, log = with_facade(tmp_path, fake_robot, body)
    [(command, outcome)] = stops(log)
    assert outcome == {"kind": "unconfirmed", "op": "stop", "id": command["id"], "reason": STOP_CANCELLED}
    assert len(warnings(log)) == 1


# --- a whole session whose robot dies ---------------------------------------------------------------

class Watch:
    def __init__(self) -> None:
        self.events: list[Event] = []

    def on_event(self, event: Event) -> None:
        self.events.append(event)

    async def wait(self, predicate: Callable[[Event], bool], timeout: float = 60.0) -> Event:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = next((e for e in self.events if predicate(e)), None)
            if found is not None:
                return found
            await asyncio.sleep(0.02)
        raise AssertionError(f"no matching event within {timeout} s")


def _run_and_kill(tmp_path: Path, robot: FakeRobotProcess) -> tuple[SessionResult, float]:
    """A real-clock session; the robot process is killed in the first trial, then the wizard aborts."""
    watch, started = Watch(), {}

    def on_start(parts: Any, runner: Any) -> None:
        parts.bus.subscribe(watch)
        started["runner"] = runner

    options = SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), robot=parse_robot(f"fake+{robot.address}"),
                             wizard="simulated", clock="real", log_dir=tmp_path, console=False, seed=3,
                             on_start=on_start)

    async def main() -> tuple[SessionResult, float]:
        session = asyncio.ensure_future(run_session(options))
        await watch.wait(lambda e: e.topic == TASK_PROGRESS and e.data.get("kind") == "trial_started")
        robot.proc.kill()             # type: ignore[union-attr]
        await asyncio.to_thread(robot.proc.wait, 5)   # type: ignore[union-attr]
        await watch.wait(lambda e: e.topic == SESSION and e.data.get("kind") == "pause")
        runner = started["runner"]
        assert runner.wizard_input("abort") and runner.wizard_input("confirm_abort")
        asked = time.monotonic()
        done, _ = await asyncio.wait({session}, timeout=30.0)
        assert done, "the session's safe-stop path hung with the robot gone"
        return session.result(), time.monotonic() - asked

    return run_with_clock(main, virtual=False)


def test_a_session_whose_robot_died_ends_and_logs_the_stop_as_unconfirmed(tmp_path: Path) -> None:
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()
    try:
        result, ending_s = _run_and_kill(tmp_path, robot)
    finally:
        robot.stop()
    assert result.outcome == "aborted" and result.log_path is not None
    # Bounded by the safe stop's own limits, not by the dead robot (generous: a busy machine).
    assert ending_s < 3 * SAFE_STOP_TIMEOUT_S
    log = read_log(result.log_path)
    assert not log.damaged
    session = log.topic(SESSION)
    assert session[-1] == {"kind": "end", "outcome": "aborted"}
    killed = next(i for i, e in enumerate(log.events) if e.topic == ROBOT_EVENT and e.data["kind"] == "link_lost")
    pairs = stops(log, after=killed)
    assert pairs, "the session sent its safe stop"
    last_command, last_outcome = pairs[-1]
    assert last_command == log.topic(ROBOT_COMMAND)[-1]      # the final safe stop
    assert last_outcome["kind"] == "unconfirmed" and "down" in last_outcome["reason"]
    assert all(outcome["kind"] == "unconfirmed" for _, outcome in pairs), "no stop reached the dead robot"
    # The wizard console was told, and the warning precedes the end of the session.
    kinds = [d["kind"] for d in session]
    assert {"link_lost", "pause"} <= set(kinds)
    said = [i for i, d in enumerate(session) if d["kind"] == "warning" and "not confirmed" in d.get("reason", "")]
    unconfirmed = [outcome for _, outcome in stops(log) if outcome["kind"] == "unconfirmed"]
    assert len(said) == len(unconfirmed) and said[-1] == len(session) - 2     # one each; the last just before the end
