"""rerun benchmarks (issue 4).

* `rerun_replay_cli_wall` — `nao-session replay LOG.mcap --save OUT.rrd` of a whole storytelling
  session, as a fresh process (Python start, rerun import, read, convert, write). Goal < 2 s.
* `rerun_replay_in_process` — the same replay with rerun already imported (read + convert + write).
* `rerun_success_to_command.<config>` — a purpose-built loop on the real parts: event bus, `Robot`
  facade, `ZmqFakeRobot` talking to `nao-session fake-robot` in its own process over loopback.
  Each round publishes a burst of session-like events (trial progress, robot commands and replies,
  screen commands and events with pictures, story lines), then presses the wizard's success; a
  task waiting on that success sends the next robot command. Measured: from the press to the
  fake robot's reply to that command, in ms. Configs: `off` (no RerunView), `save` (RerunView
  writing an .rrd), `grpc` (RerunView streaming to a headless `rerun --serve-grpc` viewer server).
  The loop publishes ~10 events every ~10 ms, far more than a real session (~2 events/s). The
  three configs alternate in blocks of 60 presses (25 blocks each, order rotated). Each block
  starts its own view (`RerunView.start` returns once the view's process has imported rerun).
* `rerun_session_success_to_first_command.<config>` — real storytelling-like sessions (the
  runner, bench_session's scenario and timer) with and without the live view streaming to the
  headless viewer server; fewer samples, the real path.
* `rerun_added_p99` — p99(with the view) − p99(without), per config. Goal < 1 ms.
* `rerun_view_handoff_per_event` — what the live view's feeder thread costs the session's process
  per event, in µs of CPU: encoding as logged (JSON) and pickling, in chunks of `CHUNK_EVENTS`
  (the burst's events; the feeder's yields excluded). `on_event` itself only appends to a deque;
  all rerun work is in the view's own process.
* `zmq_roundtrip_baseline_rerun` — a bare pyzmq DEALER/ROUTER round trip in the same run.
"""
from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
STORY = REPO / "stories" / "pip-learns-to-fly" / "story.toml"
ROUNDS = 25             # configurations interleaved in short blocks, so the VM's load bursts hit all alike
PRESSES_PER_ROUND = 60


def _emit(name: str, unit: str, samples: list[float] | None = None, value: float | None = None, **extra: Any) -> None:
    from benchmarks.bench_session import emit

    emit(name, unit, samples, value, **extra)


def _free_port() -> int:
    from benchmarks.bench_session import _free_port as free

    return free()


# --- replay ----------------------------------------------------------------------------------------

def _storytelling_log(folder: Path) -> Path:
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions
    from runtime.robots.factory import parse_robot

    options = SessionOptions(program=load_scenario(REPO / "scenarios" / "storytelling.toml"), wizard="simulated",
                             clock="virtual", log_dir=folder, console=False, seed=3,
                             sim_child={"JATT": 2, "NAME": 3})
    result = execute(options)
    assert result.log_path is not None
    return result.log_path


def bench_replay(folder: Path, repeats: int = 5) -> None:
    from runtime.viewer.replay import replay

    log = _storytelling_log(folder)
    walls = []
    for i in range(repeats):
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "runtime.cli.main", "replay", str(log), "--save", str(folder / f"c{i}.rrd")],
                       cwd=REPO, check=True, capture_output=True)
        walls.append(time.perf_counter() - started)
    _emit("rerun_replay_cli_wall", "s", walls, goal="< 2", events=_count_events(log))
    import rerun  # noqa: F401  (imported once, as in a process that already replayed)

    inside = []
    for i in range(repeats):
        started = time.perf_counter()
        replay(log, save=folder / f"p{i}.rrd")
        inside.append(time.perf_counter() - started)
    _emit("rerun_replay_in_process", "s", inside)


def _count_events(log: Path) -> int:
    from runtime.log.reader import read_log

    return len(read_log(log).events)


# --- a headless viewer server and the fake robot process ------------------------------------------------

class Process:
    """A child process in its own process group, ended by that group's id."""

    def __init__(self, argv: list[str], ready: str | None = None) -> None:
        self.proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True)
        if ready is not None:
            assert self.proc.stdout is not None
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                line = self.proc.stdout.readline()
                if ready in line:
                    break
                if not line and self.proc.poll() is not None:
                    raise RuntimeError(f"{argv[0]} exited")

    def stop(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)


def _viewer_server(port: int) -> Process:
    viewer = Path(sys.executable).parent / "rerun"
    server = Process([str(viewer), "--serve-grpc", "--port", str(port)])
    from runtime.viewer.convert import viewer_answers

    deadline = time.monotonic() + 20
    while not viewer_answers(f"rerun+http://127.0.0.1:{port}/proxy", 0.2):
        if time.monotonic() > deadline:
            server.stop()
            raise RuntimeError("the headless rerun viewer server did not start")
        time.sleep(0.1)
    return server


def _fake_robot(port: int) -> Process:
    return Process([sys.executable, "-m", "runtime.cli.main", "fake-robot", "--bind", f"tcp://127.0.0.1:{port}",
                    "--time-scale", "0.2"],
                   ready="listening")


# --- the success → command loop ------------------------------------------------------------------------

def _metadata(session_id: str) -> dict[str, str]:
    return {"session_id": session_id, "story_path": str(STORY), "title": "rerun benchmark"}


def _burst(bus: Any, i: int) -> None:
    """About the events of one trial of a real session (names from the log contract)."""
    from runtime.core import events as ev

    keys = {"task": "JATT", "phase": "main", "index": i, "trial": 1, "level": 2}
    media = f"media/p{1 + i % 12:02d}.png"
    bus.publish(ev.TASK_PROGRESS, {**keys, "kind": "trial_started"})
    bus.publish(ev.STORY, {"part": "p05-meadow", "kind": "narration", "text": "Pip sees a big green meadow."})
    bus.publish(ev.ROBOT_COMMAND, {"op": "say", "id": 10_000 + i, "args": {"text": "[Name], look at that!"}})
    bus.publish(ev.SCREEN_COMMAND, {"screen": "left", "op": "image", "id": i, "args": {"media": media}})
    bus.publish(ev.SCREEN_EVENT, {"screen": "left", "kind": "image_shown", "presented_at": bus.clock.now(),
                                  "latency_ms": 0.0, "command_id": i, "media": media})
    bus.publish(ev.ROBOT_EVENT, {"kind": "done", "op": "say", "id": 10_000 + i})
    bus.publish(ev.TASK_TRIAL, {**keys, "mode": "therapy", "screen": "left", "t_start": bus.clock.now(),
                                "outcome": "success", "t_end": bus.clock.now(), "success_at": bus.clock.now()})
    bus.publish(ev.TASK_INSTANCE, {**keys, "mode": "therapy", "screen": "left", "plan": [2, 2, 3, 3],
                                   "executed": [2], "success_trial": 1, "success_level": 2})


async def _presses(bus: Any, robot: Any, n: int) -> list[float]:
    from runtime.core.events import WIZARD

    loop = asyncio.get_running_loop()
    samples: list[float] = []
    for i in range(n):
        _burst(bus, i)
        await asyncio.sleep(0.004)
        success: asyncio.Future[float] = loop.create_future()

        async def runner() -> float:
            await success
            await robot.run("leds", pattern="on", color="white", duration_s=0.0)  # the first command
            return time.perf_counter()

        task = asyncio.create_task(runner())
        await asyncio.sleep(0.004)
        pressed = time.perf_counter()
        bus.publish(WIZARD, {"action": "success", "accepted": True, "source": "benchmark", "task": "JATT", "trial": 1})
        success.set_result(pressed)
        samples.append((await task - pressed) * 1000)
    return samples


async def _success_loop(robot_port: int, grpc_port: int, folder: Path) -> dict[str, list[float]]:
    from runtime.core.bus import EventBus
    from runtime.core.clock import SessionClock
    from runtime.robots.fake import ZmqFakeRobot
    from runtime.viewer.live import RerunView
    from runtime.robots.port import Robot

    bus = EventBus(SessionClock(asyncio.get_running_loop(), virtual=False))
    backend = ZmqFakeRobot(f"tcp://127.0.0.1:{robot_port}")
    await backend.connect()
    robot = Robot(backend, bus)
    specs = {"off": None, "save": f"save={folder / 'live.rrd'}", "grpc": f"connect=127.0.0.1:{grpc_port}"}
    samples: dict[str, list[float]] = {name: [] for name in specs}
    try:
        await _presses(bus, robot, 50)  # warm up
        names = list(specs)
        for rnd in range(ROUNDS):
            for name in names[rnd % 3:] + names[:rnd % 3]:  # rotate the order from round to round
                spec = specs[name]
                view = RerunView.start(spec, bus, _metadata(f"bench-{name}-{rnd}")) if spec else None
                samples[name] += await _presses(bus, robot, PRESSES_PER_ROUND)
                if view is not None:
                    view.close()
                    assert view.failure is None and view.dropped == 0, (view.failure, view.dropped)
    finally:
        await backend.close()
    return samples


# --- real sessions ------------------------------------------------------------------------------------

def _session_samples(robot_port: int, grpc_port: int, folder: Path, rounds: int) -> dict[str, list[float]]:
    from benchmarks.bench_session import BENCH_SCENARIO, SuccessTimer
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions

    path = folder / "bench.toml"
    path.write_text(BENCH_SCENARIO.format(story=STORY.as_posix()))
    specs = {"off": "off", "grpc": f"connect=127.0.0.1:{grpc_port}"}
    samples: dict[str, list[float]] = {name: [] for name in specs}
    for rnd in range(rounds):
        for name, spec in specs.items():
            timer = SuccessTimer()
            options = SessionOptions(program=load_scenario(path), robot=parse_robot(f"fake+tcp://127.0.0.1:{robot_port}"),
                                     wizard="simulated", clock="real", log_dir=folder, console=False, seed=rnd,
                                     rerun=spec, on_start=timer.attach)
            execute(options)
            samples[name] += timer.samples
    return samples


def bench_handoff(repeats: int = 200) -> None:
    """µs per event of the feeder thread (the session's process): encode as logged + pickle, per chunk."""
    import pickle

    from runtime.core.bus import EventBus
    from runtime.core.clock import SessionClock
    from runtime.viewer.live import CHUNK_EVENTS, encode_logged, logged_json

    class Capture(list[Any]):
        def on_event(self, event: Any) -> None:
            self.append(event)

    loop = asyncio.new_event_loop()
    bus, captured = EventBus(SessionClock(loop, virtual=True)), Capture()
    bus.subscribe(captured)
    for i in range(CHUNK_EVENTS // 8 + 1):
        _burst(bus, i)
    loop.close()
    chunk, encoder = captured[:CHUNK_EVENTS], logged_json()
    samples = []
    for _ in range(repeats):
        started = time.perf_counter()
        pickle.dumps([encode_logged(e, encoder) for e in chunk], protocol=5)
        samples.append((time.perf_counter() - started) / len(chunk) * 1e6)
    _emit("rerun_view_handoff_per_event", "us", samples, chunk=len(chunk))


def _report(prefix: str, samples: dict[str, list[float]], **extra: Any) -> None:
    import numpy as np

    base = float(np.percentile(samples["off"], 99))
    for name, values in samples.items():
        _emit(f"{prefix}.{name}", "ms", values, **extra)
    for name, values in samples.items():
        if name != "off":
            _emit(f"rerun_added_p99.{prefix}.{name}", "ms", value=round(float(np.percentile(values, 99)) - base, 4),
                  goal="< 1")


def run(session_rounds: int = 2, replay: bool = True) -> None:
    from benchmarks.bench_session import zmq_baseline

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if replay:
            bench_replay(folder)
        robot_port, grpc_port = _free_port(), _free_port()
        robot, viewer = _fake_robot(robot_port), _viewer_server(grpc_port)
        try:
            _emit("zmq_roundtrip_baseline_rerun", "ms", zmq_baseline())
            bench_handoff()
            loop_samples = asyncio.run(_success_loop(robot_port, grpc_port, folder))
            _report("rerun_success_to_command", loop_samples, path="wizard success -> fake robot reply",
                    robot="fake robot process over loopback zmq")
            if session_rounds:
                _report("rerun_session_success_to_first_command",
                        _session_samples(robot_port, grpc_port, folder, session_rounds),
                        path="success -> screens backend (bench_session's timer)")
        finally:
            robot.stop()
            viewer.stop()


if __name__ == "__main__":
    run(int(sys.argv[1]) if len(sys.argv) > 1 else 2, replay="--no-replay" not in sys.argv)
