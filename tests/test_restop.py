"""After a link loss, the robot is stopped again the moment the link is back, before anything else.

While the link is down the robot may go on speaking or moving out of reach; NAOqi has no
robot-side watchdog, so the fake robot process runs here with its watchdog out of the way
(`--watchdog 600`): only the runtime can stop it. The robot is frozen (SIGSTOP) while it speaks
a sentence of about 40 s, the heartbeat declares the link lost, SIGCONT brings it back, and a
follower that commands the robot the moment it hears `link_restored` (as a runner resuming at
once would) must find the stop sent first. Every check reads the MCAP log back with
`runtime.log.reader.read_log` and asks the robot itself (fake robot `state`, emulator state) whether
it is silent. The same through libqi against the NAOqi emulator, and through a whole session.

Also here (the other follow-up of the unconfirmed-stop work): a receiver scenario's `[phrases]`
are checked when the scenario is loaded, with the NAOqi backend's own check, so `validate` and a
fake-robot run refuse what a NAO session would.
"""
from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

from conftest import SCENARIOS, FakeRobotProcess, free_port, nao_session, nao_session_here
from runtime.core.clock import run_with_clock
from runtime.core.events import ROBOT_COMMAND, ROBOT_EVENT, SESSION, Event
from runtime.robots.fake import ZmqFakeRobot
from runtime.log.reader import LogContents, read_log
from runtime.robots.port import Robot, RobotLinkError
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions
from runtime.robots.factory import parse_robot
from runtime.session.run import SessionResult, run_session
from test_robot_stop import Watch, with_backend

pytestmark = pytest.mark.timeout(150)

LONG = "Once upon a time a little bird called Pip wanted to fly over the hills and far away. " * 7
NAO_LIKE = ("--watchdog", "600")   # no robot-side watchdog, like NAOqi: only the runtime stops it
WAIT_S = 45.0


@pytest.fixture
def nao_like_robot() -> Any:
    robot = FakeRobotProcess(free_port(), *NAO_LIKE).start()      # real durations: LONG takes ~40 s
    try:
        yield robot
    finally:
        robot.stop()


async def eventually(check: Callable[[], Awaitable[bool]], what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not await check():
        assert time.monotonic() < deadline, f"never: {what}"
        await asyncio.sleep(0.05)


class Resumer:
    """Reads `Robot.events()` as the session's follower does and commands the robot (look_at) the
    moment it hears the link is back; keeps each command's result or refusal."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.results: list[Any] = []

    async def run(self) -> None:
        async for event in self.robot.events():
            if event["kind"] == "link_restored":
                try:
                    self.results.append(await self.robot.look_at("front"))
                except RobotLinkError as exc:
                    self.results.append(exc)

    async def has(self, n: int) -> bool:
        return len(self.results) >= n


def freeze_while_speaking(pid: int, speaking: Callable[[], bool]) -> Callable[[Robot, Any], Awaitable[dict[str, Any]]]:
    """A test body: speak LONG, freeze the robot process until the link drops, let it go, wait
    for the follower's command after the restoration; say whether the robot still speaks then."""
    async def body(robot: Robot, backend: Any) -> dict[str, Any]:
        resumer = Resumer(robot)
        follower = asyncio.ensure_future(resumer.run())
        speech = asyncio.ensure_future(robot.say(LONG))

        async def is_speaking() -> bool:
            return await asyncio.to_thread(speaking)

        await eventually(is_speaking, "the robot speaks")
        os.kill(pid, signal.SIGSTOP)
        try:
            async with asyncio.timeout(WAIT_S):         # the heartbeat declares the link lost
                failure = (await asyncio.gather(speech, return_exceptions=True))[0]
        finally:
            os.kill(pid, signal.SIGCONT)
        await eventually(lambda: resumer.has(1), "a command after the link came back")
        follower.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await follower
        return {"failure": failure, "results": resumer.results, "speaking": await is_speaking()}

    return body


def stops_first(log: LogContents) -> list[dict[str, Any]]:
    """For every `link_restored` in the log: the next command is a stop, and nothing but stops is
    commanded until that stop's outcome. Returns those outcomes (one per restoration)."""
    events = log.events
    outcomes = []
    for i, event in enumerate(events):
        if event.topic != ROBOT_EVENT or event.data["kind"] != "link_restored":
            continue
        later = [(j, e.data) for j, e in enumerate(events) if j > i and e.topic == ROBOT_COMMAND]
        assert later, "nothing was sent after the link came back"
        first, command = later[0]
        assert command["op"] == "stop", f"{command['op']} was sent before the stop"
        k = next(k for k, e in enumerate(events) if k > first and e.topic == ROBOT_EVENT
                 and e.data.get("op") == "stop" and e.data.get("id") == command["id"])
        assert all(c["op"] == "stop" for j, c in later if j < k), "a command went out before the stop's outcome"
        outcomes.append(events[k].data)
    return outcomes


def kinds(log: LogContents, topic: str) -> list[str]:
    return [d["kind"] for d in log.topic(topic)]


# --- the facade over the fake robot process -------------------------------------------------------------

def test_a_robot_that_kept_speaking_through_an_outage_is_stopped_when_the_link_is_back(
        tmp_path: Path, nao_like_robot: FakeRobotProcess) -> None:
    pid = nao_like_robot.proc.pid          # type: ignore[union-attr]
    before = nao_like_robot.state()["state"]
    body = freeze_while_speaking(pid, lambda: nao_like_robot.state()["state"]["speaking"] is not None)
    result, log = with_backend(tmp_path, lambda: ZmqFakeRobot(nao_like_robot.address), body)
    after = nao_like_robot.state()["state"]
    assert not log.damaged
    assert isinstance(result["failure"], RobotLinkError)          # the say was cut off by the link loss
    # (Only the first restoration is pinned: on a loaded machine the link may drop again later.)
    assert [e for e in kinds(log, ROBOT_EVENT) if e.startswith("link")][:2] == ["link_lost", "link_restored"]
    assert stops_first(log)[0] == {"kind": "done", "op": "stop", "id": 2}
    assert result["results"][0]["status"] == "done"             # the follower's look_at, after the stop
    assert [c["op"] for c in log.topic(ROBOT_COMMAND)][:3] == ["say", "stop", "look_at"]
    # The robot itself: silent ~35 s before its sentence would have ended, stopped by the runtime
    # (its own watchdog never fired).
    assert not result["speaking"] and after["speaking"] is None
    assert after["safe_stops"] == before["safe_stops"] + 1 and after["watchdog_stops"] == before["watchdog_stops"]


class FreezeOnRestore:
    """Freezes the robot process again the first time `link_restored` is logged (before the stop)."""

    def __init__(self, pid: int) -> None:
        self.pid, self.done = pid, False

    def on_event(self, event: Event) -> None:
        if not self.done and event.topic == ROBOT_EVENT and event.data.get("kind") == "link_restored":
            self.done = True
            os.kill(self.pid, signal.SIGSTOP)


def test_until_a_stop_is_confirmed_after_an_outage_no_other_command_is_sent(
        tmp_path: Path, nao_like_robot: FakeRobotProcess) -> None:
    """The robot freezes again just as the link comes back: the stop goes unconfirmed, so the next
    command sends the stop again and is refused; once the link is back for good, stop, then go."""
    pid = nao_like_robot.proc.pid          # type: ignore[union-attr]

    async def body(robot: Robot, backend: Any) -> list[Any]:
        refreeze = FreezeOnRestore(pid)
        robot.bus.subscribe(refreeze)
        resumer = Resumer(robot)
        follower = asyncio.ensure_future(resumer.run())

        async def link(up: bool) -> bool:
            return backend.link_up is up

        try:
            for _ in range(2):
                os.kill(pid, signal.SIGSTOP)
                await eventually(lambda: link(False), "the heartbeat notices the frozen robot")
                os.kill(pid, signal.SIGCONT)
                await eventually(lambda: link(True), "the link comes back")
            await eventually(lambda: resumer.has(2), "the follower's second command")
        finally:
            os.kill(pid, signal.SIGCONT)
        follower.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await follower
        return resumer.results

    results, log = with_backend(tmp_path, lambda: ZmqFakeRobot(nao_like_robot.address), body)
    refused, went = results
    assert isinstance(refused, RobotLinkError) and "look_at not sent" in str(refused), refused
    assert went["status"] == "done"
    first, second = stops_first(log)[:2]
    assert first["kind"] == "unconfirmed" and second["kind"] == "done"
    ops = [c["op"] for c in log.topic(ROBOT_COMMAND)]
    assert ops[:4] == ["stop", "stop", "stop", "look_at"]      # the refused look_at was never sent
    stop_kinds = [d["kind"] for d in log.topic(ROBOT_EVENT) if d.get("op") == "stop"]
    assert stop_kinds[:3] == ["unconfirmed", "unconfirmed", "done"]
    said = [d["reason"] for d in log.topic(SESSION) if d["kind"] == "warning"]
    assert len(said) >= 2 and all("robot stop not confirmed" in w for w in said)
    assert nao_like_robot.state()["state"]["speaking"] is None


# --- a whole session (the follower the provider session and the receiver tasks share) -------------------

def test_a_session_stops_the_robot_before_it_resumes_after_a_frozen_link(
        tmp_path: Path, nao_like_robot: FakeRobotProcess) -> None:
    watch, started = Watch(), {}
    pid = nao_like_robot.proc.pid          # type: ignore[union-attr]

    def on_start(parts: Any, runner: Any) -> None:
        parts.bus.subscribe(watch)
        started["runner"] = runner

    options = SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), robot=parse_robot(f"fake+{nao_like_robot.address}"),
                             wizard="simulated", clock="real", log_dir=tmp_path, console=False, seed=3,
                             auto_resume=True, on_start=on_start)

    def command(op: str | None = None, after: int = 0) -> Callable[[Event], bool]:
        return lambda e: e.topic == ROBOT_COMMAND and e.seq > after and (op is None or e.data["op"] == op)

    async def main() -> SessionResult:
        session = asyncio.ensure_future(run_session(options))
        await watch.wait(command("say"))
        os.kill(pid, signal.SIGSTOP)
        try:
            await watch.wait(lambda e: e.topic == SESSION and e.data["kind"] == "link_lost")
        finally:
            os.kill(pid, signal.SIGCONT)
        restored = await watch.wait(lambda e: e.topic == ROBOT_EVENT and e.data["kind"] == "link_restored")
        await watch.wait(lambda e: command(after=restored.seq)(e) and e.data["op"] != "stop")  # resumed
        runner = started["runner"]
        assert runner.wizard_input("abort") and runner.wizard_input("confirm_abort")
        done, _ = await asyncio.wait({session}, timeout=WAIT_S)
        assert done, "the session did not end after the abort"
        return session.result()

    result = run_with_clock(main, virtual=False)
    assert result.outcome == "aborted" and result.log_path is not None
    log = read_log(result.log_path)
    assert not log.damaged
    outcome = stops_first(log)[0]      # one per restoration (the link may drop again on a loaded machine)
    assert outcome["kind"] == "done"
    # The runner heard of the link (and the wizard could resume) only once the stop was answered.
    stop_at = next(i for i, e in enumerate(log.events) if e.topic == ROBOT_EVENT and e.data == outcome)
    told = next(i for i, e in enumerate(log.events) if e.topic == SESSION and e.data["kind"] == "link_restored")
    resumed = next(i for i, e in enumerate(log.events) if e.topic == SESSION and e.data["kind"] == "resume")
    assert stop_at < told < resumed
    assert nao_like_robot.state()["state"]["speaking"] is None


# --- the NAOqi backend through libqi ---------------------------------------------------------------------

def test_a_nao_that_kept_speaking_through_an_outage_is_stopped_when_the_link_is_back(tmp_path: Path) -> None:
    pytest.importorskip("qi")
    from runtime.robots.naoqi import NaoqiRobot
    from tests.test_naoqi import Emulator

    emulator = Emulator(tmp_path / "calls.jsonl").start()
    try:
        assert emulator.proc is not None
        body = freeze_while_speaking(emulator.proc.pid, lambda: "speech" in emulator.control("state")["busy"])
        result, log = with_backend(tmp_path, lambda: NaoqiRobot.from_url(
            emulator.url, heartbeat_s=0.2, heartbeat_timeout_s=0.6, connect_timeout_s=1.0, backoff_s=(0.2, 0.5)),
            body)
        busy = emulator.control("state")["busy"]
        calls = emulator.calls()
    finally:
        emulator.stop()
    assert not log.damaged
    assert isinstance(result["failure"], RobotLinkError)
    assert stops_first(log)[0] == {"kind": "done", "op": "stop", "id": 2}
    assert result["results"][0]["status"] == "done"
    assert [c["op"] for c in log.topic(ROBOT_COMMAND)][:3] == ["say", "stop", "look_at"]
    # Silent ~35 s before the sentence would have ended: the emulated NAO got stopAll after the
    # reconnection (it has no watchdog and does not stop when a client goes away).
    assert not result["speaking"] and "speech" not in busy
    methods = [(c["service"], c["method"]) for c in calls]
    said = methods.index(("ALTextToSpeech", "say"))
    assert ("ALTextToSpeech", "stopAll") in methods[said:]


# --- phrases checked when a receiver scenario is loaded ----------------------------------------------------

def receiver_with(tmp_path: Path, phrases: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text('kind = "receiver"\n[session]\ntitle = "phrases"\n[phrases]\n' + phrases, encoding="utf-8")
    return path


@pytest.mark.parametrize("phrases, where, problem", [
    ('look = ["Look!", "look 42"]\n', "phrases.look[1]", "write numbers and symbols as the words people say"),
    ('snack = ["Which of these lovely little snacks on the table would you like?"]\n', "phrases.snack[0]",
     "too long for word spotting"),
    ('name = ["?!"]\n', "phrases", "needs words"),      # the scenario's own rule comes first
])
def test_validate_refuses_phrases_the_recogniser_cannot_take(tmp_path: Path, phrases: str, where: str,
                                                             problem: str) -> None:
    bad = receiver_with(tmp_path, phrases)
    proc = nao_session_here("validate", str(bad))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    [line] = proc.stderr.strip().splitlines()
    assert line.startswith(f"nao-session: error: {bad}: {where}") and problem in line, line
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_a_fake_robot_run_refuses_bad_phrases_before_it_starts(tmp_path: Path) -> None:
    bad = receiver_with(tmp_path, 'look_at_that = ["Look at that!", "snake_case"]\n')
    proc = nao_session("run", str(bad), "--robot", "fake", "--wizard", "simulated", "--clock", "virtual",
                       "--log-dir", str(tmp_path / "logs"), timeout=60)
    assert proc.returncode == 2, proc.stderr
    [line] = proc.stderr.strip().splitlines()
    assert f"{bad}: phrases.look_at_that[1]: 'snake_case'" in line and "symbols" in line
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").iterdir())    # no session began
    good = nao_session_here("validate", str(SCENARIOS / "receiver_training.toml"))
    assert good.returncode == 0 and ": ok" in good.stdout, good.stderr
