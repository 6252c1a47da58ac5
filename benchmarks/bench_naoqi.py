"""NAOqi backend benchmarks (issue 5).

* `naoqi_success_to_first_call` — real clock, whole sessions against `nao-session
  naoqi-emulator` in its own process over loopback libqi: from the wizard's success entering
  the runtime (`runner.wizard_input("success")`, pressed during the trial's timeout) to the
  first NAOqi call it causes arriving at the emulator (the head turn to the child that opens the
  NAME instance, or the next story part). Both times are CLOCK_MONOTONIC, read in the two
  processes. The scenario sets the scripted pauses between tasks to 0 so that only the
  runtime's own path is measured; the emulator runs its simulated durations 20× faster.
  Goal p99 ≤ 5 ms.
* `naoqi_qi_roundtrip_baseline` — a bare synchronous qi call (`ALMemory.ping`) to the same
  emulator, measured in the same run, to read the p99 above against libqi's and the machine's
  own tails.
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
SESSIONS = 5
TIME_SCALE = "0.05"
PRESS_AFTER_S = 0.02

BENCH_SCENARIO = """
[session]
title = "Benchmark: success during every first trial's timeout"
story = "{story}"
speech_speed = 200
[timing]
trial_timeout_s = 0.5
name_task_after_s = 0.0
black_between_parts_s = 0.0
pause_between_lines_s = 0.0
narration_lines = 1
imitation_coding_window_s = 0.1
[greeting]
enabled = false
[theme]
before_main = false
at_farewell = false
"""


def emit(name: str, unit: str, samples: list[float], **extra: Any) -> None:
    print(json.dumps({"name": name, "unit": unit, "p50": round(statistics.median(samples), 4),
                      "p99": round(float(np.percentile(samples, 99)), 4), "n": len(samples), **extra}), flush=True)


class SuccessPresser:
    """The benchmark is the wizard: success shortly after the first action of each instance is done."""

    def __init__(self) -> None:
        self.pressed: list[float] = []
        self.runner: Any = None

    def attach(self, parts: Any, runner: Any) -> None:
        from runtime.core.events import TASK_PROGRESS

        self._progress = TASK_PROGRESS
        self.runner = runner
        runner.attach_simulated_wizard = lambda parts: _imitations_only(parts, runner)
        parts.bus.subscribe(self)

    def on_event(self, event: Any) -> None:
        data = event.data
        if event.topic == self._progress and data.get("kind") == "action_done" and data.get("trial") == 1:
            asyncio.get_running_loop().call_later(PRESS_AFTER_S, self._press)

    def _press(self) -> None:
        self.pressed.append(time.monotonic())
        self.runner.wizard_input("success", source="benchmark")


def _imitations_only(parts: Any, runner: Any) -> None:
    """No simulated child (its successes would race ours); imitation prompts just time out."""
    return None


def _start_emulator(record: Path) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen([sys.executable, "-m", "runtime.cli.main", "naoqi-emulator", "--listen", "tcp://127.0.0.1:0",
                             "--record", str(record), "--time-scale", TIME_SCALE], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert proc.stdout is not None
    for line in proc.stdout:
        if "listening on" in line:
            return proc, int(line.rsplit(":", 1)[1])
    raise RuntimeError("the NAOqi emulator did not start")


def qi_baseline(port: int, n: int = 2000) -> list[float]:
    import qi
    import qi.logging

    qi.logging.setLevel(qi.logging.ERROR)
    session = qi.Session()
    session.connect(f"tcp://127.0.0.1:{port}")
    memory = session.service("ALMemory")
    for _ in range(50):
        memory.ping()
    samples = []
    for _ in range(n):
        started = time.perf_counter()
        memory.ping()
        samples.append((time.perf_counter() - started) * 1000)
    session.close()
    return samples


def success_latencies(port: int, record: Path, tmp: Path) -> tuple[list[float], int]:
    """Run the sessions; pair each press with the first call the emulator recorded after it."""
    from runtime.session.run import execute
    from runtime.robots.naoqi_emulator import read_calls
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions
    from runtime.robots.factory import parse_robot

    story = (REPO / "stories" / "pip-learns-to-fly" / "story.toml").as_posix()
    path = tmp / "bench.toml"
    path.write_text(BENCH_SCENARIO.format(story=story))
    presser = SuccessPresser()
    for seed in range(SESSIONS):
        execute(SessionOptions(program=load_scenario(path), robot=parse_robot(f"naoqi://127.0.0.1:{port}"), wizard="simulated",
                               clock="real", log_dir=tmp, console=False, seed=seed, on_start=presser.attach))
    calls = read_calls(record)
    samples, unexpected = [], 0
    for pressed in presser.pressed:
        first = next((c for c in calls if c["mono"] > pressed), None)
        if first is None or first["method"] != "angleInterpolation" or first["args"][0] != ["HeadYaw", "HeadPitch"]:
            unexpected += 1
            continue
        samples.append((first["mono"] - pressed) * 1000)
    return samples, unexpected


def run() -> None:
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        record = tmp / "calls.jsonl"
        emulator, port = _start_emulator(record)
        try:
            baseline = qi_baseline(port)
            samples, unexpected = success_latencies(port, record, tmp)
        finally:
            emulator.terminate()
            emulator.wait(5)
    emit("naoqi_success_to_first_call", "ms", samples, goal="p99 <= 5",
         path="wizard success -> runner -> Robot facade (MCAP) -> NaoqiRobot -> libqi -> emulator",
         unpaired=unexpected)
    emit("naoqi_qi_roundtrip_baseline", "ms", baseline, call="ALMemory.ping (sync)")


if __name__ == "__main__":
    run()
