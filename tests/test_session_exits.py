"""Exit paths found by the second audit: SIGTERM on the virtual clock, and blocking work at the
session's start and end (the rerun view's process) that must not stall the robot link's heartbeat."""
from __future__ import annotations

import asyncio
import signal
import subprocess
import time
from pathlib import Path
from types import SimpleNamespace

from conftest import CLI, REPO, SCENARIOS, wait_until

from runtime.log.recorder import read_log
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
