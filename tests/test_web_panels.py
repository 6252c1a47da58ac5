"""The wizard's and the coder's web panels (issue 15) and the wizard–coder agreement of §2.4.1.

The browser tests run real sessions (`python -m runtime.cli run`, real clock, the fake robot in its
own process) driven from the pages alone, in Debian's chromium through Playwright, and read the
MCAP log back. κ is checked against scikit-learn's `cohen_kappa_score` (test extra only) and on a
hand-made log with a known answer.
"""
from __future__ import annotations

import asyncio
import json
import os
import shutil
import sys
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from runtime.analysis.agreement import Agreement, success_pairs
from runtime.core.bus import EventBus
from runtime.core.clock import SessionClock
from runtime.core.events import CODER, SESSION, STORY, TASK_INSTANCE, TASK_PROGRESS, WIZARD, WIZARD_PROMPT
from runtime.log.reader import read_log
from runtime.log.writer import McapRecorder
from runtime.session.coder import CoderLog
from tests.conftest import CLI, REPO, SCENARIOS, FakeRobotProcess, end_session, free_port
from tests.test_browser_screens import CHROMIUM, CHROMIUM_FLAGS, STORY_MEDIA, browser_test

TOKEN = "panel-test-token"
ENV = {**os.environ, "NAO_SCREENS_TOKEN": TOKEN}
WIZARD_BUTTONS = ("Success", "Pause", "Resume", "Skip", "Abort", "Confirm abort", "Cancel abort", "Child answered",
                  "Parent answered", "Imitation 1", "Imitation 2", "Imitation 3", "Mark", "Confirm")


# --- κ against an independent computation, and on a hand-made log -----------------------------------
@pytest.mark.filterwarnings("ignore::UserWarning")  # scikit-learn's notes on one-label samples
def test_kappa_matches_scikit_learn() -> None:
    from sklearn.metrics import cohen_kappa_score

    rng = np.random.default_rng(15)
    for _ in range(200):
        n = int(rng.integers(2, 60))
        wizard = rng.choice([1, 2, 3, 4, 5], size=n)
        coder = np.where(rng.random(n) < 0.7, wizard, rng.choice([0, 1, 2, 3, 4, 5], size=n))
        agreement = Agreement(tuple(zip(wizard.tolist(), coder.tolist(), strict=True)))
        expected = cohen_kappa_score(wizard, coder)
        if np.isnan(expected):
            assert agreement.kappa is None
        else:
            assert agreement.kappa == pytest.approx(expected, abs=1e-12)
        assert sum(map(sum, agreement.confusion())) == n


def _instance(index: int, success_trial: int | None, **extra: Any) -> dict[str, Any]:
    return {"task": "JATT", "phase": "main", "index": index, "mode": "therapy", "screen": "left",
            "plan": [1, 2, 3, 4], "executed": [1, 2, 3, 4][: success_trial or 4],
            "success_trial": success_trial, "success_level": success_trial, **extra}


def _tap(index: int, trial: int, attributed: str = "running") -> dict[str, Any]:
    return {"action": "success", "attributed": attributed, "task": "JATT", "phase": "main", "index": index,
            "trial": trial}


def hand_made_log(path: Path) -> None:
    """Five coded instances with a known κ (and a skipped one, and a stray tap, that do not count):

    wizard 2, coder 2 | wizard 3, coder none → 0 | wizard none → 5, coder none → 5 |
    wizard none → 5, coder 1 | wizard 1, coder 1 (within the grace window)
    n 5, p_o 3/5; marginals wizard {1:1, 2:1, 3:1, 5:2}, coder {0:1, 1:2, 2:1, 5:1};
    p_e (1·2 + 1·1 + 2·1)/25 = 0.2; κ = (0.6 − 0.2)/(1 − 0.2) = 0.5.
    Imitation: wizard 1 / coder 1, wizard 2 / coder 3, wizard 3 / not coded → 0:
    p_o 1/3; marginals wizard {1:1, 2:1, 3:1}, coder {0:1, 1:1, 3:1}; p_e (1·1 + 1·1)/9 = 2/9;
    κ = (1/3 − 2/9)/(7/9) = 1/7.
    """
    async def main() -> None:
        bus = EventBus(SessionClock(asyncio.get_running_loop(), virtual=True))
        recorder = McapRecorder(path, metadata={"session_id": "hand-made"})
        bus.subscribe(recorder)
        bus.publish(CODER, _tap(1, 2))
        bus.publish(TASK_INSTANCE, _instance(1, 2))
        bus.publish(TASK_INSTANCE, _instance(2, 3))
        bus.publish(TASK_INSTANCE, _instance(3, None))
        bus.publish(CODER, _tap(4, 1))
        bus.publish(TASK_INSTANCE, _instance(4, None))
        bus.publish(TASK_INSTANCE, _instance(5, 1))
        bus.publish(CODER, {**_tap(5, 1, "grace"), "late_s": 0.4})
        bus.publish(CODER, _tap(5, 3))  # a second tap for one instance: the first counts
        bus.publish(CODER, {"action": "success", "attributed": "none"})  # nothing to code: not a pair
        bus.publish(TASK_INSTANCE, _instance(6, None, skipped=True))
        for part, wizard, coder in (("p1", 1, 1), ("p2", 2, 3), ("p3", 3, None)):
            if coder is not None:
                bus.publish(CODER, {"action": "imitation", "value": coder, "attributed": "running", "part": part})
            bus.publish(STORY, {"part": part, "kind": "imitation", "imitation": "clap", "coding": wizard})
        recorder.close()

    from runtime.core.clock import run_with_clock

    run_with_clock(main, virtual=True)


def test_report_kappa_on_a_hand_made_log(tmp_path: Path) -> None:
    log = tmp_path / "hand.mcap"
    hand_made_log(log)
    result = subprocess.run([*CLI, "report", str(log), "--json"], capture_output=True, text=True, timeout=60,
                            cwd=REPO)
    assert result.returncode == 0, result.stderr
    agreement = json.loads(result.stdout)["agreement"][str(log)]
    success = agreement["success"]
    assert success["n"] == 5 and success["kappa"] == pytest.approx(0.5)
    assert success["observed"] == pytest.approx(0.6) and success["chance"] == pytest.approx(0.2)
    assert success["labels"] == [0, 1, 2, 3, 5]
    assert success["confusion"] == [[0, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, 1, 0, 0], [1, 0, 0, 0, 0],
                                    [0, 1, 0, 0, 1]]
    imitation = agreement["imitation"]
    assert imitation["n"] == 3 and imitation["kappa"] == pytest.approx(1 / 7)
    text = subprocess.run([*CLI, "report", str(log), str(log)], capture_output=True, text=True, timeout=60,
                          cwd=REPO)
    assert "success trial: κ = 0.500, n = 5" in text.stdout, text.stdout
    assert "all logs" not in text.stdout  # one log given twice is counted once (report reads each session once)


# --- the coder's taps: the attribution rule ----------------------------------------------------------
def test_coder_taps_count_for_the_running_trial_or_within_the_grace_window() -> None:
    async def main() -> list[dict[str, Any]]:
        clock = SessionClock(asyncio.get_running_loop(), virtual=True)
        bus = EventBus(clock)
        coder = CoderLog(bus, grace_s=1.5)
        bus.subscribe(coder)
        keys = {"task": "NAME", "phase": "assessment", "index": 1}
        taps = [coder.tap("success")]  # before any trial
        bus.publish(TASK_PROGRESS, {**keys, "kind": "trial_started", "trial": 1})
        taps.append(coder.tap("success"))
        bus.publish(TASK_PROGRESS, {**keys, "kind": "trial_ended", "trial": 1})
        await clock.sleep(1.0)
        taps.append(coder.tap("success"))
        await clock.sleep(0.6)
        taps.append(coder.tap("success"))
        bus.publish(WIZARD_PROMPT, {"kind": "imitation", "imitation": "clap"})
        bus.publish(STORY, {"part": "p6", "kind": "imitation", "text": "Clap!"})
        assert coder.imitation_open
        taps.append(coder.tap("imitation", 2))
        bus.publish(STORY, {"part": "p6", "kind": "imitation", "coding": 1})
        await clock.sleep(1.4)
        assert coder.imitation_open  # the page keeps Imitation 1/2/3 through the grace window
        taps.append(coder.tap("imitation", 3))
        await clock.sleep(0.2)
        assert not coder.imitation_open
        return taps

    from runtime.core.clock import run_with_clock

    before, running, grace, late, imitation, imitation_grace = run_with_clock(main, virtual=True)
    assert before == {"action": "success", "attributed": "none"}
    assert running == {"action": "success", "attributed": "running", "task": "NAME", "phase": "assessment",
                       "index": 1, "trial": 1}
    assert grace["attributed"] == "grace" and grace["trial"] == 1 and grace["late_s"] == pytest.approx(1.0)
    assert late["attributed"] == "none"  # 1.6 s after the end: beyond the 1.5 s window
    assert imitation == {"action": "imitation", "value": 2, "attributed": "running", "imitation": "clap",
                         "part": "p6"}
    assert imitation_grace["attributed"] == "grace" and imitation_grace["part"] == "p6"


# --- options ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("options", "expected"), [
    (["--wizard", "tablet"], "--wizard: unknown wizard 'tablet'"),
    (["--wizard", "web:eighty"], "--wizard: bad port 'eighty'"),
    (["--wizard", "web", "--coder", "paper"], "--coder: unknown coder 'paper'"),
    (["--wizard", "web:9000", "--screens", "browser:9001"], "--wizard: the browser screens' server"),
    (["--wizard", "web", "--clock", "virtual"], "--clock: virtual time needs --wizard simulated"),
])
def test_bad_panel_options_are_clear_user_errors(options: list[str], expected: str) -> None:
    result = subprocess.run([*CLI, "run", str(SCENARIOS / "smoke.toml"), *options], capture_output=True, text=True,
                            timeout=60, cwd=REPO)
    assert result.returncode == 2 and expected in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_receiver_scenarios_have_no_coder_page() -> None:
    result = subprocess.run([*CLI, "run", str(SCENARIOS / "receiver_training.toml"), "--wizard", "web",
                             "--coder", "web"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert result.returncode == 2 and "--coder: receiver scenarios have no coder's page" in result.stderr


# --- real sessions driven from the pages ---------------------------------------------------------------
STORY_TOML = """
title = "Panels test"
theme_clip = "media/theme.webm"
theme_duration_s = 15.0
[greeting]
introduction = "Hello!"
ask_name = "What is your name?"
[farewell]
text = "Goodbye!"
[[parts]]
id = "a"
still = "media/a.png"
clip = "media/a.webm"
narration = ["One."]
[parts.imitation]
kind = "cover_eyes"
prompt = "Cover your eyes!"
praise = "Well done!"
[[parts]]
id = "b"
still = "media/b.png"
clip = "media/b.webm"
narration = ["Two."]
"""


def panel_scenario(tmp_path: Path) -> Path:
    import shutil

    story = tmp_path / "story"
    (story / "media").mkdir(parents=True)
    for name, source in (("a.png", "p01.png"), ("b.png", "p02.png"), ("a.webm", "p01.webm"),
                         ("b.webm", "p02.webm"), ("theme.webm", "theme.webm")):
        shutil.copy(STORY_MEDIA / source, story / "media" / name)
    (story / "story.toml").write_text(STORY_TOML, encoding="utf-8")
    path = tmp_path / "scenario.toml"
    path.write_text('[session]\ntitle = "Panels"\nstory = "story/story.toml"\nspeech_speed = 200\n'
                    "[timing]\ntrial_timeout_s = 1.0\nname_task_after_s = 0.5\nblack_between_parts_s = 0.2\n"
                    "ask_name_again_after_s = 3.0\nimitation_coding_window_s = 6.0\npause_between_lines_s = 0.0\n"
                    "[assessment]\nparts = 1\n[main]\nparts = 1\nmodes = [\"explore\"]\n"
                    "[theme]\nbefore_main = false\nat_farewell = false\n", encoding="utf-8")
    return path


@contextmanager
def session(tmp_path: Path, scenario: Path, *options: str) -> Iterator[tuple[subprocess.Popen[str], int]]:
    """A real-clock session on the fake robot process, its panels on their own port."""
    port = free_port()
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()
    proc = subprocess.Popen([*CLI, "run", str(scenario), "--wizard", f"web:{port}", *options, "--robot",
                             f"fake+{robot.address}", "--clock", "real", "--log-dir", str(tmp_path), "--seed", "5"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        assert proc.stderr is not None
        assert f"wizard page: http://127.0.0.1:{port}/wizard?token={TOKEN}" in proc.stderr.readline()
        yield proc, port
    finally:
        end_session(proc, robot)


def refused_without_token(port: int, path: str) -> int:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as response:
            return int(response.status)
    except urllib.error.HTTPError as exc:
        return exc.code


def button(page: Any, name: str) -> Any:
    return page.get_by_role("button", name=name, exact=True)


def text_of(page: Any, element: str) -> str:
    return str(page.locator(f"#{element}").text_content() or "")


def drive(proc: subprocess.Popen[str], wizard: Any, coder: Any, timeout: float = 150.0) -> set[Any]:
    """The wizard answers the greeting, codes the imitation and gives a success at the second trial of
    each assessment instance; the coder taps just after each (within the grace window). In the main
    phase the wizard codes no success and the coder alone taps at JATT's first trial (a disagreement)."""
    done: set[Any] = set()
    started = time.monotonic()
    resumed_at = 0.0
    while proc.poll() is None and time.monotonic() - started < timeout:
        waiting, task, trial = text_of(wizard, "waiting"), text_of(wizard, "task"), text_of(wizard, "trial")
        phase = text_of(wizard, "phase")
        if "robot link" in text_of(wizard, "paused"):
            # A loaded machine (the suite's other worker, Chromium) can starve the robot process past
            # the 1 s link timeout: the session pauses, as it must, and the wizard resumes it.
            if time.monotonic() - resumed_at > 0.5:
                button(wizard, "Resume").click()
                resumed_at = time.monotonic()
        elif "answer its name" in waiting and "name" not in done:
            button(wizard, "Child answered").click()
            done.add("name")
        elif "code the imitation" in waiting and "imitation" not in done:
            assert button(coder, "Imitation 2").is_visible()
            button(wizard, "Imitation 2").click()
            button(coder, "Imitation 2").click()
            done.add("imitation")
        elif phase == "main" and task.startswith("JATT") and trial == "1" and "coder alone" not in done:
            button(coder, "Success").click()
            done.add("coder alone")
        elif phase == "assessment" and trial == "2" and text_of(wizard, "timeout").endswith(" s") \
                and (phase, task) not in done:
            button(wizard, "Success").click()
            time.sleep(0.2)
            button(coder, "Success").click()
            done.add((phase, task))
        time.sleep(0.05)
    return done


@browser_test
def test_a_session_driven_from_the_wizard_page_with_a_coder(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright
    from sklearn.metrics import cohen_kappa_score

    with session(tmp_path, panel_scenario(tmp_path), "--coder", "web") as (proc, port):
        assert refused_without_token(port, "/wizard") == 403
        assert refused_without_token(port, "/ws/coder?token=wrong") == 403
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            wizard = browser.new_page()
            wizard.goto(f"http://127.0.0.1:{port}/wizard?token={TOKEN}")
            second = browser.new_page()
            second.goto(f"http://127.0.0.1:{port}/wizard?token={TOKEN}")
            coder = browser.new_page()
            coder.goto(f"http://127.0.0.1:{port}/coder?token={TOKEN}")
            for name in WIZARD_BUTTONS:
                assert button(wizard, name).count() == 1, name
            assert "read-only" in text_of(second, "role") and button(second, "Success").is_disabled()
            assert "controlling" in text_of(wizard, "role") and button(wizard, "Success").is_enabled()
            assert button(coder, "Success").count() == 1 and button(coder, "Skip").count() == 0
            assert not coder.locator("#plan").is_visible()  # the plan could bias the coder
            done = drive(proc, wizard, coder)
            out, err = proc.communicate(timeout=60)
            assert "the session has ended" in text_of(wizard, "role")
            browser.close()
    assert proc.returncode == 0, out + err
    assert {"name", "imitation", "coder alone"} <= done and len(done) == 5, done
    log = read_log(next(tmp_path.glob("*.mcap")))
    inputs = [e.data for e in log.events if e.topic == WIZARD]
    accepted = {d["action"] for d in inputs if d["accepted"] and d["source"] == "web"}
    assert {"child_answered", "imitation", "success"} <= accepted, inputs
    assert all(d["source"] == "web" for d in inputs)
    refusals = [e.data["reason"] for e in log.events if e.topic == SESSION and "page refused" in e.data.get("reason", "")]
    assert any("/wizard" in r for r in refusals) and all(TOKEN not in r and "wrong" not in r for r in refusals)
    taps = [e.data for e in log.events if e.topic == CODER]
    successes = [t for t in taps if t["action"] == "success"]
    assert [(t["phase"], t["trial"]) for t in successes] == [("assessment", 2), ("assessment", 2), ("main", 1)], taps
    assert all(t["attributed"] in ("running", "grace") for t in successes), taps
    assert any(t["action"] == "imitation" and t["value"] == 2 and t["part"] == "a" for t in taps), taps
    report = subprocess.run([*CLI, "report", str(log.path), "--json"], capture_output=True, text=True, timeout=60,
                            cwd=REPO)
    agreement = json.loads(report.stdout)["agreement"][str(log.path)]
    pairs = success_pairs(log.events)
    instances = [e for e in log.events if e.topic == TASK_INSTANCE]
    assert agreement["success"]["n"] == len(instances) == len(pairs)
    wizard_values, coder_values = zip(*pairs, strict=True)
    expected = cohen_kappa_score(wizard_values, coder_values)
    assert sorted(pairs) == [(2, 2), (2, 2), (5, 1), (5, 5)]
    assert agreement["success"]["kappa"] == pytest.approx(expected) and 0 < expected < 1
    assert agreement["imitation"]["n"] == 1 and agreement["imitation"]["confusion"] == [[1]]


@browser_test
def test_the_wizard_page_closed_mid_trial_pauses_the_session(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    with session(tmp_path, panel_scenario(tmp_path)) as (proc, port):
        url = f"http://127.0.0.1:{port}/wizard?token={TOKEN}"
        assert proc.stderr is not None  # with the web wizard alone, nothing starts before its page is there
        assert proc.stderr.readline().strip() == ("nao-session: waiting for the wizard page: "
                                                  f"http://127.0.0.1:{port}/wizard?token=… (printed at start)")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            wizard = browser.new_page()
            opened = time.time()
            wizard.goto(url)
            started = time.monotonic()
            while "answer its name" not in text_of(wizard, "waiting") and time.monotonic() - started < 60:
                time.sleep(0.05)
            button(wizard, "Child answered").click()
            while text_of(wizard, "trial") == "—" and time.monotonic() - started < 90:
                time.sleep(0.05)
            assert text_of(wizard, "trial") != "—", "no trial started"
            wizard.close()  # the tab closed mid-trial
            time.sleep(3.5)
            again = browser.new_page()
            again.goto(url)
            again.locator("#paused").wait_for(state="visible", timeout=10_000)
            assert "wizard page lost" in text_of(again, "paused")
            assert "controlling" in text_of(again, "role")
            button(again, "Resume").click()
            again.wait_for_function("!document.getElementById('paused').textContent", timeout=10_000)
            button(again, "Abort").click()
            button(again, "Confirm abort").click()
            out, err = proc.communicate(timeout=60)
            browser.close()
    assert proc.returncode == 0, out + err
    log = read_log(next(tmp_path.glob("*.mcap")))
    session_events = [e for e in log.events if e.topic == SESSION]
    pause = next(e for e in session_events if e.data["kind"] == "pause")
    assert pause.data["reason"] == "wizard page lost"
    resume = next(e for e in session_events if e.data["kind"] == "resume")
    inputs = [e for e in log.events if e.topic == WIZARD and e.data["source"] == "web"]
    resumed_by = next(e for e in inputs if e.data["action"] == "resume")
    assert resumed_by.data["accepted"] and resumed_by.t <= resume.t and resume.t - pause.t > 0.5
    assert [e.data["action"] for e in inputs][-2:] == ["abort", "confirm_abort"]
    assert session_events[-1].data == {"kind": "end", "outcome": "aborted"}
    first_phase = next(e for e in log.events if e.topic == "/phase")
    assert first_phase.wall >= opened, "the session started before the wizard's page was there"


@browser_test
def test_the_receiver_operator_gets_the_same_page_with_their_keys(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    port = free_port()
    proc = subprocess.Popen([*CLI, "run", str(SCENARIOS / "receiver_training.toml"), "--wizard", f"web:{port}",
                             "--clock", "real", "--log-dir", str(tmp_path), "--seed", "2"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        assert proc.stderr is not None and "wizard page: http" in proc.stderr.readline()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/wizard?token={TOKEN}")
            for name in ("End robot", "Code 0", "Code 1", "Code 2", "Code 3", "Back", "Pause", "Resume", "Abort",
                         "Confirm abort", "Cancel abort", "Mark"):
                assert button(page, name).count() == 1, name
            assert button(page, "Success").count() == 0
            button(page, "Mark").click()
            button(page, "Abort").click()
            button(page, "Confirm abort").click()
            out, err = proc.communicate(timeout=60)
            browser.close()
    finally:
        end_session(proc)
    assert proc.returncode == 0, out + err
    log = read_log(next(tmp_path.glob("*.mcap")))
    inputs = [e.data for e in log.events if e.topic == WIZARD]
    assert [(d["action"], d["accepted"], d["source"]) for d in inputs][-3:] == [
        ("mark", True, "web"), ("abort", True, "web"), ("confirm_abort", True, "web")]


@browser_test
@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_keyboard_and_web_together(tmp_path: Path) -> None:
    """`--wizard keyboard,web`: the console in a terminal (tmux) and the page take inputs alike; an
    abort asked on the page is confirmed at the keyboard."""
    from playwright.sync_api import sync_playwright

    from tests.conftest import wait_until
    from tests.test_wizard_console import Tmux

    port = free_port()
    exit_file = tmp_path / "exit"
    tmux = Tmux(f"env NAO_SCREENS_TOKEN={TOKEN} PYTHONPATH={os.environ.get('PYTHONPATH', REPO)} {sys.executable} "
                f"-m runtime.cli.main run {SCENARIOS / 'smoke.toml'} --wizard keyboard,web:{port} --seed 1 "
                f"--log-dir {tmp_path}; echo $? > {exit_file}; sleep 30")
    try:
        tmux.wait_for("did the child answer its name?", 60)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/wizard?token={TOKEN}")
            page.wait_for_function("window.panelState().role === 'control'")
            button(page, "Child answered").click()
            tmux.wait_for("wizard: child_answered")
            tmux.press("m")
            page.wait_for_function("document.getElementById('messages').textContent.includes('wizard: mark')")
            button(page, "Abort").click()
            tmux.wait_for("press the abort key again")
            tmux.press("y")
            assert wait_until(exit_file.exists, 30), tmux.screen()
            browser.close()
        assert exit_file.read_text().strip() == "0"
    finally:
        tmux.kill()
    log = read_log(next(tmp_path.glob("*.mcap")))
    inputs = [(d["action"], d["accepted"], d["source"]) for d in log.topic(WIZARD)]
    assert inputs == [("child_answered", True, "web"), ("mark", True, "keyboard"), ("abort", True, "web"),
                      ("confirm_abort", True, "keyboard")], inputs


@browser_test
def test_the_panels_are_on_the_browser_screens_server_when_both_are_on(tmp_path: Path) -> None:
    """One server, one token: the coder's page next to the screen pages; the simulated wizard drives."""
    from playwright.sync_api import sync_playwright

    from tests.test_browser_screens import VIEW

    port = free_port()
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()
    proc = subprocess.Popen([*CLI, "run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--coder", "web",
                             "--robot", f"fake+{robot.address}", "--clock", "real", "--screens", f"browser:{port}",
                             "--log-dir", str(tmp_path), "--quiet", "--seed", "3"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        assert proc.stderr is not None
        lines = [proc.stderr.readline() for _ in range(3)]
        assert f"coder page: http://127.0.0.1:{port}/coder?token={TOKEN}" in lines[2], lines
        assert refused_without_token(port, "/coder") == 403
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            for screen in ("left", "right"):
                browser.new_page(viewport=VIEW).goto(f"http://127.0.0.1:{port}/screen/{screen}?token={TOKEN}")
            coder = browser.new_page()
            coder.goto(f"http://127.0.0.1:{port}/coder?token={TOKEN}")
            coder.wait_for_function("document.getElementById('trial').textContent !== '—'", timeout=90_000)
            button(coder, "Success").click()
            out, err = proc.communicate(timeout=150)
            browser.close()
    finally:
        end_session(proc, robot)
    assert proc.returncode == 0, out + err
    log = read_log(next(tmp_path.glob("*.mcap")))
    taps = [e.data for e in log.events if e.topic == CODER]
    assert len(taps) == 1 and taps[0]["attributed"] in ("running", "grace") and taps[0]["trial"] >= 1, taps
    assert {"image_shown", "black_shown"} <= {e.data["kind"] for e in log.events if e.topic == "/screen/event"}
    assert all(e.data["source"] == "simulated" for e in log.events if e.topic == WIZARD)  # the tap drove nothing
    assert any(m.get("coder") == "web" and m.get("wizard") == "simulated" for m in log.metadata.values())
