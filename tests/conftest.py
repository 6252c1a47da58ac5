"""Shared fixtures: the repository's scenarios, free ports, a fake robot in its own process."""
from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "scenarios"
STORY = REPO / "stories" / "pip-learns-to-fly" / "story.toml"
CLI = [sys.executable, "-m", "runtime.cli.main"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def nao_session(*args: str, timeout: float = 120, **kw: object) -> subprocess.CompletedProcess[str]:
    """Run the real command line in a subprocess."""
    kw.setdefault("cwd", REPO)
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, **kw)  # type: ignore[call-overload]


def nao_session_here(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    """The same command line, in this process: for commands that only read files and print
    (validate, inspect, report), where a new interpreter is not the thing tested. Same exit code
    and output as `nao_session` (argparse's exit 2 included)."""
    import contextlib
    import io

    from runtime.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(cwd), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess([*CLI, *args], code, out.getvalue(), err.getvalue())


def end_session(proc: subprocess.Popen[str], robot: FakeRobotProcess | None = None) -> None:
    """A test's session process gone whatever happened (killed if still running), then its robot."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    if robot is not None:
        robot.stop()


class FakeRobotProcess:
    def __init__(self, port: int, *extra: str) -> None:
        self.port = port
        self.address = f"tcp://127.0.0.1:{port}"
        self.extra = extra
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> "FakeRobotProcess":
        self.proc = subprocess.Popen([*CLI, "fake-robot", "--bind", self.address, *self.extra], cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()  # "fake-robot: listening on …"
        assert "listening" in line, line + (self.proc.stderr.read() if self.proc.stderr else "")
        return self

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)

    def state(self) -> dict:
        """Ask the running fake robot for its state over the real protocol."""
        import json

        import zmq

        ctx = zmq.Context()
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, 3000)
        sock.connect(self.address)
        try:
            sock.send(json.dumps({"type": "state"}).encode())
            while True:
                reply = json.loads(sock.recv())
                if reply.get("type") == "state":
                    return reply
        finally:
            sock.close(0)
            ctx.term()


@pytest.fixture
def fake_robot() -> Iterator[FakeRobotProcess]:
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()
    try:
        yield robot
    finally:
        robot.stop()


@pytest.fixture(autouse=True)
def _no_color(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NO_COLOR", "1")


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.05) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return False


os.environ.setdefault("PYTHONUNBUFFERED", "1")


def smoke_variant(tmp_path: Path, name: str, *replacements: tuple[str, str]) -> Path:
    """scenarios/smoke.toml with some text replaced, written to `tmp_path/name` (its story found)."""
    text = (SCENARIOS / "smoke.toml").read_text()
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new)
    text = text.replace('"../stories/', f'"{(SCENARIOS.parent / "stories").as_posix()}/')
    path = tmp_path / name
    path.write_text(text)
    return path


def adaptive_scenario(tmp_path: Path) -> Path:
    """smoke.toml with modes adaptive and therapy (adaptive first), 2 assessment and 4 main parts."""
    return smoke_variant(tmp_path, "adaptive.toml", ('modes = ["therapy", "explore"]', 'modes = ["adaptive", "therapy"]'),
                         ('first_mode = "therapy"', 'first_mode = "adaptive"'), ("parts = 2\n", "parts = 4\n"),
                         ("[assessment]\nparts = 1", "[assessment]\nparts = 2"))


def documented_flush_bound() -> float:
    """The crash-safety bound as README and docs/safety.md state it (they must agree): a killed
    runtime loses at most the last N s. Tests hold the recorder to this figure, not to the
    implementation's own constant."""
    import re

    readme = re.findall(r"loses at most the last\s+(\d+(?:\.\d+)?) s", (REPO / "README.md").read_text())
    safety_text = (REPO / "docs" / "safety.md").read_text()
    safety = re.findall(r"within \*\*(\d+(?:\.\d+)?) s\*\*", safety_text) + re.findall(
        r"loses at most the\s+last (\d+(?:\.\d+)?) s", safety_text)
    figures = {float(x) for x in readme + safety}
    assert readme and safety and len(figures) == 1, f"README {readme} and docs/safety.md {safety} disagree"
    return figures.pop()


# --- no silent skips in CI ---------------------------------------------------------------------
# A test that needs qi, a Chromium or tmux skips on a developer's machine without them; in CI
# (CI=true), where .ci/run installs them, such a skip means the install failed or broke: it fails
# the run instead of hiding up to a few dozen tests behind a warning.
MISSING_TOOL = re.compile(r"could not import 'qi'|no chromium binary|no playwright package|needs tmux")


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def _skip_reason(report: pytest.CollectReport | pytest.TestReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


def _fail_a_tool_skip(report: pytest.CollectReport | pytest.TestReport) -> None:
    if not (report.skipped and in_ci()):
        return
    reason = _skip_reason(report)
    if MISSING_TOOL.search(reason) and "xfail" not in report.keywords:
        report.outcome = "failed"
        report.longrepr = (f"CI=true and a tool the tests need is missing ({reason}): .ci/run installs qi, "
                           "chromium and tmux, so this skip would hide tests that never ran")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # type: ignore[no-untyped-def]
    outcome = yield
    _fail_a_tool_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector):  # type: ignore[no-untyped-def]
    outcome = yield
    _fail_a_tool_skip(outcome.get_result())


def shared_scope(fixture_name: str, config: pytest.Config) -> str:
    """Scope of a fixture that several tests read (a whole session's log): the module's, except
    under `make mutate`. mutmut runs, for each mutant, only the tests that called the mutated
    function in its first (stats) run; with a module fixture only the first test using it makes
    those calls, so the others would never be run against the mutant."""
    return "function" if os.environ.get("NAO_SESSION_MUTATING") else "module"
