"""Faults of the parts during a real-clock session: the fake robot process killed and restarted
mid-trial, the robot link frozen for seconds (SIGSTOP/SIGCONT). The session pauses and says why,
resumes from the interrupted trial when the wizard presses resume, and the log holds every event
once. Plus: bounded buffers, and a soak of back-to-back simulated sessions with flat memory.
"""
from __future__ import annotations

import asyncio
import gc
import io
import json
import os
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from conftest import REPO, SCENARIOS, FakeRobotProcess, free_port
from runtime.core.bus import EventBus
from runtime.core.clock import SessionClock, run_with_clock
from runtime.provider import simulated_child
from runtime.session.console import LineConsole
from runtime.core.events import SESSION, TASK_INSTANCE, TASK_PROGRESS, TASK_TRIAL, Event
from runtime.log.reader import LogContents, read_log
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions, SessionParts
from runtime.robots.factory import parse_robot

from runtime.session.run import run_session

FAULTS = 3
CHILD = "Quillon"
FREEZE_S = 2.5  # longer than the link timeout (1 s): the session must notice and pause

# A fake robot process with everything imported, that binds the moment it reads a line: a robot
# restarted faster than the runtime's link timeout (1 s) — no heartbeat is ever missed.
SPARE = """
import sys, zmq, zmq.asyncio, runtime.robots.fake, runtime.cli.main
runtime.cli.main.build_parser()  # imports every command module now
print("ready", flush=True)
sys.stdin.readline()
sys.exit(runtime.cli.main.main(["fake-robot", "--bind", sys.argv[1], "--time-scale", "0.25"]))
"""


class WarmSpare(FakeRobotProcess):
    def start(self) -> "WarmSpare":
        self.proc = subprocess.Popen([sys.executable, "-c", SPARE, self.address], cwd=REPO, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "ready"
        return self

    def go(self) -> None:
        assert self.proc is not None and self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        assert "listening" in self.proc.stdout.readline()


class FaultDriver:
    """Plays the wizard and the fault injector around one in-process session."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.robot = FakeRobotProcess(port, "--time-scale", "0.25").start()
        self.parts: SessionParts | None = None
        self.runner: Any = None
        self.events: list[Event] = []
        self.faults: list[dict[str, Any]] = []
        self.console = io.StringIO()

    def on_start(self, parts: SessionParts, runner: Any) -> None:
        self.parts, self.runner = parts, runner
        parts.bus.subscribe(self)
        parts.bus.subscribe(LineConsole(self.console))  # what `nao-session run --wizard simulated` prints

    def on_event(self, event: Event) -> None:
        self.events.append(event)

    async def until(self, predicate: Any, since: int = 0, timeout: float = 30.0) -> Event:
        """The first event after seq `since` matching `predicate` (already seen, or still to come)."""
        for event in self.events:
            if event.seq > since and predicate(event):
                return event
        assert self.parts is not None
        return await asyncio.wait_for(self.parts.bus.wait_for(predicate), timeout)

    async def trial_started(self, since: int = 0, **keys: Any) -> Event:
        return await self.until(lambda e: e.topic == TASK_PROGRESS and e.data["kind"] == "trial_started"
                                and all(e.data.get(k) == v for k, v in keys.items()), since)

    async def _pause_then_resume(self, fault: dict[str, Any], since: int) -> None:
        pause = await self.until(lambda e: e.topic == SESSION and e.data["kind"] == "pause", since)
        fault["pause_reason"] = pause.data.get("reason", "")
        # The trial the pause interrupted: the one the fault hit, or, on a loaded machine where a
        # warm spare took the command queued for the killed robot and answered it, the next one
        # (the runtime notices the restart at the spare's first heartbeat answer).
        running = [e for e in self.events if e.seq < pause.seq and e.topic == TASK_PROGRESS
                   and e.data["kind"] == "trial_started"]
        fault["interrupted"] = _trial_keys(running[-1])
        fault["interrupted_after_target"] = running[-1].seq >= fault["target_seq"]
        restored = await self.until(lambda e: e.topic == SESSION and e.data["kind"] == "link_restored", pause.seq)
        fault["resume_accepted"] = self.runner.wizard_input("resume", source="test")
        resumed = await self.trial_started(restored.seq)
        fault["resumed_at"] = _trial_keys(resumed)
        self.faults.append(fault)

    async def kill_and_restart(self, trial: dict[str, Any], *, at_once: bool) -> None:
        """SIGKILL the robot process mid-trial; start a new one on the same port (a warm spare: at once)."""
        how = "at once" if at_once else "from scratch"
        spare = await asyncio.to_thread(lambda: WarmSpare(self.port).start()) if at_once else None
        started = await self.trial_started(**trial)
        fault = {"kind": f"robot process killed and restarted {how}", "target": _trial_keys(started),
                 "target_seq": started.seq}
        self.robot.proc.kill()  # type: ignore[union-attr]
        await asyncio.to_thread(self.robot.proc.wait)  # type: ignore[union-attr]
        since = self.events[-1].seq
        restart = asyncio.create_task(asyncio.to_thread(self._restart, spare))
        await self._pause_then_resume(fault, since)
        await restart

    def _restart(self, spare: WarmSpare | None) -> None:
        if spare is not None:
            spare.go()
            self.robot = spare
        else:
            self.robot = FakeRobotProcess(self.port, "--time-scale", "0.25").start()

    async def freeze(self, trial: dict[str, Any]) -> None:
        """SIGSTOP the robot process mid-trial for FREEZE_S seconds (a link delayed by seconds)."""
        started = await self.trial_started(**trial)
        fault = {"kind": f"robot link frozen {FREEZE_S} s", "target": _trial_keys(started), "target_seq": started.seq}
        pid = self.robot.proc.pid  # type: ignore[union-attr]
        os.kill(pid, signal.SIGSTOP)
        asyncio.get_running_loop().call_later(FREEZE_S, os.kill, pid, signal.SIGCONT)
        await self._pause_then_resume(fault, self.events[-1].seq)

    async def inject_faults(self) -> None:
        await self.kill_and_restart({"task": "JATT", "phase": "assessment", "trial": 1}, at_once=False)
        await self.freeze({"task": "NAME", "phase": "main", "index": 1})
        await self.kill_and_restart({"task": "JATT", "phase": "main", "index": 2}, at_once=True)


def _trial_keys(event: Event) -> dict[str, Any]:
    return {k: event.data[k] for k in ("task", "phase", "index", "trial")}


@pytest.fixture(scope="module")
def faulty_session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, FaultDriver, LogContents, str]:
    log_dir = tmp_path_factory.mktemp("faults")
    driver = FaultDriver(free_port())
    options = SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), robot=parse_robot(f"fake+{driver.robot.address}"),
                             wizard="simulated", clock="real", log_dir=log_dir, console=False, seed=11, child_name=CHILD,
                             on_start=driver.on_start)

    async def main() -> Any:
        session = asyncio.create_task(run_session(options))
        while driver.parts is None:
            await asyncio.sleep(0.01)
        faults = asyncio.create_task(driver.inject_faults())
        await asyncio.wait({session, faults}, timeout=120, return_when=asyncio.FIRST_EXCEPTION)
        if not session.done():  # a fault was not handled: stop the session, then report why
            session.cancel()
            await asyncio.gather(session, return_exceptions=True)
            faults.result()
            raise AssertionError("the session did not finish within 120 s")
        faults.cancel()
        return session.result()

    try:
        with pytest.MonkeyPatch.context() as patch:
            # The simulated child answers only after the robot's action: a trial hit by a fault is
            # then always still running (its robot command unanswered) when the session notices.
            patch.setattr(simulated_child, "DURING_ACTION_SHARE", 0.0)
            result = run_with_clock(main, virtual=False)
    finally:
        driver.robot.stop()
    assert result.log_path is not None
    return result, driver, read_log(result.log_path), driver.console.getvalue()


def test_session_finishes_after_every_fault(faulty_session: Any) -> None:
    result, driver, log, _ = faulty_session
    assert result.outcome == "finished"
    assert len(driver.faults) == FAULTS
    assert not log.damaged


def test_pause_says_why_on_the_console(faulty_session: Any) -> None:
    _, driver, log, console = faulty_session
    pauses = [d for d in log.topic(SESSION) if d["kind"] == "pause"]
    assert len(pauses) == FAULTS
    for fault, pause in zip(driver.faults, pauses):
        assert "robot link" in fault["pause_reason"]
        assert f"session pause: {pause['reason']}" in console
    kinds = [d["kind"] for d in log.topic(SESSION)]
    assert kinds.count("link_lost") == kinds.count("link_restored") == kinds.count("resume") == FAULTS


def test_resumes_from_the_interrupted_trial_on_the_wizards_word(faulty_session: Any) -> None:
    _, driver, log, _ = faulty_session
    for fault in driver.faults:
        assert fault["resume_accepted"]
        assert fault["resumed_at"] == fault["interrupted"], fault["kind"]
        assert fault["interrupted_after_target"], fault  # the pause came with the fault, not before it
    trials = log.topic(TASK_TRIAL)
    for fault in driver.faults:
        runs = [t for t in trials if {k: t[k] for k in ("task", "phase", "index", "trial")} == fault["interrupted"]]
        assert [t["outcome"] for t in runs][0] == "aborted"
        assert len(runs) == 2 and runs[1]["outcome"] in ("success", "timeout")


def test_nothing_lost_or_duplicated(faulty_session: Any) -> None:
    _, _, log, _ = faulty_session
    seqs = sorted(e.seq for e in log.events)
    assert seqs == list(range(1, len(seqs) + 1))
    instances = Counter((d["task"], d["phase"], d["index"]) for d in log.topic(TASK_INSTANCE))
    assert len(instances) == 6 and set(instances.values()) == {1}
    finished = Counter((t["task"], t["phase"], t["index"], t["trial"]) for t in log.topic(TASK_TRIAL)
                       if t["outcome"] != "aborted")
    assert set(finished.values()) == {1}, "a trial was logged twice"
    for d in log.topic(TASK_INSTANCE):  # the instance's executed levels count each trial once
        executed = [t for t in log.topic(TASK_TRIAL) if (t["task"], t["phase"], t["index"]) ==
                    (d["task"], d["phase"], d["index"]) and t["outcome"] != "aborted"]
        assert len(executed) == len(d["executed"])
    ids = [d["id"] for d in log.topic("/robot/command")]
    assert len(ids) == len(set(ids))


def test_the_name_stays_out_of_a_faulty_sessions_log_and_console(faulty_session: Any) -> None:
    result, _, _, console = faulty_session
    from runtime.log.reader import intact_records

    data = result.log_path.read_bytes()
    records = [repr(vars(r)) for r in intact_records(data, [])]
    assert any("[Name]" in r for r in records)
    assert not any(CHILD in r for r in records) and CHILD.encode() not in data and CHILD not in console


# --- soak ---------------------------------------------------------------------------------------------

SOAK_SESSIONS = 200  # benchmarks/bench_soak.py runs 1,000


def soak(n: int, log_dir: Path, warmup: int = 50) -> dict[str, float]:
    """Run `n` simulated smoke sessions back to back in this process; live objects and RSS after the
    warm-up and at the end."""
    from benchmarks.bench_soak import _rss_kb
    from runtime.session.run import execute

    scenario = load_scenario(SCENARIOS / "smoke.toml")
    marks: list[tuple[int, int]] = []
    for i in range(n):
        options = SessionOptions(program=scenario, wizard="simulated", clock="virtual",
                                 log_dir=log_dir, console=False, seed=i)
        assert execute(options).outcome == "finished"
        if i + 1 in (warmup, n):
            gc.collect()
            marks.append((len(gc.get_objects()), _rss_kb()))
    (objects_0, rss_0), (objects_1, rss_1) = marks
    return {"sessions": n, "live_objects_after_warmup": objects_0, "live_objects_at_end": objects_1,
            "rss_after_warmup_kb": rss_0, "rss_at_end_kb": rss_1,
            "rss_growth_per_session_b": round((rss_1 - rss_0) * 1024 / (n - warmup), 1)}


@pytest.mark.slow
def test_soak_back_to_back_sessions_flat_memory(tmp_path: Path) -> None:
    # In a fresh interpreter: the process's RSS is the measure, and a pytest-xdist worker holds
    # whatever its earlier tests left running (threads of libqi, browsers), which allocate meanwhile.
    code = (f"import json, sys; sys.path[:0] = [{str(REPO)!r}, {str(REPO / 'tests')!r}]\n"
            "from pathlib import Path\nfrom tests.test_faults import soak\n"
            f"print(json.dumps(soak({SOAK_SESSIONS}, Path({str(tmp_path)!r}))))")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    figures = json.loads(done.stdout.splitlines()[-1])
    print("soak:", json.dumps(figures))
    assert len(list(tmp_path.glob("*.mcap"))) == SOAK_SESSIONS
    assert figures["live_objects_at_end"] - figures["live_objects_after_warmup"] < 100, figures
    assert figures["rss_growth_per_session_b"] < 4096, figures
