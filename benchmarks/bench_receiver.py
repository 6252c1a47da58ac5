"""Receiver-task benchmarks (issue 6): the robot as a simulated child.

* `receiver_virtual_wall` — wall time of the bundled training scenario in virtual time: four
  robots, the simulated therapist performing every action scale, the simulated trainee coding.
* `receiver_injected_to_decision[_zmq]` — real clock: from the perception script injecting an
  event into the fake robot to the runtime's decision on it (`/receiver` action), in-process
  and with the fake robot in its own process over loopback ZeroMQ.
* `receiver_decision_to_first_command[_zmq]` — from that decision to the response's first robot
  command (`/robot/command`), for SNACK (LANG and PNT blended).
Times are on the session clock, read back from the MCAP log.
"""
from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "scenarios" / "receiver_training.toml"
IGNORED = 60       # "Look!" to an RJA=3 robot: ignored, so they can come fast
ANSWERED = 5       # "Which snack do you like?": each answered (about 2 s of robot time)


def emit(name: str, unit: str, samples: list[float]) -> None:
    ordered = sorted(samples)
    p99 = ordered[min(len(ordered) - 1, int(round(0.99 * (len(ordered) - 1))))]
    print(json.dumps({"name": name, "unit": unit, "p50": round(statistics.median(ordered), 3),
                      "p99": round(p99, 3), "n": len(ordered)}), flush=True)


def _scenario(tmp: Path) -> Path:
    text = SCENARIO.read_text(encoding="utf-8").replace("codings = true", "codings = false")
    text = text.replace("settle_s = 1.0", "settle_s = 0.3")
    path = tmp / "receiver.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _script(tmp: Path) -> Path:
    lines = [{"t": 0.5 + 0.02 * i, "event": "word", "text": "Look!", "azimuth_deg": -55} for i in range(IGNORED)]
    start = 0.5 + 0.02 * IGNORED + 1.0
    lines += [{"t": start + 2.5 * i, "event": "word", "text": "Which snack do you like?", "azimuth_deg": -55}
              for i in range(ANSWERED)]
    path = tmp / "script.jsonl"
    path.write_text("".join(json.dumps(x) + "\n" for x in lines), encoding="utf-8")
    return path


def _latencies(log_path: Path) -> tuple[list[float], list[float]]:
    from runtime.log.reader import read_log

    events = read_log(log_path).events
    injected: list[float] = []
    decision: list[float] = []
    to_command: list[float] = []
    pending: float | None = None
    for e in events:
        kind = e.data.get("kind")
        if e.topic == "/receiver" and kind == "injected":
            injected.append(e.t)
        elif e.topic == "/receiver" and kind == "action":
            decision.append(1000 * (e.t - injected[len(decision)]))
            pending = e.t if e.data["responds"] else None
        elif e.topic == "/robot/command" and pending is not None:
            to_command.append(1000 * (e.t - pending))
            pending = None
    return decision, to_command


def _run_cli(args: list[str]) -> tuple[list[float], list[float]]:
    """Run a scripted session with the real command line; the latencies read back from its log."""
    with tempfile.TemporaryDirectory(prefix="bench-receiver-") as logs:
        subprocess.run([sys.executable, "-m", "runtime.cli.main", "run", *args, "--log-dir", logs, "--quiet"],
                       cwd=REPO, check=True, capture_output=True, timeout=300)
        (path,) = Path(logs).glob("*.mcap")
        return _latencies(path)


def _virtual_wall(n: int = 5) -> list[float]:
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions

    program = load_scenario(SCENARIO)
    samples = []
    with tempfile.TemporaryDirectory() as logs:
        for seed in range(n):
            started = time.perf_counter()
            result = execute(SessionOptions(program=program, wizard="simulated", clock="virtual",
                                            log_dir=Path(logs), console=False, seed=seed))
            assert result.outcome == "finished"
            samples.append(time.perf_counter() - started)
    return samples


def _fake_robot_process(port: int) -> Any:
    proc = subprocess.Popen([sys.executable, "-m", "runtime.cli.main", "fake-robot", "--bind", f"tcp://127.0.0.1:{port}"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and "listening" in proc.stdout.readline()
    return proc


def run() -> None:
    import socket

    emit("receiver_virtual_wall", "s", _virtual_wall())
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        common = [str(_scenario(tmp)), "--wizard", "simulated", "--profile", "RNA=0,RJA=3,LANG=2,PNT=2",
                  "--perception-script", str(_script(tmp))]
        decision, command = _run_cli(common)
        emit("receiver_injected_to_decision", "ms", decision)
        emit("receiver_decision_to_first_command", "ms", command)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        robot = _fake_robot_process(port)
        try:
            decision, command = _run_cli([*common, "--robot", f"fake+tcp://127.0.0.1:{port}"])
        finally:
            robot.terminate()
            robot.wait(5)
        emit("receiver_injected_to_decision_zmq", "ms", decision)
        emit("receiver_decision_to_first_command_zmq", "ms", command)


if __name__ == "__main__":
    run()
