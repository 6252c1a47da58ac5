"""Session benchmarks (issue 2).

* `session_virtual_wall` — wall time of a whole storytelling session in virtual time
  (fake robot in-process, simulated child, recording on). Goal ≤ 0.5 s.
* `wizard_success_to_first_command` — real clock, the fake robot in its own process over
  loopback ZeroMQ: from the wizard's success input entering the runtime to the first command it
  causes reaching its backend (for JATT, the snippet's clip/unmute command reaching the
  screens backend). Goal p99 ≤ 5 ms.
* `zmq_roundtrip_baseline` — a bare pyzmq DEALER/ROUTER round trip in the same run, to read
  the p99 above against the machine's own scheduling tails.
"""
from __future__ import annotations

import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "scenarios"

BENCH_SCENARIO = """
[session]
title = "Benchmark: every task instance succeeds while the robot speaks"
story = "{story}"
speech_speed = 200
[timing]
trial_timeout_s = 0.5
name_task_after_s = 0.05
black_between_parts_s = 0.05
pause_between_lines_s = 0.0
narration_lines = 1
imitation_coding_window_s = 0.2
ask_name_again_after_s = 0.5
[greeting]
enabled = false
[theme]
before_main = false
at_farewell = false
"""


def emit(name: str, unit: str, samples: list[float] | None = None, value: float | None = None, **extra: Any) -> None:
    if samples is not None:
        line = {"name": name, "unit": unit, "p50": round(statistics.median(samples), 4),
                "p99": round(float(np.percentile(samples, 99)), 4), "n": len(samples), **extra}
    else:
        line = {"name": name, "unit": unit, "value": value, **extra}
    print(json.dumps(line), flush=True)


def bench_virtual_session(repeats: int = 10) -> None:
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions
    from runtime.robots.factory import parse_robot

    scenario = load_scenario(SCENARIOS / "storytelling.toml")
    walls = []
    with tempfile.TemporaryDirectory() as logs:
        for seed in range(repeats):
            options = SessionOptions(program=scenario, wizard="simulated", clock="virtual", log_dir=Path(logs),
                                     console=False, seed=seed)
            started = time.perf_counter()
            execute(options)
            walls.append(time.perf_counter() - started)
    emit("session_virtual_wall", "s", walls, goal="<= 0.5")


def zmq_baseline(n: int = 2000) -> list[float]:
    import zmq

    ctx = zmq.Context()
    router, dealer = ctx.socket(zmq.ROUTER), ctx.socket(zmq.DEALER)
    port = router.bind_to_random_port("tcp://127.0.0.1")
    dealer.connect(f"tcp://127.0.0.1:{port}")
    samples = []
    for _ in range(n):
        started = time.perf_counter()
        dealer.send(b'{"type":"command"}')
        ident, body = router.recv_multipart()
        router.send_multipart([ident, body])
        dealer.recv()
        samples.append((time.perf_counter() - started) * 1000)
    router.close(0)
    dealer.close(0)
    ctx.term()
    return samples


class SuccessTimer:
    """Presses success shortly into the first trial of every instance; times the first command after."""

    def __init__(self) -> None:
        self.samples: list[float] = []
        self._pressed_at: float | None = None
        self.runner: Any = None

    def attach(self, parts: Any, runner: Any) -> None:
        from runtime.core.events import SCREEN_COMMAND, ROBOT_COMMAND, TASK_PROGRESS

        self.runner = runner
        self._topics = (SCREEN_COMMAND, ROBOT_COMMAND)
        self._progress = TASK_PROGRESS
        parts.bus.subscribe(self)
        backend = parts.screens.backend
        send = backend.send

        async def timed_send(screen: str, op: str, args: dict[str, Any], command_id: int) -> None:
            self._arrived()
            await send(screen, op, args, command_id)

        backend.send = timed_send
        runner.attach_simulated_wizard = lambda parts: None  # this benchmark is the wizard

    def _arrived(self) -> None:
        if self._pressed_at is not None:
            self.samples.append((time.perf_counter() - self._pressed_at) * 1000)
            self._pressed_at = None

    def on_event(self, event: Any) -> None:
        if event.topic == self._progress and event.data["kind"] == "trial_started" and event.data["trial"] == 1:
            asyncio.get_running_loop().call_later(0.1, self._press)

    def _press(self) -> None:
        self._pressed_at = time.perf_counter()
        self.runner.wizard_input("success", source="benchmark")


def bench_success_latency(sessions: int = 5) -> list[float]:
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions

    with tempfile.TemporaryDirectory() as tmp:
        story = (REPO / "stories" / "pip-learns-to-fly" / "story.toml").as_posix()
        path = Path(tmp) / "bench.toml"
        path.write_text(BENCH_SCENARIO.format(story=story))
        port = _free_port()
        robot = subprocess.Popen([sys.executable, "-m", "runtime.cli.main", "fake-robot", "--bind",
                                  f"tcp://127.0.0.1:{port}", "--time-scale", "0.2"], cwd=REPO,
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        assert robot.stdout is not None and "listening" in robot.stdout.readline()
        timer = SuccessTimer()
        try:
            for seed in range(sessions):
                options = SessionOptions(program=load_scenario(path), robot=parse_robot(f"fake+tcp://127.0.0.1:{port}"),
                                         wizard="simulated", clock="real", log_dir=Path(tmp), console=False,
                                         seed=seed, on_start=timer.attach)
                execute(options)
        finally:
            robot.terminate()
            robot.wait(5)
    return timer.samples


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run() -> None:
    bench_virtual_session()
    baseline = zmq_baseline()
    samples = bench_success_latency()
    emit("wizard_success_to_first_command", "ms", samples, goal="p99 <= 5", path="success -> screens backend",
         robot="fake robot process over loopback zmq")
    emit("zmq_roundtrip_baseline", "ms", baseline)


if __name__ == "__main__":
    run()
