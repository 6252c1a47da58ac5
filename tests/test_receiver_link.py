"""The receiver tasks survive robot link faults: freeze (SIGSTOP) or kill -9 the robot while it responds.

The fake robot runs as its own process with its watchdog out of the way (`--watchdog 600`, like
NAOqi: only the runtime stops it). A receiver session (real clock, in-process, the simulated
wizard as `nao-session run --wizard simulated` sets it up) starts its SNACK response; the robot
is frozen or killed in the middle of it; the heartbeat declares the link lost; the robot is let
go or restarted. The session must pause and say why, log the cut response as interrupted (never
as done), resume once the link is back (the simulated operator presses resume as the operator
would) and respond again to perception events injected into the robot process over its own
protocol. Every check reads the MCAP back with `runtime.log.reader.read_log` and asks the robot
process itself whether it is still and silent.

Plus, in virtual time and deterministic: a response command that fails with RobotLinkError
before any link event is heard (the order a NAOqi link can give, and a loaded machine can give
over ZeroMQ) — the colleague's "crashed worker" — must pause the session the same way.
"""
from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from conftest import SCENARIOS, FakeRobotProcess, free_port
from runtime.core.clock import run_with_clock
from runtime.core.events import RECEIVER, ROBOT_COMMAND, ROBOT_EVENT, SESSION, Event
from runtime.log.reader import LogContents, read_log
from runtime.robots.port import RobotLinkError
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions
from runtime.robots.factory import parse_robot
from runtime.session.run import SessionResult, run_session
from test_restop import stops_first
from test_robot_stop import Watch

pytestmark = pytest.mark.timeout(120)

NAO_LIKE = ("--watchdog", "600")
PROFILE = "RNA=0,RJA=1,LANG=3,PNT=0"
THERAPIST = -55.0
SNACK = {"event": "word", "text": "Which snack do you like?", "azimuth_deg": THERAPIST}
CALL = {"event": "word", "text": "NAO!", "azimuth_deg": THERAPIST}
WAIT_S = 45.0


def scenario_copy(tmp_path: Path) -> Path:
    """The shipped receiver scenario, with a quick simulated trainee (codings in ~1 s, not ~8 s)."""
    text = (SCENARIOS / "receiver_training.toml").read_text(encoding="utf-8")
    assert "coding_delay_s = 2.0" in text
    path = tmp_path / "receiver.toml"
    path.write_text(text.replace("coding_delay_s = 2.0", "coding_delay_s = 0.2"), encoding="utf-8")
    return path


def write_script(path: Path, lines: list[dict[str, Any]]) -> Path:
    path.write_text("".join(json.dumps(line) + "\n" for line in lines), encoding="utf-8")
    return path


def options_for(tmp_path: Path, robot: str, clock: str, script: list[dict[str, Any]],
                on_start: Callable[[Any, Any], None]) -> SessionOptions:
    return SessionOptions(program=load_scenario(scenario_copy(tmp_path)), robot=parse_robot(robot), wizard="simulated",
                          clock=clock, log_dir=tmp_path / "logs", console=False, seed=5, profile=PROFILE,
                          perception_script=write_script(tmp_path / "script.jsonl", script),
                          auto_resume=True,     # what the command line sets for --wizard simulated
                          on_start=on_start)


def inject(address: str, event: dict[str, Any]) -> None:
    """A perception event into the robot process, over its own protocol (not through the session)."""
    import zmq

    ctx = zmq.Context()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 5000)
    sock.connect(address)
    try:
        sock.send(json.dumps({"type": "inject", "event": event}).encode())
        while json.loads(sock.recv()).get("type") != "injected":
            pass
    finally:
        sock.close(0)
        ctx.term()


def receiver(kind: str, **match: Any) -> Callable[[Event], bool]:
    return lambda e: e.topic == RECEIVER and e.data.get("kind") == kind and \
        all(e.data.get(k) == v for k, v in match.items())


def session(kind: str) -> Callable[[Event], bool]:
    return lambda e: e.topic == SESSION and e.data.get("kind") == kind


def after(seq: int, predicate: Callable[[Event], bool]) -> Callable[[Event], bool]:
    return lambda e: e.seq > seq and predicate(e)


def paused(watch: Watch) -> bool:
    states = [e.data["kind"] for e in watch.events if e.topic == SESSION and e.data.get("kind") in ("pause", "resume")]
    return bool(states) and states[-1] == "pause"


async def respond_to(watch: Watch, address: str, event: dict[str, Any], task: str) -> int:
    """Perform an action until the robot has responded to it in full; the response's number.

    Robust to a loaded machine: if the link drops again (the action is ignored while paused, or the
    response is cut), wait for the resume and perform the action again; a behaviour that responds
    at the second call gets its second call."""
    for _ in range(8):
        while paused(watch):
            await asyncio.sleep(0.05)
        mark = watch.events[-1].seq
        await asyncio.to_thread(inject, address, event)
        decided = await watch.wait(after(mark, lambda e: e.topic == RECEIVER and e.data["kind"] in
                                         ("action", "ignored", "unrecognised")), WAIT_S)
        if decided.data["kind"] != "action" or not decided.data["responds"]:
            continue
        started = await watch.wait(after(decided.seq, receiver("response_started", task=task)), WAIT_S)
        number = started.data["response"]
        ended = await watch.wait(after(started.seq, lambda e: e.topic == RECEIVER and e.data.get("response") == number
                                       and e.data["kind"] in ("response_done", "response_interrupted")), WAIT_S)
        if ended.data["kind"] == "response_done":
            return int(number)
    raise AssertionError(f"the robot never responded in full to {event}")


class Fault:
    """Freeze the robot process (SIGSTOP/SIGCONT) or kill -9 it and start a new one on its port."""

    def __init__(self, how: str, robot: FakeRobotProcess) -> None:
        self.how, self.robot = how, robot

    def strike(self) -> None:
        assert self.robot.proc is not None
        if self.how == "freeze":
            os.kill(self.robot.proc.pid, signal.SIGSTOP)
        else:
            self.robot.proc.kill()
            self.robot.proc.wait(10)

    def release(self) -> None:
        assert self.robot.proc is not None
        if self.how == "freeze":
            os.kill(self.robot.proc.pid, signal.SIGCONT)
        elif self.robot.proc.poll() is not None:
            self.robot = FakeRobotProcess(self.robot.port, *NAO_LIKE).start()


def first(log: LogContents, predicate: Callable[[Event], bool], start: int = 0) -> int:
    return next(i for i, e in enumerate(log.events) if i >= start and predicate(e))


def receiver_kinds(log: LogContents, number: int) -> list[str]:
    return [d["kind"] for d in log.topic(RECEIVER) if d.get("response") == number]


def finished_virtual_log(options: Any, caplog: pytest.LogCaptureFixture, tmp_path: Path) -> Any:
    """Run the session in virtual time; it must finish cleanly; its log read back."""
    async def main() -> SessionResult:
        return await run_session(options)

    result = run_with_clock(main, virtual=True)
    assert result.outcome == "finished" and result.log_path is not None
    no_leftover_errors(caplog, tmp_path / "logs")
    return read_log(result.log_path)


def no_leftover_errors(caplog: pytest.LogCaptureFixture, logs: Path) -> None:
    gc.collect()        # a task that died with an unretrieved exception is reported when collected
    loud = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert not loud, loud
    assert not list(logs.glob("*.crash.txt")), "the session wrote a crash report"


@pytest.mark.parametrize("how", ["freeze", "kill"])
def test_a_receiver_session_pauses_through_a_robot_fault_mid_response_and_responds_again(
        tmp_path: Path, how: str, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR)
    fault = Fault(how, FakeRobotProcess(free_port(), *NAO_LIKE).start())
    watch, started = Watch(), {}
    # SNACK at 1 s (cut by the fault); the script's last line only keeps the robot running until the
    # test ends it (it would be unrecognised).
    script = [{"t": 1.0, **SNACK}, {"t": 600.0, "event": "word", "text": "keep the robot going"}]

    def on_start(parts: Any, runner: Any) -> None:
        parts.bus.subscribe(watch)
        started["runner"] = runner

    options = options_for(tmp_path, f"fake+{fault.robot.address}", "real", script, on_start)

    async def main() -> dict[str, Any]:
        running = asyncio.ensure_future(run_session(options))
        figures: dict[str, Any] = {}
        try:
            first_response = await watch.wait(receiver("response_started", task="SNACK"), WAIT_S)
            await watch.wait(after(first_response.seq, lambda e: e.topic == ROBOT_COMMAND and e.data["op"] == "say"))
            await asyncio.to_thread(fault.strike)
            try:
                await watch.wait(session("link_lost"), WAIT_S)
            finally:
                await asyncio.to_thread(fault.release)
            await watch.wait(session("resume"), WAIT_S)
            figures["name"] = await respond_to(watch, fault.robot.address, CALL, "NAME")
            figures["snack"] = await respond_to(watch, fault.robot.address, SNACK, "SNACK")
            assert started["runner"].wizard_input("end", source="test")
            done, _ = await asyncio.wait({running}, timeout=WAIT_S)
            assert done, "the session did not end"
            figures["result"] = running.result()
            figures["robot"] = await asyncio.to_thread(fault.robot.state)
            return figures
        finally:
            if not running.done():
                running.cancel()
                with contextlib.suppress(BaseException):
                    await running

    try:
        figures = run_with_clock(main, virtual=False)
    finally:
        fault.release()         # never leave a frozen process behind
        fault.robot.stop()
    result: SessionResult = figures["result"]
    assert result.outcome == "finished" and result.log_path is not None
    no_leftover_errors(caplog, tmp_path / "logs")
    log = read_log(result.log_path)
    assert not log.damaged
    events = log.events

    # The cut response: started, then interrupted with a reason naming the link — never done.
    assert receiver_kinds(log, 1) == ["response_started", "response_interrupted"]
    cut = events[first(log, receiver("response_interrupted", response=1))].data
    assert "link" in cut["reason"], cut
    say = next(c for c in log.topic(ROBOT_COMMAND) if c["op"] == "say")
    assert not [e for e in log.topic(ROBOT_EVENT) if e.get("id") == say["id"] and e["kind"] == "done"]
    # The session said why it paused; the link's loss and return are logged in order.
    started_at = first(log, receiver("response_started", response=1))
    lost = first(log, session("link_lost"))
    pause = first(log, session("pause"))
    assert started_at < lost and started_at < pause
    assert "robot link" in events[pause].data["reason"], events[pause].data
    restored = first(log, session("link_restored"), lost)
    resumed = first(log, session("resume"), restored)
    # Back: the robot is stopped first (Robot.events), then the session resumes and responds again.
    assert stops_first(log)[0]["kind"] == "done"
    stop_done = first(log, lambda e: e.topic == ROBOT_EVENT and e.data.get("op") == "stop"
                      and e.data["kind"] == "done", lost)
    assert stop_done < restored < resumed
    for number in (figures["name"], figures["snack"]):
        assert receiver_kinds(log, number) == ["response_started", "response_done"]
        assert first(log, receiver("response_started", response=number)) > resumed
    yes = [c for c in log.topic(ROBOT_COMMAND) if c["op"] == "say" and c["args"]["text"] == "Yes?"]
    assert yes, "RNA0 did not answer the call after the restoration"
    # Every exit path: the session's last robot command is the safe stop, confirmed; the robot
    # process itself is still and silent.
    commands = log.topic(ROBOT_COMMAND)
    assert commands[-1]["op"] == "stop"
    assert [e for e in log.topic(ROBOT_EVENT) if e.get("id") == commands[-1]["id"]][-1]["kind"] == "done"
    state = figures["robot"]
    assert state["still_and_silent"] and state["state"]["speaking"] is None and state["state"]["moving"] == []
    assert state["state"]["watchdog_stops"] == 0        # stopped by the runtime, not by its own watchdog


class FailingLink:
    """Fault injector on the in-process fake robot: its `count`-th `say` fails with RobotLinkError
    at once, before any link event (a command failing on a dead link before the loss is reported)."""

    def __init__(self, backend: Any, count: int = 1) -> None:
        self.execute, self.count, self.says = backend.execute, count, 0
        backend.execute = self

    async def __call__(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        if op == "say":
            self.says += 1
            if self.says == self.count:
                await asyncio.sleep(0.2)
                raise RobotLinkError("link to the robot dropped while it spoke")
        return await self.execute(op, args)


def test_a_response_command_failing_on_the_link_pauses_instead_of_killing_the_worker(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR)
    watch = Watch()

    def on_start(parts: Any, runner: Any) -> None:
        parts.bus.subscribe(watch)
        FailingLink(parts.robot.backend)

    script = [{"t": 1.0, **SNACK}, {"t": 10.0, **SNACK}, {"t": 20.0, **CALL}, {"t": 21.0, **CALL}]
    options = options_for(tmp_path, "fake", "virtual", script, on_start)

    log = finished_virtual_log(options, caplog, tmp_path)
    kinds = [(d["kind"], d.get("response")) for d in log.topic(RECEIVER) if d["kind"].startswith("response")]
    assert kinds[:2] == [("response_started", 1), ("response_interrupted", 1)]
    assert ("response_done", 1) not in kinds
    assert ("response_done", 2) in kinds and ("response_done", 3) in kinds     # the worker lives on
    cut = next(d for d in log.topic(RECEIVER) if d["kind"] == "response_interrupted")
    assert "robot link problem" in cut["reason"] and "dropped while it spoke" in cut["reason"]
    pauses = [d for d in log.topic(SESSION) if d["kind"] == "pause"]
    assert len(pauses) == 1 and "robot link problem" in pauses[0]["reason"]
    order = [d["kind"] for d in log.topic(SESSION) if d["kind"] in ("pause", "resume")]
    assert order == ["pause", "resume"]
    cut_at = first(log, receiver("response_interrupted", response=1))
    resume_at = first(log, session("resume"))
    assert cut_at < resume_at < first(log, receiver("response_started", response=2))
    assert log.topic(ROBOT_COMMAND)[-1]["op"] == "stop"


def test_a_robot_ended_during_a_fault_pause_leaves_the_robot_still_until_the_operator_resumes(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Two robots; robot 1's response fails on the link; the operator ends robot 1 while paused (the
    trainee codes), then resumes once robot 2 has started: nothing but stops is commanded while
    paused, and robot 2 responds after the resume."""
    caplog.set_level(logging.ERROR)
    watch = Watch()

    def on_start(parts: Any, runner: Any) -> None:
        parts.bus.subscribe(watch)
        FailingLink(parts.robot.backend)
        loop = asyncio.get_running_loop()

        class Operator:
            def on_event(self, event: Event) -> None:
                if event.topic == SESSION and event.data["kind"] == "pause":
                    loop.call_later(2.0, lambda: runner.wizard_input("end", source="test"))
                elif event.topic == RECEIVER and event.data["kind"] == "customisation" and \
                        event.data["customisation"] == 2:
                    loop.call_later(0.5, lambda: runner.wizard_input("resume", source="test"))

        parts.bus.subscribe(Operator())

    script = [{"t": 1.0, **SNACK}, {"t": 6.0, **CALL}, {"t": 7.0, **CALL}]
    options = options_for(tmp_path, "fake", "virtual", script, on_start)
    options.profile = f"{PROFILE};{PROFILE}"
    options.auto_resume = False                 # the operator is the test

    log = finished_virtual_log(options, caplog, tmp_path)
    events = log.events
    pause, resume = first(log, session("pause")), first(log, session("resume"))
    robot2 = first(log, receiver("customisation", customisation=2))
    assert pause < robot2 < resume
    held = [e.data["op"] for e in events[pause:resume] if e.topic == ROBOT_COMMAND]
    assert held and set(held) == {"stop"}, held       # still and silent while paused, across the robots
    ended = [e.data for e in events[pause:resume] if e.topic == "/wizard" and e.data["action"] == "end"]
    assert ended and ended[0]["accepted"]
    codings = [e for e in events[pause:resume] if e.topic == "/training" and e.data.get("kind") == "coding"]
    assert codings, "the trainee could not code robot 1 while the robot was paused"
    after_resume = [e.data["op"] for e in events[resume:] if e.topic == ROBOT_COMMAND]
    assert after_resume[:2] == ["look_at", "breathing"]          # the idle first
    done = [d for d in log.topic(RECEIVER) if d["kind"] == "response_done"]
    assert [d["customisation"] for d in done] and {d["customisation"] for d in done} == {2}
    assert {d["task"] for d in done} >= {"SNACK", "NAME"}
    assert log.topic(ROBOT_COMMAND)[-1]["op"] == "stop"
