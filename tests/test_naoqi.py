"""The NAOqi backend, tested for real: libqi over a real socket to the NAOqi emulator process.

The main fixture runs one whole smoke session (`--wizard simulated`, real clock) against
`nao-session naoqi-emulator` in its own process, kills the emulator during the last task
instance, restarts it on the same port, and resumes through the runner as the wizard would.
The emulator's call records and the MCAP log are then read back and checked.
"""
from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

qi = pytest.importorskip("qi")

from behaviours.action_scales import ActionLevel, load_action_scales  # noqa: E402
from runtime.core.clock import run_with_clock  # noqa: E402
from runtime.core.events import ROBOT_COMMAND, ROBOT_EVENT, SESSION, TASK_PROGRESS, TASK_TRIAL, WIZARD, Event  # noqa: E402
from runtime.robots.perception import validate_perception  # noqa: E402
from runtime.core.errors import UserError  # noqa: E402
from runtime.robots.naoqi_emulator import read_calls, serve  # noqa: E402
from runtime.robots.vocabulary import FALLBACK_VOCABULARY, check_vocabulary  # noqa: E402
from runtime.robots.naoqi import (NaoqiRobot, sound_event,  # noqa: E402
                                 speech_text, word_event)
from runtime.log.reader import LogContents, read_log  # noqa: E402
from runtime.robots.port import RobotLinkError  # noqa: E402
from runtime.scenarios import load_scenario  # noqa: E402
from runtime.session.contracts import SessionOptions  # noqa: E402
from runtime.robots.factory import parse_robot  # noqa: E402
from runtime.session.run import SessionResult, run_session  # noqa: E402

from tests.conftest import CLI, REPO, SCENARIOS, free_port, nao_session  # noqa: E402

pytestmark = pytest.mark.naoqi
SMOKE = SCENARIOS / "smoke.toml"
RECEIVER = SCENARIOS / "receiver_training.toml"
# With this seed and simulated child the assessment alone runs every level of both tasks (checked
# against virtual-time runs), all before the outage, which comes in the last task instance.
SEED, SIM_CHILD = 9, {"JATT": 4, "NAME": 2}
WAIT_S = 30.0


class Emulator:
    """`nao-session naoqi-emulator` in its own process."""

    def __init__(self, record: Path, port: int = 0, *extra: str) -> None:
        self.record, self.port, self.extra = record, port, extra
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> "Emulator":
        self.proc = subprocess.Popen([*CLI, "naoqi-emulator", "--listen", f"tcp://127.0.0.1:{self.port}",
                                      "--record", str(self.record), *self.extra], cwd=REPO, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert self.proc.stdout is not None
        for line in self.proc.stdout:       # libqi may print its own lines first
            if "listening on" in line:
                self.port = int(line.rsplit(":", 1)[1])
                return self
        raise AssertionError(f"emulator did not start: {self.proc.stderr.read() if self.proc.stderr else ''}")

    @property
    def url(self) -> str:
        return f"naoqi://127.0.0.1:{self.port}"

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, sig)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def control(self, method: str, *args: Any) -> Any:
        """Call the emulator's control service (NaoEmulator) from a separate qi client."""
        session = qi.Session()
        session.connect(f"tcp://127.0.0.1:{self.port}")
        try:
            return getattr(session.service("NaoEmulator"), method)(*args)
        finally:
            session.close()

    def calls(self) -> list[dict[str, Any]]:
        return read_calls(self.record)


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[Emulator]:
    emu = Emulator(tmp_path / "calls.jsonl").start()
    yield emu
    emu.stop()


# --- one whole session with an outage ---------------------------------------------------------------

@dataclass
class SessionRun:
    result: SessionResult
    log: LogContents
    calls_before: list[dict[str, Any]]
    calls_after: list[dict[str, Any]]
    resume_while_down: bool = True
    resume_after: bool = False
    touch_after_restart: dict[str, Any] = field(default_factory=dict)

    @property
    def calls(self) -> list[dict[str, Any]]:
        return sorted(self.calls_before + self.calls_after, key=lambda c: c["t"])


class Watch:
    """A bus subscriber that keeps every event, so a test can wait for one without racing it."""

    def __init__(self) -> None:
        self.events: list[Event] = []

    def on_event(self, event: Event) -> None:
        self.events.append(event)

    def mark(self) -> int:
        return len(self.events)

    async def wait(self, predicate: Callable[[Event], bool], after: int = 0, timeout: float = WAIT_S) -> Event:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = next((e for e in self.events[after:] if predicate(e)), None)
            if found is not None:
                return found
            await asyncio.sleep(0.02)
        raise AssertionError(f"no matching event within {timeout} s")


def _is_last_instance_trial(event: Event) -> bool:
    d = event.data
    return event.topic == TASK_PROGRESS and d.get("kind") == "trial_started" and d.get("phase") == "main" \
        and d.get("task") == "NAME" and d.get("index") == 2


def _session_kind(kind: str) -> Callable[[Event], bool]:
    return lambda e: e.topic == SESSION and e.data.get("kind") == kind


async def _drive_outage(watch: Watch, runner: Any, first: Emulator, second: Emulator, run: dict[str, Any]) -> None:
    """Kill the emulator mid-trial, restart it, check perception, then resume as the wizard."""
    await watch.wait(_is_last_instance_trial, timeout=120)
    await asyncio.sleep(0.3)                       # the robot is acting: gaze or speech under way
    mark = watch.mark()
    first.kill()
    await watch.wait(_session_kind("pause"), mark)
    await asyncio.sleep(0.2)
    run["resume_while_down"] = runner.wizard_input("resume")
    await asyncio.sleep(0.5)
    await asyncio.to_thread(second.start)
    await watch.wait(_session_kind("link_restored"), mark)
    mark = watch.mark()
    await asyncio.to_thread(second.control, "touch", "head_rear")
    run["touch"] = (await watch.wait(lambda e: e.topic == ROBOT_EVENT and e.data.get("kind") == "touch", mark)).data
    run["resume_after"] = runner.wizard_input("resume")


def _run_with_outage(tmp: Path) -> SessionRun:
    port = free_port()
    first = Emulator(tmp / "calls-before.jsonl", port).start()
    second = Emulator(tmp / "calls-after.jsonl", port)
    watch = Watch()
    started: dict[str, Any] = {}
    run: dict[str, Any] = {}

    def on_start(parts: Any, runner: Any) -> None:
        parts.bus.subscribe(watch)
        started["runner"] = runner

    options = SessionOptions(program=load_scenario(SMOKE), robot=parse_robot(first.url), wizard="simulated",
                             sim_child=SIM_CHILD, seed=SEED, clock="real", log_dir=tmp, console=False,
                             on_start=on_start)

    async def main() -> SessionResult:
        session = asyncio.ensure_future(run_session(options))
        while "runner" not in started and not session.done():
            await asyncio.sleep(0.01)
        driver = asyncio.ensure_future(_drive_outage(watch, started.get("runner"), first, second, run))
        done, _ = await asyncio.wait({session, driver}, return_when=asyncio.FIRST_COMPLETED)
        if driver not in done:
            driver.cancel()
            raise AssertionError(f"the session ended before the outage was driven: {session.result().outcome}")
        if driver.exception() is not None:
            session.cancel()
            await asyncio.gather(session, return_exceptions=True)
            raise driver.exception()  # type: ignore[misc]
        return await session

    try:
        result = run_with_clock(main, virtual=False)
    finally:
        first.kill()
        second.stop()
    assert result.log_path is not None
    return SessionRun(result, read_log(result.log_path), first.calls(), second.calls(),
                      resume_while_down=run["resume_while_down"], resume_after=run["resume_after"],
                      touch_after_restart=run["touch"])


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> SessionRun:
    return _run_with_outage(tmp_path_factory.mktemp("naoqi-session"))


# --- what each level of table 2.1 must send to the robot ------------------------------------------

def classify(call: dict[str, Any]) -> tuple[Any, ...]:
    """What a recorded call does, in the terms of the action scales."""
    service, method, args = call["service"], call["method"], call["args"]
    if (service, method) == ("ALMotion", "angleInterpolation"):
        names, angles = args[0], args[1]
        if names == ["HeadYaw", "HeadPitch"]:
            return ("gaze", round(angles[0], 3))
        side, first_pitch = names[0][0], angles[0][0]
        if first_pitch < -0.5:          # the arm raised above the shoulder
            return ("wave", side)
        return ("point", side, round(angles[1][0], 3))
    if (service, method) == ("ALTextToSpeech", "say"):
        return ("say", args[0])
    if (service, method) == ("ALLeds", "fadeListRGB"):
        return ("blink", args[0])
    return (f"{service}.{method}",)


def expected_calls(spec: ActionLevel, screen: str, calibration: Any, speed: float) -> list[tuple[Any, ...]]:
    """The calls a level needs, in order: the gaze shift, then the elements started together."""
    def yaw(place: str) -> float:
        return round(math.radians(getattr(calibration, place).yaw), 3)

    where = {"target_screen": f"screen_{screen}", "child": "child"}
    out: list[tuple[Any, ...]] = [("gaze", yaw(where[spec.gaze or "child"]))]
    if spec.say:
        out.append(("say", speech_text(spec.say.format(name="friend"), speed)))
    if spec.point:
        side = "L" if screen == "left" else "R"       # the arm on the screen's side
        out.append(("point", side, yaw(where[spec.point])))
    if spec.lights:
        out += [("blink", "FaceLeds"), ("blink", "ChestLeds")]
    if spec.wave:
        out.append(("wave", "R"))
    return out


def action_window(log: LogContents, started: Event) -> tuple[float, float]:
    """Wall-clock span of one trial's action: its gaze command and the commands started with it."""
    events = log.events
    i = events.index(started)
    commands = [e for e in events[i:] if e.topic == ROBOT_COMMAND]
    gaze = commands[0]
    assert gaze.data["op"] == "look_at", gaze.data
    ids = [gaze.data["id"]]
    for cmd in commands[1:]:
        if cmd.data["id"] != ids[-1] + 1 or cmd.data["op"] not in ("say", "point", "leds", "wave"):
            break
        ids.append(cmd.data["id"])
    ends = [e.wall for e in events[i:] if e.topic == ROBOT_EVENT and e.data.get("id") in ids and e.data.get("op")]
    assert len(ends) == len(ids), f"every command of the action must finish: {ids}"
    return started.wall, max(ends)


def trials_with_start(log: LogContents) -> list[tuple[Event, dict[str, Any]]]:
    starts = [e for e in log.events if e.topic == TASK_PROGRESS and e.data.get("kind") == "trial_started"]
    trials = log.topic(TASK_TRIAL)
    assert len(starts) == len(trials)
    return list(zip(starts, trials))


def test_session_finishes_against_the_emulator(smoke_run: SessionRun) -> None:
    assert smoke_run.result.outcome == "finished"
    assert smoke_run.log.session["robot_backend"] == "naoqi"
    assert smoke_run.log.topic(SESSION)[-1] == {"kind": "end", "outcome": "finished"}


def test_every_executed_level_sends_its_calls_in_order(smoke_run: SessionRun) -> None:
    scales = load_action_scales()
    scenario = load_scenario(SMOKE).scenario
    calls, checked = smoke_run.calls, set()
    for started, trial in trials_with_start(smoke_run.log):
        if trial["outcome"] == "aborted":       # cut by the outage; its re-run is checked instead
            continue
        begin, end = action_window(smoke_run.log, started)
        window = [c for c in calls if begin <= c["t"] <= end + 0.05]
        sent = [classify(c) for c in window]
        want = expected_calls(scales[trial["task"]].levels[trial["level"]], trial["screen"], scenario.calibration,
                              scenario.session.speech_speed)
        where = f"{trial['task']} level {trial['level']} ({trial['phase']} #{trial['index']})"
        # The gaze shift first; the other elements start together once the robot has looked
        # (action_scales.toml), so their relative order on the wire is not part of the contract.
        assert sent[:1] == want[:1] and sorted(sent[1:]) == sorted(want[1:]), where
        gaze_over = window[0]["t"] + window[0]["args"][2][0]
        assert all(c["t"] >= gaze_over - 0.02 for c in window[1:]), where
        checked.add((trial["task"], trial["level"]))
    assert checked == {(task, level) for task in ("JATT", "NAME") for level in (1, 2, 3, 4)}


def test_primitives_complete_when_the_robot_has_finished(smoke_run: SessionRun) -> None:
    """A trial's timeout starts when the emulator's simulated motion and speech are over."""
    calls = smoke_run.calls
    waves = [c for c in calls if classify(c) == ("wave", "R")]
    done_waves = [e for e in smoke_run.log.events if e.topic == ROBOT_EVENT and e.data.get("op") == "wave"
                  and e.data.get("kind") == "done"]
    assert waves and len(done_waves) == len(waves)
    for call in waves:
        finished = [e.wall for e in done_waves if e.wall > call["t"]]
        assert finished and finished[0] - call["t"] >= 2.2 - 0.05   # WAVE keyframes end at 2.2 s


def test_link_loss_pauses_and_resumes_at_the_interrupted_trial(smoke_run: SessionRun) -> None:
    log = smoke_run.log
    kinds = [(e["kind"], e.get("reason", "")) for e in log.topic(SESSION)]
    names = [k for k, _ in kinds]
    lost, pause, restored, resume = (names.index(k) for k in ("link_lost", "pause", "link_restored", "resume"))
    # Either detection may come first: the heartbeat's link_lost (which pauses), or a command that
    # failed on the dead link (RobotLinkError pauses at once, link_lost follows); both precede the rest.
    assert max(lost, pause) < restored < resume
    assert "link" in kinds[pause][1] and "naoqi://127.0.0.1" in kinds[pause][1]
    assert not smoke_run.resume_while_down and smoke_run.resume_after
    refused = [w for w in log.topic(WIZARD) if w["action"] == "resume" and not w["accepted"]]
    assert refused and "link" in refused[0]["reason"]
    trials = [t for t in log.topic(TASK_TRIAL) if t["phase"] == "main" and t["task"] == "NAME" and t["index"] == 2]
    aborted = [t for t in trials if t["outcome"] == "aborted"]
    assert len(aborted) == 1
    rerun = trials[trials.index(aborted[0]) + 1]
    assert (rerun["trial"], rerun["level"]) == (aborted[0]["trial"], aborted[0]["level"])


def test_reconnect_sets_the_robot_up_again_and_reconnects_signals(smoke_run: SessionRun) -> None:
    after = [(c["service"], c["method"], c["args"]) for c in smoke_run.calls_after]
    assert after[0] == ("ALAutonomousLife", "setState", ["disabled"])
    assert ("ALMotion", "wakeUp", []) in after
    subscribed = {c[2][0] for c in after if c[:2] == ("ALMemory", "subscriber")}
    assert {"FrontTactilTouched", "MiddleTactilTouched", "RearTactilTouched", "WordRecognized",
            "ALSoundLocalization/SoundLocated"} <= subscribed
    assert ("ALSpeechRecognition", "subscribe", ["nao_session"]) in after
    assert smoke_run.touch_after_restart == {"kind": "touch", "sensor": "head_rear"}
    restored = next(e for e in smoke_run.log.topic(ROBOT_EVENT) if e["kind"] == "link_restored")
    assert restored["address"].startswith("naoqi://127.0.0.1:")


def test_stiffness_is_never_removed_and_the_session_ends_still(smoke_run: SessionRun) -> None:
    for calls in (smoke_run.calls_before, smoke_run.calls_after):
        methods = [(c["service"], c["method"]) for c in calls]
        assert ("ALMotion", "rest") not in methods and ("ALMotion", "setStiffnesses") not in methods
        first_action = next(i for i, m in enumerate(methods) if m in (("ALTextToSpeech", "say"),
                                                                       ("ALMotion", "angleInterpolation")))
        assert methods.index(("ALAutonomousLife", "setState")) < first_action
    tail = [(c["service"], c["method"]) for c in smoke_run.calls_after]
    last_action = max(i for i, m in enumerate(tail) if m in (("ALTextToSpeech", "say"),
                                                              ("ALMotion", "angleInterpolation")))
    stops = tail[last_action + 1:]
    assert ("ALTextToSpeech", "stopAll") in stops and ("ALMotion", "killTasksUsingResources") in stops
    assert ("ALSpeechRecognition", "unsubscribe") in stops


# --- the backend on its own ---------------------------------------------------------------------------

def _with_robot(url: str, body: Callable[[NaoqiRobot], Any], **options: Any) -> Any:
    async def main() -> Any:
        robot = NaoqiRobot.from_url(url, **options)
        await robot.connect()
        try:
            return await body(robot)
        finally:
            await robot.close()

    return run_with_clock(main, virtual=False)


async def _next_event(robot: NaoqiRobot, kind: str, timeout: float = 10.0) -> dict[str, Any]:
    async def scan() -> dict[str, Any]:
        async for event in robot.events():
            if event["kind"] == kind:
                return event
        raise AssertionError("events() ended")

    return await asyncio.wait_for(scan(), timeout)


async def _collect(robot: NaoqiRobot, kinds: tuple[str, ...], timeout: float) -> list[dict[str, Any]]:
    """The first event of each kind, in that order."""
    async def scan() -> list[dict[str, Any]]:
        found: list[dict[str, Any]] = []
        async for event in robot.events():
            if event["kind"] == kinds[len(found)]:
                found.append(event)
                if len(found) == len(kinds):
                    return found
        raise AssertionError("events() ended")

    return await asyncio.wait_for(scan(), timeout)


def test_perception_events_have_the_fake_robot_shapes(emulator: Emulator) -> None:
    async def body(robot: NaoqiRobot) -> list[dict[str, Any]]:
        got = []
        for kind, method, args in (("touch", "touch", ("head_front",)), ("sound", "sound", (40.0, 0.6)),
                                   ("word", "word", ("look at that", 0.7))):
            waiting = asyncio.ensure_future(_next_event(robot, kind))
            await asyncio.sleep(0)
            assert await asyncio.to_thread(emulator.control, method, *args)
            got.append(await waiting)
        # Not in the vocabulary: the emulated engine does not hear it.
        assert not await asyncio.to_thread(emulator.control, "word", "banana", 0.9)
        return got

    touch, sound, word = _with_robot(emulator.url, body)
    assert touch == {"kind": "touch", "sensor": "head_front"}
    assert sound["azimuth_deg"] == pytest.approx(40.0, abs=0.01) and sound["energy"] == pytest.approx(0.6)
    assert word == {"kind": "word", "text": "look at that", "confidence": pytest.approx(0.7), "azimuth_deg": 40.0}
    for event in (touch, sound, word):
        assert validate_perception(event) == event


def test_safe_stop_interrupts_speech_and_motion_and_keeps_stiffness(emulator: Emulator) -> None:
    async def body(robot: NaoqiRobot) -> tuple[list[dict[str, Any]], float, dict[str, Any]]:
        await robot.execute("posture", {"name": "Stand"})
        say = asyncio.ensure_future(robot.execute("say", {"text": "Once upon a time there was a very long story " * 3}))
        point = asyncio.ensure_future(robot.execute("point", {"target": "screen_right", "hold_s": 5.0}))
        await asyncio.sleep(0.4)
        started = time.monotonic()
        stopped = await robot.safe_stop()
        results = await asyncio.wait_for(asyncio.gather(say, point), 3.0)
        return list(results), time.monotonic() - started, stopped

    results, took, stopped = _with_robot(emulator.url, body)
    assert stopped == {"status": "done"}        # the robot answered every stop call
    assert [r["status"] for r in results] == ["interrupted", "interrupted"]
    assert took < 2.0       # the say alone was planned for about 10 s, the point for 6 s
    methods = [(c["service"], c["method"]) for c in emulator.calls()]
    assert ("ALTextToSpeech", "stopAll") in methods and ("ALMotion", "killTasksUsingResources") in methods
    assert ("ALMotion", "rest") not in methods and ("ALMotion", "setStiffnesses") not in methods
    assert emulator.control("state")["posture"] == "Stand"


@pytest.mark.timeout(90)
def test_frozen_robot_is_detected_by_heartbeat_and_reconnected(emulator: Emulator) -> None:
    async def body(robot: NaoqiRobot) -> tuple[dict[str, Any], BaseException | None, dict[str, Any], dict[str, Any]]:
        say = asyncio.ensure_future(robot.execute("say", {"text": "I am telling you a long story now " * 2}))
        await asyncio.sleep(0.2)
        events = asyncio.ensure_future(_collect(robot, ("link_lost", "link_restored"), 30.0))
        await asyncio.sleep(0.05)
        emulator.signal(signal.SIGSTOP)     # frozen: the TCP connection stays open, nothing answers
        try:
            failure = (await asyncio.gather(say, return_exceptions=True))[0]
            await asyncio.sleep(1.0)        # a reconnect attempt or two hits the frozen robot
        finally:
            emulator.signal(signal.SIGCONT)
        lost_event, restored_event = await events
        after = await robot.execute("look_at", {"target": "therapist"})
        return lost_event, failure if isinstance(failure, BaseException) else None, restored_event, after

    lost, failure, restored, after = _with_robot(emulator.url, body, heartbeat_s=0.2, heartbeat_timeout_s=0.6,
                                                 connect_timeout_s=1.0, backoff_s=(0.2, 0.5))
    assert lost["address"] == emulator.url and "heartbeat" in lost["reason"]
    assert isinstance(failure, RobotLinkError)
    assert restored["kind"] == "link_restored" and after["status"] == "done"


@pytest.mark.timeout(30)
def test_a_cancelled_call_stays_cancelled_when_its_answer_arrives_in_the_same_moment() -> None:
    """close() cancels the heartbeat; a ping answered in that same loop iteration must not undo it.

    `asyncio.wait_for` (Python 3.11) returned the answer instead of raising CancelledError, so the
    heartbeat went on pinging and close() awaited it forever (the frozen-robot test hung 1 run in
    N). A real libqi promise answers on a libqi thread; the loop is held until that answer is
    queued, then the call is cancelled before the loop runs the queued answer.
    """
    async def main() -> tuple[bool, bool]:
        robot = NaoqiRobot("127.0.0.1")
        robot._loop = asyncio.get_running_loop()
        promise = qi.Promise()
        call = asyncio.ensure_future(robot._await(promise.future(), 5.0, "ALMemory.ping"))
        await asyncio.sleep(0.05)          # the call waits for its answer
        promise.setValue(True)
        time.sleep(0.3)                    # blocking on purpose: libqi's thread queues the answer first
        call.cancel()
        await asyncio.wait({call}, timeout=5.0)
        del promise
        return call.done(), call.cancelled()

    done, cancelled = run_with_clock(main, virtual=False)
    assert done and cancelled


def test_a_killed_robot_fails_the_running_command_and_safe_stop_does_not_raise(emulator: Emulator) -> None:
    async def body(robot: NaoqiRobot) -> tuple[BaseException | None, float, dict[str, Any]]:
        say = asyncio.ensure_future(robot.execute("say", {"text": "This sentence will never be finished " * 2}))
        await asyncio.sleep(0.3)
        emulator.kill()
        failure = (await asyncio.gather(say, return_exceptions=True))[0]
        started = time.monotonic()
        stopped = await robot.safe_stop()
        with pytest.raises(RobotLinkError, match="down"):
            await robot.execute("say", {"text": "hello"})
        return failure if isinstance(failure, BaseException) else None, time.monotonic() - started, stopped

    failure, took, stopped = _with_robot(emulator.url, body)
    assert isinstance(failure, RobotLinkError) and "naoqi://127.0.0.1" in str(failure)
    assert took < 0.5
    # The stop could not reach the robot, and the backend says so (the facade logs it as such).
    assert stopped == {"status": "unconfirmed", "reason": f"link to the NAO at {emulator.url} is down"}


# --- the speech-recognition vocabulary comes from the scenario -------------------------------------------

RECEIVER_PHRASES = """
name = ["NAO!", "Hey, robot!"]
look = ["Look over there!"]
look_at_that = ["Look at THAT!"]
snack = ["Which treat do you want?", "Don't you want a treat?"]
"""
RECEIVER_VOCABULARY = ["nao", "hey robot", "look over there", "look at that", "which treat do you want",
                       "don't you want a treat"]


def receiver_scenario(tmp_path: Path, phrases: str, name: str = "receiver.toml") -> Path:
    path = tmp_path / name
    path.write_text('kind = "receiver"\n[session]\ntitle = "vocabulary check"\n[phrases]\n' + phrases,
                    encoding="utf-8")
    return path


def test_the_recogniser_listens_for_the_scenario_phrases(emulator: Emulator, tmp_path: Path) -> None:
    """Built the way a session builds it, the backend sets the scenario's phrases on the emulated
    NAO through libqi; a phrase said there comes back as the scenario's action of table 5.1."""
    from runtime.receiver.brain import Recogniser
    from runtime.session.run import open_robot

    program = load_scenario(receiver_scenario(tmp_path, RECEIVER_PHRASES))
    backend = open_robot(SessionOptions(program=program, robot=parse_robot(emulator.url)))
    assert isinstance(backend, NaoqiRobot)

    async def main() -> tuple[dict[str, Any], dict[str, Any], bool, bool]:
        await backend.connect()
        try:
            state = await asyncio.to_thread(emulator.control, "state")
            waiting = asyncio.ensure_future(_next_event(backend, "word"))
            await asyncio.sleep(0)
            assert await asyncio.to_thread(emulator.control, "word", "don't you want a treat", 0.8)
            word = await waiting
            # The study's default phrase is not in this scenario, so the engine does not spot it.
            default_heard = await asyncio.to_thread(emulator.control, "word", "which snack do you like", 0.9)
            hey_heard = await asyncio.to_thread(emulator.control, "word", "hey robot", 0.9)
            return state, word, default_heard, hey_heard
        finally:
            await backend.close()

    state, word, default_heard, hey_heard = run_with_clock(main, virtual=False)
    asr = [(c["method"], c["args"]) for c in emulator.calls() if c["service"] == "ALSpeechRecognition"]
    assert ("setVocabulary", [RECEIVER_VOCABULARY, True]) in asr
    methods = [m for m, _ in asr]
    assert methods.index("pause") < methods.index("setVocabulary") < methods.index("subscribe")
    assert asr[methods.index("setVocabulary") + 1:][-1] != ("pause", [True])      # left listening
    assert state["vocabulary"] == RECEIVER_VOCABULARY and state["asr_subscribers"] == ["nao_session"]
    assert word["text"] == "don't you want a treat" and not default_heard and hey_heard
    perceived, _ = Recogniser(program).recognise(word)
    assert perceived is not None and (perceived.action, perceived.task) == ("snack", "SNACK")


def test_scenarios_without_phrases_use_the_fallback_vocabulary(smoke_run: SessionRun) -> None:
    from runtime.session.run import open_robot

    backend = open_robot(SessionOptions(program=load_scenario(SMOKE), robot=parse_robot("naoqi://127.0.0.1:1")))
    assert backend.vocabulary == list(FALLBACK_VOCABULARY)      # type: ignore[attr-defined]
    sent = [c["args"] for c in smoke_run.calls_before if (c["service"], c["method"]) ==
            ("ALSpeechRecognition", "setVocabulary")]
    assert sent == [[list(FALLBACK_VOCABULARY), True]]
    trained = open_robot(SessionOptions(program=load_scenario(RECEIVER), robot=parse_robot("naoqi://127.0.0.1:1")))
    assert trained.vocabulary == list(FALLBACK_VOCABULARY)      # type: ignore[attr-defined]  # its phrases are table 5.1's


@pytest.mark.parametrize("phrases, where, problem", [
    ('name = ["NAO!"]\nlook = ["Look!", "look 42"]\n', "phrases.look[1]", "numbers"),
    ('snack = ["Which of these lovely little snacks on the table would you like?"]\n', "phrases.snack[0]",
     "too long"),
    ('look_at_that = ["Look at that!", "snake_case"]\n', "phrases.look_at_that[1]", "symbols"),
])
def test_an_absurd_vocabulary_is_a_user_error_naming_file_and_place(tmp_path: Path, phrases: str, where: str,
                                                                    problem: str) -> None:
    from runtime.session.run import open_robot

    path = receiver_scenario(tmp_path, phrases)
    with pytest.raises(UserError, match=problem) as error:
        open_robot(SessionOptions(program=load_scenario(path), robot=parse_robot("naoqi://127.0.0.1:1")))
    assert (error.value.file, error.value.where) == (str(path), where)


def test_an_empty_or_absurd_vocabulary_stops_the_run_before_connecting(tmp_path: Path) -> None:
    port = free_port()        # nothing listens there: the vocabulary is refused before any connection
    bad = receiver_scenario(tmp_path, 'name = ["NAO!"]\nlook = ["Look!", "look 42"]\n', "bad.toml")
    proc = nao_session("run", str(bad), "--wizard", "simulated", "--robot", f"naoqi://127.0.0.1:{port}",
                       "--log-dir", str(tmp_path), timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"{bad}: phrases.look[1]:" in proc.stderr and "Traceback" not in proc.stderr
    assert "cannot reach" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    empty = receiver_scenario(tmp_path, 'name = []\n', "empty.toml")
    with pytest.raises(UserError) as error:
        load_scenario(empty)
    assert error.value.file == str(empty) and error.value.where is not None and "name" in error.value.where
    with pytest.raises(UserError, match="empty") as nothing:
        check_vocabulary([], file=empty)
    assert nothing.value.file == str(empty) and nothing.value.where == "phrases"


# --- errors the user sees --------------------------------------------------------------------------------

def test_unreachable_robot_is_one_clear_error(tmp_path: Path) -> None:
    port = free_port()
    proc = nao_session("run", str(SMOKE), "--wizard", "simulated", "--robot", f"naoqi://127.0.0.1:{port}",
                       "--log-dir", str(tmp_path), timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"naoqi://127.0.0.1:{port}" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_bad_robot_address_is_a_user_error(tmp_path: Path) -> None:
    proc = nao_session("run", str(SMOKE), "--wizard", "simulated", "--robot", "naoqi://127.0.0.1:notaport",
                       "--log-dir", str(tmp_path))
    assert proc.returncode == 2 and "--robot" in proc.stderr and "Traceback" not in proc.stderr
    for url in ("naoqi://", "naoqi://:9559", "naoqi://host:70000", "naoqi://host/path", "naoqi://host?x=1"):
        with pytest.raises(UserError, match="naoqi://HOST"):
            NaoqiRobot.from_url(url)
    assert (NaoqiRobot.from_url("naoqi://nao.local").url, NaoqiRobot.from_url("naoqi://10.0.0.2:9600").url) == \
        ("tcp://nao.local:9559", "tcp://10.0.0.2:9600")


def test_emulator_refuses_a_busy_port_and_bad_options(emulator: Emulator, tmp_path: Path) -> None:
    busy = nao_session("naoqi-emulator", "--listen", f"tcp://127.0.0.1:{emulator.port}", timeout=30)
    assert busy.returncode == 2 and "cannot listen" in busy.stderr and "Traceback" not in busy.stderr
    with pytest.raises(UserError, match="tcp://HOST:PORT") as bad:
        serve("udp://nowhere", None)
    assert bad.value.where == "--listen"
    with pytest.raises(UserError, match="cannot write") as unwritable:
        serve("tcp://127.0.0.1:0", tmp_path / "missing" / "calls.jsonl")
    assert unwritable.value.where == "--record"


def test_emulator_stops_cleanly_on_sigterm(emulator: Emulator) -> None:
    assert emulator.stop() == 0


# --- NAOqi value formats ---------------------------------------------------------------------------------

def test_naoqi_value_formats() -> None:
    assert word_event(["<...> nao <...>", 0.52]) == {"kind": "word", "text": "nao", "confidence": 0.52}
    assert word_event(["", -3.0]) is None and word_event("nao") is None
    assert sound_event([[1, 2], [math.radians(-30), 0.1, 0.9, 0.4], [0] * 6, [0] * 6]) == \
        {"kind": "sound", "azimuth_deg": -30.0, "energy": 0.4}
    assert sound_event([[1, 2], [0.0, 0.1, 0.7]]) == {"kind": "sound", "azimuth_deg": 0.0, "energy": 0.7}
    assert speech_text("Look!", 100) == "Look!"
    assert speech_text("a\\vol=0\\b", 150) == "\\rspd=150\\a vol=0 b"
