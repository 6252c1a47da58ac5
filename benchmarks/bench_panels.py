"""The wizard's inputs to the robot, across processes (issue 15).

A real session (`python -m runtime.cli.main run`, real clock) in its own process, with
`--wizard keyboard,web` on a pseudo-terminal; the fake robot in a third process, writing a receipt
per command it receives, stamped with CLOCK_MONOTONIC (one clock for all processes on Linux).
The wizard's input is Pause, whose first command (the robot's stop) is sent at once; Resume follows.

* `wizard_page_tap_to_robot_command` — a Playwright tap on the page's Pause button in real Chromium
  (stamped by the page's own capture-phase click listener, `performance.now()`, mapped onto the
  monotonic clock by the fastest of 40 evaluate round trips) → the robot's receipt of the stop.
* `wizard_key_to_robot_command` — the p key written to the console's pseudo-terminal (stamped just
  before the write) → the robot's receipt of the stop.
* `wizard_page_websocket_roundtrip_baseline` — a bare round trip page → session → page on the same
  WebSocket in the same run (measured in the page). Goal: the tap's p99 within 5 ms of its p99.
"""
from __future__ import annotations

import fcntl
import json
import os
import pty
import struct
import subprocess
import sys
import tempfile
import termios
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from benchmarks.bench_session import REPO, _free_port, emit

TOKEN = "bench-panels-token"
SCENARIO = """
[session]
title = "Benchmark: the wizard pauses and resumes while the robot acts"
story = "{story}"
speech_speed = 200
[timing]
trial_timeout_s = 0.3
name_task_after_s = 0.05
black_between_parts_s = 0.05
pause_between_lines_s = 0.0
narration_lines = 1
imitation_coding_window_s = 0.2
[greeting]
enabled = false
[assessment]
parts = 4
[main]
parts = 8
modes = ["explore"]
[theme]
before_main = false
at_farewell = false
"""


def _drain(fd: int) -> None:
    """Read the console's output (or the session would block on a full terminal)."""
    while True:
        try:
            if not os.read(fd, 65536):
                return
        except OSError:
            return


def _text(page: Any, element: str) -> str:
    return str(page.locator(f"#{element}").text_content() or "")


def _clock_offset(page: Any, samples: int = 40) -> tuple[float, float]:
    """(page performance.now() seconds − monotonic seconds, its uncertainty in ms) by the fastest round trip."""
    best: tuple[float, float] | None = None
    for _ in range(samples):
        t0 = time.monotonic()
        page_ms = float(page.evaluate("performance.now()"))
        t1 = time.monotonic()
        if best is None or t1 - t0 < best[1]:
            best = (page_ms / 1000.0 - (t0 + t1) / 2, t1 - t0)
    assert best is not None
    return best[0], best[1] * 500.0


def _wait(page: Any, condition: str, timeout_s: float = 30.0) -> None:
    page.wait_for_function(condition, timeout=timeout_s * 1000)


ACTING = "document.getElementById('timeout').textContent === 'acting…'"
PAUSED = "!document.getElementById('paused').hidden"
RUNNING = "document.getElementById('paused').hidden"


def bench_session(seed: int, tmp: Path, robot_address: str, chromium: str) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    from runtime.screens.browser import HEADLESS_CHROMIUM_FLAGS

    story = (REPO / "stories" / "pip-learns-to-fly" / "story.toml").as_posix()
    scenario = tmp / "bench_panels.toml"
    scenario.write_text(SCENARIO.format(story=story), encoding="utf-8")
    port = _free_port()
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    env = {**os.environ, "NAO_SCREENS_TOKEN": TOKEN, "TERM": "xterm"}
    proc = subprocess.Popen([sys.executable, "-m", "runtime.cli.main", "run", str(scenario), "--wizard",
                             f"keyboard,web:{port}", "--robot", f"fake+{robot_address}", "--clock", "real",
                             "--log-dir", str(tmp), "--seed", str(seed)],
                            cwd=REPO, stdin=slave, stdout=slave, stderr=slave, env=env, start_new_session=True)
    os.close(slave)
    threading.Thread(target=_drain, args=(master,), daemon=True).start()
    taps: list[float] = []  # monotonic seconds
    keys: list[float] = []
    echo_ms: list[float] = []
    uncertainty = 0.0
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=list(HEADLESS_CHROMIUM_FLAGS), headless=True)
            page = browser.new_page()
            deadline = time.monotonic() + 60
            while True:  # the session's server comes up after the robot link
                try:
                    page.goto(f"http://127.0.0.1:{port}/wizard?token={TOKEN}")
                    break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)
            page.evaluate("window.__taps = []; document.addEventListener('click', "
                          "() => window.__taps.push(performance.now()), true)")
            _wait(page, "window.panelState().role === 'control'")
            offset, uncertainty = _clock_offset(page)
            by_web = True
            seen: set[tuple[str, str, str]] = set()  # a resumed trial starts again: pause each trial once
            while proc.poll() is None:
                try:
                    _wait(page, f"{ACTING} || window.panelState().ended", 30)
                except Exception:
                    break
                if page.evaluate("window.panelState().ended"):
                    break
                trial = (_text(page, "phase"), _text(page, "task"), _text(page, "trial"))
                if trial in seen:
                    time.sleep(0.02)
                    continue
                seen.add(trial)
                if by_web:
                    page.get_by_role("button", name="Pause", exact=True).click()
                    taps.append(float(page.evaluate("window.__taps[window.__taps.length - 1]")) / 1000 - offset)
                else:
                    keys.append(time.monotonic())
                    os.write(master, b"p")
                _wait(page, PAUSED)
                for _ in range(5):
                    echo_ms.append(float(page.evaluate("window.panelEcho()")))
                time.sleep(0.1)  # the stop is done
                page.get_by_role("button", name="Resume", exact=True).click()
                _wait(page, RUNNING)
                by_web = not by_web
            browser.close()
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    return {"taps": taps, "keys": keys, "echo_ms": echo_ms, "uncertainty_ms": uncertainty}


def _latencies(presses: list[float], receipts: list[dict[str, Any]]) -> tuple[list[float], Counter[str]]:
    samples: list[float] = []
    ops: Counter[str] = Counter()  # what the robot received first after the press
    for pressed in presses:
        first = next((r for r in receipts if r["monotonic"] > pressed and r["op"] == "stop"), None)
        if first is not None:
            samples.append((first["monotonic"] - pressed) * 1000)
            before = next((r for r in receipts if r["monotonic"] > pressed), first)
            ops[before["op"]] += 1
    return samples, ops


def run(sessions: int = 2) -> None:
    from runtime.screens.browser import find_chromium

    chromium = find_chromium()
    if chromium is None:
        emit("wizard_page_tap_to_robot_command", "skipped", value=None, reason="no chromium")
        return
    result: dict[str, Any] = {"taps": [], "keys": [], "echo_ms": [], "uncertainty_ms": 0.0}
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        receipts_path = tmp / "receipts.jsonl"
        robot_port = _free_port()
        robot = subprocess.Popen([sys.executable, "-m", "runtime.cli.main", "fake-robot", "--bind",
                                  f"tcp://127.0.0.1:{robot_port}", "--time-scale", "0.3", "--receipts",
                                  str(receipts_path)], cwd=REPO, stdout=subprocess.PIPE,
                                 stderr=subprocess.DEVNULL, text=True)
        assert robot.stdout is not None and "listening" in robot.stdout.readline()
        try:
            for seed in range(sessions):
                one = bench_session(seed, tmp, f"tcp://127.0.0.1:{robot_port}", chromium)
                for key in ("taps", "keys", "echo_ms"):
                    result[key] += one[key]
                result["uncertainty_ms"] = max(result["uncertainty_ms"], one["uncertainty_ms"])
        finally:
            robot.terminate()
            robot.wait(5)
        receipts = [json.loads(line) for line in receipts_path.read_text().splitlines() if line.strip()]
        inside, transit = _in_session_ms(sorted(tmp.glob("*.mcap")), receipts)
    receipts.sort(key=lambda r: r["monotonic"])
    taps, tap_ops = _latencies(result["taps"], receipts)
    keys, key_ops = _latencies(result["keys"], receipts)
    baseline = result["echo_ms"]
    emit("wizard_page_tap_to_robot_command", "ms", taps, goal="p99 within 5 ms of the baseline's p99",
         path="Chromium click (page clock) -> session WebSocket -> runner -> zmq -> fake robot process receipt",
         first_received=dict(tap_ops), clock_sync_uncertainty_ms=round(result["uncertainty_ms"], 3))
    emit("wizard_key_to_robot_command", "ms", keys, path="pty write -> console -> runner -> zmq -> fake robot "
         "process receipt", first_received=dict(key_ops))
    emit("wizard_page_websocket_roundtrip_baseline", "ms", baseline, path="page -> session -> page (echo)")
    emit("wizard_pause_to_stop_sent_in_session", "ms", inside, path="/wizard pause accepted -> /robot/command stop "
         "published (session clock, from the logs): the part of both figures above spent in the session")
    emit("wizard_stop_published_to_robot_received", "ms", transit, path="/robot/command stop published (event.wall) "
         "-> the fake robot's receipt (its wall clock): session -> zmq -> robot process")


def _in_session_ms(logs: list[Path], receipts: list[dict[str, Any]]) -> tuple[list[float], list[float]]:
    """From the logs: pause accepted → stop published (session clock), and stop published → received by
    the robot (wall clocks of the two processes: event.wall and the receipt's)."""
    from runtime.core.events import ROBOT_COMMAND, WIZARD
    from runtime.log.reader import read_log

    inside: list[float] = []
    transit: list[float] = []
    for path in logs:
        events = read_log(path).events
        for i, event in enumerate(events):
            if event.topic == WIZARD and event.data["action"] == "pause" and event.data["accepted"]:
                stop = next((e for e in events[i:] if e.topic == ROBOT_COMMAND and e.data["op"] == "stop"), None)
                if stop is None:
                    continue
                inside.append((stop.t - event.t) * 1000)
                got = next((r for r in receipts if r["id"] == stop.data["id"] and r["wall"] >= stop.wall - 1), None)
                if got is not None:
                    transit.append((got["wall"] - stop.wall) * 1000)
    return inside, transit


if __name__ == "__main__":
    run()
