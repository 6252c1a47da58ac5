"""Exit paths found by the second audit: SIGTERM on the virtual clock, and blocking work at the
session's start and end (the rerun view's process) that must not stall the robot link's heartbeat."""
from __future__ import annotations

import asyncio
import signal
import subprocess
import time
from pathlib import Path
from collections.abc import AsyncIterator
from types import SimpleNamespace
from typing import Any

from conftest import CLI, REPO, SCENARIOS, wait_until

from runtime.log.reader import read_log
from runtime.session.run import _off_the_loop


def test_sigterm_ends_a_virtual_clock_session_like_ctrl_c(tmp_path: Path) -> None:
    """Exit 130 and a log whose last word is 'interrupted' (it used to die with 143, output lost)."""
    proc = subprocess.Popen([*CLI, "run", str(SCENARIOS / "storytelling.toml"), "--clock", "virtual", "--wizard",
                             "simulated", "--robot", "fake", "--log-dir", str(tmp_path), "--rerun",
                             f"save={tmp_path / 'view.rrd'}"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    # The log exists from the start; the view's process then takes about a second to be ready.
    assert wait_until(lambda: any(tmp_path.glob("*.mcap")), timeout=60, interval=0.02)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, out + err
    assert "nao-session: interrupted" in err and "Traceback" not in err
    log = read_log(next(tmp_path.glob("*.mcap")))
    ends = [e.data for e in log.events if e.topic == "/session" and e.data.get("kind") == "end"]
    assert ends == [{"kind": "end", "outcome": "interrupted"}]


def test_blocking_work_off_the_loop_lets_other_tasks_run() -> None:
    async def scenario() -> tuple[str, int]:
        ticks = 0

        async def heartbeat() -> None:
            nonlocal ticks
            while True:
                await asyncio.sleep(0.01)
                ticks += 1

        beating = asyncio.ensure_future(heartbeat())
        real_clock = SimpleNamespace(clock=SimpleNamespace(virtual=False))
        result = await _off_the_loop(real_clock, lambda: (time.sleep(0.3), "closed")[1])  # type: ignore[arg-type]
        beating.cancel()
        return result, ticks

    result, ticks = asyncio.run(scenario())
    assert result == "closed" and ticks >= 3   # the loop went on beating while the work blocked


def test_work_abandoned_by_a_cancelled_session_is_handed_back() -> None:
    async def scenario() -> list[str]:
        handed_back: list[str] = []
        real_clock = SimpleNamespace(clock=SimpleNamespace(virtual=False))
        starting = asyncio.ensure_future(_off_the_loop(real_clock, lambda: (time.sleep(0.2), "view")[1],  # type: ignore[arg-type]
                                                       abandoned=handed_back.append))
        await asyncio.sleep(0.05)
        starting.cancel()                       # Ctrl-C while the view's process was starting
        try:
            await starting
        except asyncio.CancelledError:
            pass
        return handed_back

    assert asyncio.run(scenario()) == ["view"]   # so the caller closes what was opened


def test_a_background_task_that_dies_is_reported_and_pauses_the_session(tmp_path: Path) -> None:
    """The robot-link follower's event stream breaks mid-session: the log says so, the session
    pauses (robot stopped), and the wizard can still end it; nothing vanishes silently."""
    from runtime.core.events import ROBOT_COMMAND, SESSION
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions
    from runtime.session.run import execute

    def on_start(parts: Any, runner: Any) -> None:
        async def broken_stream() -> AsyncIterator[dict[str, Any]]:
            await asyncio.sleep(5.0)   # well into the session (virtual time)
            raise ConnectionError("event stream broke")
            yield {}

        parts.robot.events = broken_stream  # the fault injected: the follower's stream dies

        class AbortWhenPaused:
            def on_event(self, event: Any) -> None:
                if event.topic == SESSION and event.data.get("kind") == "pause":
                    asyncio.get_running_loop().call_later(1.0, lambda: (runner.wizard_input("abort"),
                                                                        runner.wizard_input("confirm_abort")))

        parts.bus.subscribe(AbortWhenPaused())

    result = execute(SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), wizard="simulated",
                                    clock="virtual", seed=3, log_dir=tmp_path, console=False, on_start=on_start))
    assert result.outcome == "aborted"
    events = read_log(result.log_path).events  # type: ignore[arg-type]
    session = [(e.t, e.data) for e in events if e.topic == SESSION]
    warning = next((t, d) for t, d in session if d["kind"] == "warning")
    assert "robot-link follower stopped (ConnectionError: event stream broke)" in warning[1]["reason"]
    assert warning[0] >= 5.0
    pause = next((t, d) for t, d in session if d["kind"] == "pause")
    assert pause[1]["reason"] == warning[1]["reason"] and pause[0] == warning[0]
    stops = [e.t for e in events if e.topic == ROBOT_COMMAND and e.data.get("op") == "stop"]
    assert any(pause[0] <= t < pause[0] + 1.0 for t in stops), "the pause stops the robot"


def test_a_closed_output_pipe_neither_stops_the_session_nor_tears_its_log(tmp_path: Path) -> None:
    """`nao-session run … 2>&1 | head -2`: the console's and the warnings' writes fail once head has
    gone. They used to raise through the end of the session, so the log was never closed (torn,
    0 intact events). Now the session ends as it would and its log is complete."""
    import shlex

    command = [*CLI, "run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual",
               "--seed", "3", "--log-dir", str(tmp_path)]
    done = subprocess.run(["sh", "-c", f"{shlex.join(command)} 2>&1 | head -2"], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert len(done.stdout.splitlines()) == 2
    assert wait_until(lambda: any(tmp_path.glob("*.mcap")), timeout=30, interval=0.05)
    (path,) = tmp_path.glob("*.mcap")
    assert wait_until(lambda: not read_log(path).damaged, timeout=30, interval=0.2), "the log was left torn"
    log = read_log(path)
    assert [e.data for e in log.events if e.topic == "/session" and e.data.get("kind") == "end"] == \
        [{"kind": "end", "outcome": "finished"}]


def test_an_internal_error_exits_1_through_the_cli_with_a_crash_report_without_the_name(tmp_path: Path) -> None:
    """README: exit code 1 for an internal error. The real command line in its own process, with a
    bug planted in the robot backend (tests/_bug_run.py): exit 1, one line on stderr naming the
    crash report and no traceback, the report without the child's name, the log closed with the
    robot stopped and both screens black."""
    import sys

    done = subprocess.run([sys.executable, str(REPO / "tests" / "_bug_run.py"), "Quintessa", "run",
                           str(SCENARIOS / "smoke.toml"), "--clock", "virtual", "--wizard", "simulated",
                           "--robot", "fake", "--seed", "1", "--child-name", "Quintessa", "--log-dir", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and "Quintessa" not in done.stderr + done.stdout
    (report,) = tmp_path.glob("*.crash.txt")
    assert f"nao-session: internal error (ZeroDivisionError); the robot was stopped safely; details in {report}" \
        in done.stderr
    text = report.read_text()
    assert "Traceback" in text and "ZeroDivisionError: a bug while talking to [Name]" in text
    assert "Quintessa" not in text
    (log_path,) = tmp_path.glob("*.mcap")
    log = read_log(log_path)
    assert not log.damaged and "Quintessa" not in str(log.events)
    assert [s["kind"] for s in log.topic("/session")][-2:] == ["error", "end"]
    assert log.topic("/session")[-1] == {"kind": "end", "outcome": "error"}
    assert [c["op"] for c in log.topic("/robot/command")][-1] == "stop"
    assert [c["op"] for c in log.topic("/screen/command")][-2:] == ["black", "black"]
    assert "(error," in done.stdout
