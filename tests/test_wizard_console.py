"""The wizard console in a real terminal: tmux runs it, send-keys presses the wizard's keys."""
from __future__ import annotations

import os
import shlex
import shutil
import sys
import subprocess
import uuid
from pathlib import Path

import pytest

from conftest import REPO, SCENARIOS, wait_until
from runtime.log.reader import read_log

pytestmark = pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")


class Tmux:
    """A tmux server of its own (`-L`): a server already running on the machine (another user's,
    another test run's) would start the command with *its* environment and folder, not ours."""

    def __init__(self, command: str) -> None:
        self.name = f"nao-{uuid.uuid4().hex[:8]}"
        subprocess.run([*self.tmux, "new-session", "-d", "-s", self.name, "-x", "160", "-y", "45", "-c", str(REPO),
                        command], check=True, cwd=REPO)

    @property
    def tmux(self) -> list[str]:
        return ["tmux", "-L", self.name]

    def screen(self) -> str:
        done = subprocess.run([*self.tmux, "capture-pane", "-p", "-t", self.name], capture_output=True, text=True)
        return done.stdout

    def press(self, *keys: str) -> None:
        subprocess.run([*self.tmux, "send-keys", "-t", self.name, *keys], check=True)

    def wait_for(self, text: str, timeout: float = 30.0) -> str:
        assert wait_until(lambda: text in self.screen(), timeout), f"{text!r} never shown:\n{self.screen()}"
        return self.screen()

    def kill(self) -> None:
        subprocess.run([*self.tmux, "kill-server"], capture_output=True)


def start_console(log_dir: Path, exit_file: Path, *extra: str) -> Tmux:
    """The smoke session with the keyboard wizard in a tmux terminal; its exit code goes to `exit_file`."""
    return Tmux(f"{cli_in_terminal()} run {SCENARIOS / 'smoke.toml'} --wizard keyboard --seed 1 "
                f"{' '.join(extra)} --log-dir {log_dir}; echo $? > {exit_file}; sleep 30")


def cli_in_terminal() -> str:
    """`nao-session` for a tmux command line: the interpreter and import path running the tests
    (a worktree has no .venv of its own and a system python3 lacks the dependencies), passed
    explicitly because tmux does not hand our environment on."""
    env = f"env PYTHONPATH={shlex.quote(os.environ.get('PYTHONPATH', str(REPO)))} NO_COLOR=1"
    return f"{env} {shlex.quote(sys.executable)} -m runtime.cli.main"


def test_keyboard_wizard_in_a_terminal(tmp_path: Path) -> None:
    exit_file = tmp_path / "exit"
    tmux = start_console(tmp_path, exit_file, "--child-name", "Quillon")
    try:
        screen = tmux.wait_for("did the child answer its name?")
        assert "phase: greeting" in screen and "robot link: up" in screen and "SPACE=success" in screen
        tmux.press("c")
        screen = tmux.wait_for("task: JATT #1")
        assert "mode assess" in screen and "[1] 2 3 4" in screen
        tmux.press("Space")
        tmux.wait_for("wizard: success")
        tmux.press("m")
        tmux.wait_for("wizard: mark")
        tmux.press("p")
        screen = tmux.wait_for("PAUSED")
        tmux.press("r")
        tmux.wait_for("wizard: resume")
        tmux.press("a")
        tmux.wait_for("press the abort key again")
        tmux.press("y")
        assert wait_until(exit_file.exists, 30), tmux.screen()
        assert exit_file.read_text().strip() == "0"
    finally:
        tmux.kill()
    (log_path,) = tmp_path.glob("*.mcap")
    log = read_log(log_path)
    inputs = [(w["action"], w["accepted"], w["source"]) for w in log.topic("/wizard")]
    for expected in [("child_answered", True, "keyboard"), ("success", True, "keyboard"), ("mark", True, "keyboard"),
                     ("pause", True, "keyboard"), ("resume", True, "keyboard"), ("abort", True, "keyboard"),
                     ("confirm_abort", True, "keyboard")]:
        assert expected in inputs, (expected, inputs)
    keys = {w["action"]: w["key"] for w in log.topic("/wizard")}
    assert keys["success"] == "SPACE" and keys["child_answered"] == "c"
    assert log.topic("/session")[-1] == {"kind": "end", "outcome": "aborted"}
    assert "Quillon" not in str(log.events)


def test_ctrl_c_in_the_console_stops_safely(tmp_path: Path) -> None:
    """In raw mode Ctrl-C is a key: it must still be the immediate safe stop, not an abort request."""
    exit_file = tmp_path / "exit"
    tmux = start_console(tmp_path, exit_file)
    try:
        tmux.wait_for("did the child answer its name?")
        tmux.press("C-c")
        assert wait_until(exit_file.exists, 30), tmux.screen()
        assert exit_file.read_text().strip() == "130"
    finally:
        tmux.kill()
    (log_path,) = tmp_path.glob("*.mcap")
    log = read_log(log_path)
    assert log.topic("/session")[-1] == {"kind": "end", "outcome": "interrupted"}
    assert [c["op"] for c in log.topic("/robot/command")][-1] == "stop"
    assert [c["op"] for c in log.topic("/screen/command")][-2:] == ["black", "black"]
