"""The fake robot as its own process on a real socket: protocol, whole sessions, safe stop."""
from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import zmq

from conftest import CLI, REPO, SCENARIOS, FakeRobotProcess, free_port, nao_session, wait_until
from runtime.robots.fake import speech_duration
from runtime.log.reader import read_log


class RawClient:
    """A bare DEALER speaking the documented JSON protocol (docs/fake-robot-protocol.md)."""

    def __init__(self, address: str) -> None:
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVTIMEO, 5000)
        self.sock.connect(address)

    def send(self, message: dict | bytes) -> None:
        self.sock.send(message if isinstance(message, bytes) else json.dumps(message).encode())

    def expect(self, kind: str) -> dict:
        while True:
            message = json.loads(self.sock.recv())
            if message.get("type") == kind:
                return message

    def close(self) -> None:
        self.sock.close(0)
        self.ctx.term()


@pytest.fixture
def client(fake_robot: FakeRobotProcess):  # type: ignore[no-untyped-def]
    c = RawClient(fake_robot.address)
    yield c
    c.close()


def test_hello_command_reply_and_state(client: RawClient) -> None:
    client.send({"type": "hello", "role": "controller"})
    welcome = client.expect("welcome")
    assert welcome["robot"] == "fake" and welcome["protocol"] == 1 and welcome["state"]["posture"] == "Stand"
    text = "Hello, look at that!"
    started = time.monotonic()
    client.send({"type": "command", "id": 7, "op": "say", "args": {"text": text}})
    reply = client.expect("reply")
    elapsed = time.monotonic() - started
    assert reply["id"] == 7 and reply["status"] == "done"
    assert reply["duration"] == pytest.approx(speech_duration(text))  # reported unscaled duration
    assert elapsed >= speech_duration(text) * 0.25 * 0.9  # --time-scale 0.25: really waited
    client.send({"type": "command", "id": 8, "op": "look_at", "args": {"target": "screen_left"}})
    client.expect("reply")
    client.send({"type": "state"})
    state = client.expect("state")
    assert state["state"]["gaze_target"] == "screen_left" and state["state"]["head_yaw_deg"] > 0
    assert state["still_and_silent"] is True


def test_stop_interrupts_a_running_command(client: RawClient) -> None:
    client.send({"type": "hello"})
    client.expect("welcome")
    client.send({"type": "command", "id": 1, "op": "say", "args": {"text": "x" * 400}})
    time.sleep(0.3)
    client.send({"type": "state"})
    assert client.expect("state")["state"]["speaking"]
    client.send({"type": "command", "id": 2, "op": "stop", "args": {}})
    replies = {r["id"]: r for r in (client.expect("reply"), client.expect("reply"))}
    assert replies[1]["status"] == "interrupted" and replies[2]["status"] == "done"
    client.send({"type": "state"})
    state = client.expect("state")
    assert state["still_and_silent"] and state["state"]["posture"] == "Stand" and state["state"]["stiff"]


def test_perception_injection_reaches_the_controller(fake_robot: FakeRobotProcess, client: RawClient) -> None:
    client.send({"type": "hello"})
    client.expect("welcome")
    tester = RawClient(fake_robot.address)
    try:
        tester.send({"type": "inject", "event": {"event": "word", "text": "NAO!", "azimuth_deg": 60}})
        assert tester.expect("injected")["event"]["kind"] == "word"
        event = client.expect("event")["event"]
        assert event == {"kind": "word", "text": "NAO!", "confidence": 1.0, "azimuth_deg": 60.0}
        tester.send({"type": "inject", "event": {"event": "touch", "sensor": "elbow"}})
        assert "sensor" in tester.expect("error")["error"]
    finally:
        tester.close()


def test_an_inject_with_an_unknown_key_is_refused_by_name(fake_robot: FakeRobotProcess, client: RawClient) -> None:
    """The keys perception scripts accept, no more: an unknown one gets the protocol's `error` naming it,
    the event is not delivered, and the robot keeps serving."""
    client.send({"type": "hello"})
    client.expect("welcome")
    tester = RawClient(fake_robot.address)
    try:
        for event, expected in (
                ({"event": "word", "text": "NAO!", "azimuth": 60},
                 'unknown key "azimuth" for a "word" event (known: event, text, confidence, azimuth_deg)'),
                ({"kind": "sound", "azimuth_deg": 10, "energy": 0.5, "t": 3},
                 'unknown key "t" for a "sound" event (known: event, azimuth_deg, energy)')):
            tester.send({"type": "inject", "event": event})
            assert tester.expect("error")["error"] == expected
        tester.send({"type": "inject", "event": {"event": "touch", "sensor": "head_rear"}})
        assert tester.expect("injected")["event"] == {"kind": "touch", "sensor": "head_rear"}
        # Events reach the controller in order: the first it gets is the touch, so the refused ones never came.
        assert client.expect("event")["event"] == {"kind": "touch", "sensor": "head_rear"}
        tester.send({"type": "state"})
        assert tester.expect("state")["state"]["posture"] == "Stand"
        assert fake_robot.proc is not None and fake_robot.proc.poll() is None
    finally:
        tester.close()


def test_bad_messages_are_rejected_and_the_robot_keeps_serving(client: RawClient) -> None:
    for bad in (b"not json", b"[1,2]", json.dumps({"type": "dance"}).encode(), b"\xff\xfe"):
        client.send(bad)
        assert client.expect("error")["error"]
    client.send({"type": "command", "id": 1, "op": "say", "args": {"text": "hi"}})  # before hello
    assert client.expect("reply")["status"] == "error"
    client.send({"type": "hello"})
    client.expect("welcome")
    client.send({"type": "command", "id": 2, "op": "fly", "args": {}})
    assert "unknown op" in client.expect("reply")["error"]
    client.send({"type": "state"})
    assert client.expect("state")["state"]["posture"] == "Stand"


def _session_cmd(fake_robot: FakeRobotProcess, tmp_path: Path, scenario: str = "smoke.toml") -> list[str]:
    return [*CLI, "run", str(SCENARIOS / scenario), "--wizard", "simulated", "--robot", f"fake+{fake_robot.address}",
            "--seed", "4", "--log-dir", str(tmp_path), "--child-name", "Mirabel"]


def test_whole_session_against_the_robot_process(fake_robot: FakeRobotProcess, tmp_path: Path) -> None:
    done = subprocess.run(_session_cmd(fake_robot, tmp_path), capture_output=True, text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert "outcome: finished" in done.stdout
    (log_path,) = tmp_path.glob("*.mcap")
    log = read_log(log_path)
    assert not log.damaged and log.session["robot_backend"] == "fake+tcp"
    done_ops = [e["op"] for e in log.topic("/robot/event") if e["kind"] == "done"]
    sent_ops = [e["op"] for e in log.topic("/robot/command")]
    assert sorted(done_ops) == sorted(sent_ops)  # every command completed on the robot
    assert {"say", "look_at", "point", "gesture", "breathing", "posture", "stop"} <= set(sent_ops)
    state = fake_robot.state()
    assert state["still_and_silent"] and state["state"]["safe_stops"] >= 1
    assert state["state"]["commands"] >= len([o for o in sent_ops if o != "stop"])


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_robot_and_closes_the_log(fake_robot: FakeRobotProcess, tmp_path: Path, sig: int) -> None:
    proc = subprocess.Popen(_session_cmd(fake_robot, tmp_path, "storytelling.toml"), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert wait_until(lambda: any(tmp_path.glob("*.mcap")), 20)
    time.sleep(4.0)  # somewhere in the greeting or the first part
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "stopping the robot safely" in err and "Traceback" not in err
    (log_path,) = tmp_path.glob("*.mcap")
    log = read_log(log_path)
    assert not log.damaged
    assert log.topic("/session")[-1] == {"kind": "end", "outcome": "interrupted"}
    screen = [c for c in log.topic("/screen/command")][-2:]
    assert [c["op"] for c in screen] == ["black", "black"]
    assert [c["op"] for c in log.topic("/robot/command")][-1] == "stop"
    state = fake_robot.state()
    assert state["still_and_silent"] and state["state"]["posture"] == "Stand" and state["state"]["stiff"]


def test_fake_robot_bad_bind_address(fake_robot: FakeRobotProcess) -> None:
    for address, problem in (("tcp://127.0.0.1:port", "--bind: bad port 'port'"),  # named before ZeroMQ sees it
                             (fake_robot.address, "cannot bind")):                # already in use
        done = nao_session("fake-robot", "--bind", address, timeout=30)
        assert done.returncode == 2 and problem in done.stderr and "Traceback" not in done.stderr


def _stuck_robot(address: str, stop: "threading.Event") -> None:
    """A robot that answers hello and heartbeats but never finishes a command."""
    ctx = zmq.Context()
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind(address)
    poller = zmq.Poller()
    poller.register(sock, zmq.POLLIN)
    while not stop.is_set():
        if not poller.poll(100):
            continue
        ident, body = sock.recv_multipart()
        kind = json.loads(body).get("type")
        if kind == "hello":
            sock.send_multipart([ident, json.dumps({"type": "welcome", "robot": "fake", "protocol": 1,
                                                    "boot": "stuck", "state": {}}).encode()])
        elif kind == "heartbeat":
            sock.send_multipart([ident, json.dumps({"type": "heartbeat_ack", "boot": "stuck"}).encode()])
    sock.close(0)
    ctx.term()


def test_a_robot_that_never_finishes_pauses_the_session(tmp_path: Path) -> None:
    import threading

    from conftest import free_port
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions
    from runtime.robots.factory import parse_robot

    address = f"tcp://127.0.0.1:{free_port()}"
    stop = threading.Event()
    thread = threading.Thread(target=_stuck_robot, args=(address, stop), daemon=True)
    thread.start()

    def abort_on_pause(parts, runner):  # type: ignore[no-untyped-def]
        class Wizard:
            def on_event(self, event):  # type: ignore[no-untyped-def]
                if event.topic == "/session" and event.data["kind"] == "pause":
                    runner.wizard_input("abort")
                    runner.wizard_input("confirm_abort")
        parts.bus.subscribe(Wizard())

    try:
        options = SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), robot=parse_robot(f"fake+{address}"),
                                 wizard="simulated", clock="real", log_dir=tmp_path, console=False, seed=1,
                                 on_start=abort_on_pause)
        result = execute(options)
    finally:
        stop.set()
        thread.join(5)
    assert result.outcome == "aborted"
    log = read_log(result.log_path)
    (pause,) = [s for s in log.topic("/session") if s["kind"] == "pause"]
    assert "did not finish posture" in pause["reason"]


def test_simulated_wizard_resumes_after_the_robot_comes_back(tmp_path: Path) -> None:
    """`run --wizard simulated`: the robot process dies mid-session and is restarted; the session
    pauses, the simulated wizard resumes once the link is back (as a person would), and it ends."""
    from conftest import free_port

    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()
    proc = subprocess.Popen(_session_cmd(robot, tmp_path), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(6.0)
        robot.proc.kill()  # type: ignore[union-attr]
        robot.proc.wait(5)  # type: ignore[union-attr]
        time.sleep(2.0)
        robot.start()
        out, err = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
        robot.stop()
    assert proc.returncode == 0, err
    assert "outcome: finished" in out
    (log_path,) = tmp_path.glob("*.mcap")
    kinds = [s["kind"] for s in read_log(log_path).topic("/session")]
    assert "link_lost" in kinds and "link_restored" in kinds and "pause" in kinds and "resume" in kinds
    resumes = [w for w in read_log(log_path).topic("/wizard") if w["action"] == "resume" and w["accepted"]]
    assert resumes and resumes[0]["source"] == "simulated"


def test_the_fake_robot_says_when_a_runtime_connects_and_leaves() -> None:
    """Issue 20: `fake-robot` printed nothing when a runtime connected or left."""
    from runtime.robots.fake import ZmqFakeRobot

    robot = FakeRobotProcess(free_port()).start()
    try:
        async def visit() -> None:
            client = ZmqFakeRobot(robot.address)
            await client.connect()
            await client.close()

        asyncio.run(visit())
        robot.stop()
        assert robot.proc is not None and robot.proc.stdout is not None
        out = robot.proc.stdout.read()
    finally:
        robot.stop()
    assert "fake-robot: a runtime connected and controls the robot" in out
    assert "fake-robot: the runtime left (the robot stays still, silent, standing)" in out
    assert out.index("connected") < out.index("left")


def test_pause_stops_the_robot_process_until_resume(fake_robot: FakeRobotProcess, tmp_path: Path) -> None:
    """README's pause key: the robot stops. Paused mid-sentence, the robot process itself is asked
    (over the protocol) whether it is still and silent and how many stops it received; the log
    has the confirmed stop between the pause and its resume, and nothing else sent meanwhile."""
    from runtime.core.clock import run_with_clock
    from runtime.robots.factory import parse_robot
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions
    from runtime.session.run import SessionResult, run_session
    from test_robot_stop import Watch
    from test_trials import assert_confirmed_stop_in_every_pause

    watch, started, seen = Watch(), {}, {}

    def on_start(parts: Any, runner: Any) -> None:
        parts.bus.subscribe(watch)
        started["runner"] = runner

    options = SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), robot=parse_robot(f"fake+{fake_robot.address}"),
                             wizard="simulated", clock="real", log_dir=tmp_path, console=False, seed=4,
                             on_start=on_start)

    async def main() -> SessionResult:
        session = asyncio.ensure_future(run_session(options))
        said = await watch.wait(lambda e: e.topic == "/robot/command" and e.data["op"] == "say")
        before = await asyncio.to_thread(fake_robot.state)
        runner = started["runner"]
        assert runner.wizard_input("pause")
        pause = await watch.wait(lambda e: e.topic == "/session" and e.data["kind"] == "pause" and e.seq > said.seq)
        await watch.wait(lambda e: e.topic == "/robot/event" and e.data.get("op") == "stop" and e.seq > pause.seq)
        await asyncio.sleep(0.5)  # paused a while: nothing may start again on its own
        seen["paused"] = await asyncio.to_thread(fake_robot.state)
        seen["before"] = before
        assert runner.wizard_input("resume")
        await watch.wait(lambda e: e.topic == "/session" and e.data["kind"] == "resume")
        assert runner.wizard_input("abort") and runner.wizard_input("confirm_abort")
        done, _ = await asyncio.wait({session}, timeout=60)
        assert done, "the session did not end after the abort"
        return session.result()

    result = run_with_clock(main, virtual=False)
    assert result.outcome == "aborted" and result.log_path is not None
    paused = seen["paused"]
    assert paused["still_and_silent"] and paused["state"]["speaking"] is None
    assert paused["state"]["safe_stops"] > seen["before"]["state"]["safe_stops"]  # the pause's stop reached it
    log = read_log(result.log_path)
    assert not log.damaged
    assert_confirmed_stop_in_every_pause(log)


def test_a_command_read_after_the_heartbeat_was_lost_never_moves_the_robot_after_its_watchdog_stop() -> None:
    """A starved robot process (SIGSTOP: a loaded machine) wakes up to find both a command its
    dying controller sent and a heartbeat silent for longer than the watchdog allows. The watchdog's
    safe stop must be the last word: the command is refused (or interrupted), never carried out
    afterwards, until the controller beats again."""
    import os

    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25", "--watchdog", "0.6").start()
    client = RawClient(robot.address)
    assert robot.proc is not None
    try:
        client.send({"type": "hello", "role": "controller"})
        client.expect("welcome")
        client.send({"type": "heartbeat", "t": time.monotonic()})  # the same clock as the robot's here
        client.expect("heartbeat_ack")
        os.kill(robot.proc.pid, signal.SIGSTOP)
        try:
            client.send({"type": "command", "id": 1, "op": "say", "args": {"text": "a long sentence " * 6}})
            time.sleep(1.0)
            client.send({"type": "heartbeat", "t": time.monotonic()})  # the controller's last beat...
            client.send({"type": "command", "id": 2, "op": "wave", "args": {}})  # ... and command
            time.sleep(1.5)  # silent for more than twice the watchdog: the stop cannot wait for unread messages
        finally:
            os.kill(robot.proc.pid, signal.SIGCONT)
        replies = {r["id"]: r for r in (client.expect("reply"), client.expect("reply"))}
        assert replies[1]["status"] in ("error", "interrupted") and replies[2]["status"] == "error", replies
        assert wait_until(lambda: robot.state()["state"]["watchdog_stops"] == 1, timeout=5)
        time.sleep(1.5)  # a stale heartbeat that re-armed the watchdog would trip it again by now
        state = robot.state()
        assert state["state"]["watchdog_stops"] == 1, state
        assert state["still_and_silent"] and state["state"]["speaking"] is None, state
        # The controller beats again: it is obeyed again.
        client.send({"type": "heartbeat", "t": time.monotonic()})
        client.expect("heartbeat_ack")
        client.send({"type": "command", "id": 3, "op": "say", "args": {"text": "Hello."}})
        assert client.expect("reply")["status"] == "done"
    finally:
        client.close()
        robot.stop()
