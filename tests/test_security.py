"""Nobody let in: CURVE on the ZeroMQ link (tested with real stranger DEALERs against a real fake
robot process), loopback by default everywhere, and the child's name out of logs, console output
and crash reports.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import stat
import time
from pathlib import Path
from typing import Any

import pytest

from conftest import SCENARIOS, STORY, FakeRobotProcess, free_port, nao_session
from runtime.core.errors import UserError
from runtime.core.security import AUTHORIZED_DIR, README_NAME, CurveKeys, address_is_loopback, generate, host_is_loopback

CHILD = "Quillon"  # a name that appears nowhere in the story or the code


# --- keys --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("keys") / "lab"
    done = nao_session("keys", "generate", str(folder))
    assert done.returncode == 0, done.stderr
    return folder


def test_keys_generate_writes_pairs_and_a_readme(keys: Path) -> None:
    for name in ("server.key", "server.key_secret", "client.key", "client.key_secret", f"{AUTHORIZED_DIR}/client.key"):
        assert (keys / name).is_file(), name
    for secret in ("server.key_secret", "client.key_secret"):
        assert stat.S_IMODE((keys / secret).stat().st_mode) == 0o600
    readme = (keys / README_NAME).read_text()
    assert "ROBOT side" in readme and "RUNTIME side" in readme and "server.key_secret" in readme
    loaded = CurveKeys.load(keys)
    assert loaded.server_secret and loaded.client_secret and loaded.client_public in loaded.authorized


def test_keys_generate_never_overwrites_by_accident(keys: Path) -> None:
    before = (keys / "server.key_secret").read_bytes()
    again = nao_session("keys", "generate", str(keys))
    assert again.returncode == 2 and "already exist" in again.stderr and "Traceback" not in again.stderr
    assert (keys / "server.key_secret").read_bytes() == before


@pytest.mark.parametrize("problem", ["missing", "empty", "garbage"])
def test_bad_key_directories_are_user_errors(tmp_path: Path, problem: str) -> None:
    folder = tmp_path / "k"
    if problem != "missing":
        folder.mkdir()
    if problem == "garbage":
        (folder / "client.key_secret").write_text("not a key\n")
    with pytest.raises(UserError) as caught:
        CurveKeys.load(folder)
    assert str(folder) in str(caught.value)


def test_one_side_cannot_serve_with_the_other_sides_files(tmp_path: Path, keys: Path) -> None:
    runtime_side = tmp_path / "runtime-side"
    runtime_side.mkdir()
    for name in ("client.key_secret", "server.key"):
        (runtime_side / name).write_bytes((keys / name).read_bytes())
    loaded = CurveKeys.load(runtime_side)
    with pytest.raises(UserError, match="server.key_secret"):
        loaded.apply_server(object(), object())


# --- a real fake robot behind CURVE, and strangers ---------------------------------------------------------

class Stranger:
    """A DEALER on the robot's port, with no key or with a key of its own that nobody authorised."""

    def __init__(self, address: str, own_keys: bool = False, server_public: bytes | None = None) -> None:
        import zmq

        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if own_keys:
            public, secret = zmq.curve_keypair()
            self.sock.curve_publickey, self.sock.curve_secretkey = public, secret
            self.sock.curve_serverkey = server_public
        self.sock.connect(address)

    def try_everything(self) -> int:
        """Send a hello, a command, a forged perception event and a state request; how many left."""
        import zmq

        sent = 0
        for message in ({"type": "hello"}, {"type": "command", "id": 1, "op": "say", "args": {"text": "I am in"}},
                        {"type": "inject", "event": {"kind": "touch", "sensor": "head_front"}}, {"type": "state"}):
            try:  # with no completed handshake there may be no peer to queue for at all
                self.sock.send(json.dumps(message).encode(), zmq.NOBLOCK)
                sent += 1
            except zmq.Again:
                pass
        return sent

    def received(self, wait_s: float) -> list[bytes]:
        import zmq

        got, deadline = [], time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if self.sock.poll(50, zmq.POLLIN):
                got.append(self.sock.recv())
        return got

    def close(self) -> None:
        self.sock.close(0)
        self.ctx.term()


@pytest.fixture
def curve_robot(keys: Path) -> Any:
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25", "--curve-keys", str(keys)).start()
    yield robot
    robot.stop()
    assert robot.proc is not None and robot.proc.returncode == 0, "the CURVE robot did not stop cleanly"


def curve_state(address: str, keys: Path) -> dict[str, Any]:
    """The robot's state, asked over CURVE with the authorised client key."""
    async def main() -> dict[str, Any]:
        client = await _authorised_client(address, keys)
        try:
            return await client.request({"type": "state"}, "state")
        finally:
            await client.close()

    return asyncio.run(main())


async def _authorised_client(address: str, keys: Path) -> Any:
    from runtime.robots.fake import ZmqFakeRobot

    client = ZmqFakeRobot(address, curve=CurveKeys.load(keys))
    await client.connect()
    return client


def test_only_the_authorised_key_commands_the_robot_or_sees_its_events(curve_robot: FakeRobotProcess,
                                                                        keys: Path) -> None:
    server_public = CurveKeys.load(keys).server_public
    strangers = [Stranger(curve_robot.address), Stranger(curve_robot.address, own_keys=True, server_public=server_public)]

    async def main() -> dict[str, Any]:
        client = await _authorised_client(curve_robot.address, keys)
        try:
            for stranger in strangers:
                stranger.try_everything()
            stranger_got = [await asyncio.to_thread(s.received, 1.5) for s in strangers]
            done = await client.execute("say", {"text": "hello"})
            await client.request({"type": "inject", "event": {"kind": "word", "text": "NAO!"}}, "injected")
            events = client.events()
            heard = await asyncio.wait_for(anext(events), 3.0)  # a stranger's forged touch would come first
            try:
                more = await asyncio.wait_for(anext(events), 1.0)
            except asyncio.TimeoutError:
                more = None
            state = await client.request({"type": "state"}, "state")
            return {"done": done, "heard": heard, "more": more, "state": state, "stranger_got": stranger_got}
        finally:
            await client.close()
            for stranger in strangers:
                stranger.close()

    result = asyncio.run(main())
    assert result["done"]["status"] == "done"
    assert result["heard"] == {"kind": "word", "text": "NAO!", "confidence": 1.0}, "the authorised client reads events"
    assert result["stranger_got"] == [[], []], "a stranger got an answer or an event"
    assert result["state"]["state"]["commands"] == 1, "only our own command ran"
    assert result["more"] is None, "a stranger's forged perception event reached the session"


def test_control_without_curve_the_same_stranger_is_heard() -> None:
    """The probe above is sensitive: on a robot without CURVE (loopback only) it gets answers."""
    robot = FakeRobotProcess(free_port()).start()
    stranger = Stranger(robot.address)
    try:
        stranger.try_everything()
        kinds = {json.loads(m)["type"] for m in stranger.received(1.5)}
    finally:
        stranger.close()
        robot.stop()
    assert {"welcome", "reply", "injected", "state"} <= kinds


def test_a_plain_client_cannot_even_connect_to_a_curve_robot(curve_robot: FakeRobotProcess) -> None:
    from runtime.robots.fake import ZmqFakeRobot
    from runtime.robots.port import RobotLinkError

    async def main() -> None:
        await ZmqFakeRobot(curve_robot.address, connect_timeout_s=1.5).connect()

    with pytest.raises(RobotLinkError, match="cannot reach"):
        asyncio.run(main())


def _short_scenario(tmp_path: Path, extra: str = "") -> Path:
    text = (SCENARIOS / "smoke.toml").read_text(encoding="utf-8")
    text = text.replace('story = "../stories/pip-learns-to-fly/story.toml"', f"story = {json.dumps(str(STORY))}")
    text = text.replace("[main]\nparts = 2", "[main]\nparts = 0")
    path = tmp_path / "short.toml"
    path.write_text(text + "\n[greeting]\nenabled = false\n" + extra, encoding="utf-8")
    return path


def test_a_session_with_keys_named_in_the_scenario(tmp_path: Path, curve_robot: FakeRobotProcess, keys: Path) -> None:
    scenario = _short_scenario(tmp_path, f'\n[security]\ncurve_keys = {json.dumps(str(keys))}\n')
    done = nao_session("run", str(scenario), "--wizard", "simulated", "--robot", f"fake+{curve_robot.address}",
                       "--log-dir", str(tmp_path / "logs"), "--quiet", "--seed", "2", timeout=120)
    assert done.returncode == 0, done.stderr
    assert "(finished" in done.stdout
    assert curve_state(curve_robot.address, keys)["state"]["commands"] > 5


def test_scenario_keys_that_do_not_exist_are_a_user_error(tmp_path: Path) -> None:
    scenario = _short_scenario(tmp_path, '\n[security]\ncurve_keys = "no-such-keys"\n')
    done = nao_session("run", str(scenario), "--wizard", "simulated", "--robot", "fake+tcp://127.0.0.1:9",
                       "--log-dir", str(tmp_path))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "short.toml: security.curve_keys: CURVE key directory not found" in done.stderr


# --- loopback unless told otherwise --------------------------------------------------------------------------

NETWORK_OPTIONS = ("--bind", "--listen", "--host", "--connect")


def _all_options(parser: argparse.ArgumentParser, prefix: str = "") -> list[tuple[str, argparse.Action]]:
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += _all_options(sub, f"{prefix} {name}".strip())
        else:
            found += [(f"{prefix} {option}", action) for option in action.option_strings]
    return found


def test_every_network_endpoint_defaults_to_loopback() -> None:
    from runtime.screens import browser as browser_screens
    from runtime.viewer import convert as rerun_convert
    from runtime.cli.main import build_parser

    audited = []
    for where, action in _all_options(build_parser()):
        if where.split()[-1] in NETWORK_OPTIONS and isinstance(action.default, str) and action.default:
            audited.append(where)
            loopback = address_is_loopback if "://" in action.default else host_is_loopback
            assert loopback(action.default), f"{where} defaults to {action.default}"
    assert any("fake-robot --bind" in a for a in audited)
    assert browser_screens.DEFAULT_HOST == "127.0.0.1"
    assert address_is_loopback(rerun_convert.DEFAULT_VIEWER.replace("rerun+http", "tcp").removesuffix("/proxy"))


@pytest.mark.parametrize("address,loopback", [
    ("tcp://127.0.0.1:5590", True), ("tcp://localhost:1", True), ("tcp://[::1]:1", True), ("ipc:///tmp/x", True),
    ("tcp://0.0.0.0:5590", False), ("tcp://*:5590", False), ("tcp://192.168.1.20:5590", False),
    ("tcp://eth0:5590", False), ("tcp://[::]:5590", False)])
def test_is_loopback(address: str, loopback: bool) -> None:
    assert address_is_loopback(address) is loopback


def test_off_loopback_zeromq_needs_keys(tmp_path: Path) -> None:
    port = free_port()
    served = nao_session("fake-robot", "--bind", f"tcp://0.0.0.0:{port}", timeout=30)
    assert served.returncode == 2 and "--bind" in served.stderr and "CURVE" in served.stderr
    ran = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot",
                      "fake+tcp://192.0.2.7:5590", "--log-dir", str(tmp_path))
    assert ran.returncode == 2 and "--robot" in ran.stderr and "CURVE" in ran.stderr and "Traceback" not in ran.stderr


def test_the_fake_robot_listens_on_loopback_only() -> None:
    import psutil

    robot = FakeRobotProcess(free_port()).start()
    try:
        assert robot.proc is not None
        listening = [c.laddr for c in psutil.Process(robot.proc.pid).net_connections("inet")
                     if c.status == psutil.CONN_LISTEN]
    finally:
        robot.stop()
    assert listening and all(addr.ip in ("127.0.0.1", "::1") for addr in listening), listening


# --- the child's name ------------------------------------------------------------------------------------------

def everything_in(log_path: Path) -> bytes:
    """The log's bytes on disk plus every record decompressed (chunks are zstd)."""
    from runtime.log.reader import intact_records

    data = log_path.read_bytes()
    parts = [data]
    for record in intact_records(data, []):
        parts += [repr(vars(record)).encode()] + [v for v in vars(record).values() if isinstance(v, bytes)]
    return b"\n".join(parts)


def test_the_name_stays_out_of_log_and_console(tmp_path: Path) -> None:
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot", "fake",
                       "--clock", "virtual", "--child-name", CHILD, "--log-dir", str(tmp_path), "--seed", "4")
    assert done.returncode == 0, done.stderr
    log = next(tmp_path.glob("*.mcap"))
    content = everything_in(log)
    assert b"[Name]" in content, "the name was used and redacted"
    assert CHILD.encode() not in content and CHILD.lower().encode() not in content
    assert CHILD not in done.stdout + done.stderr


def test_the_name_is_logged_when_asked(tmp_path: Path) -> None:
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot", "fake",
                       "--clock", "virtual", "--child-name", CHILD, "--log-child-name", "--log-dir", str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert CHILD.encode() in everything_in(next(tmp_path.glob("*.mcap")))


def test_the_name_stays_out_of_a_crash_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A bug deep in a robot driver whose message carries the spoken text (with the name)."""
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions

    def break_the_driver(parts: Any, runner: Any) -> None:
        backend = parts.robot.backend
        real = backend.execute

        async def execute_with_bug(op: str, args: dict[str, Any]) -> dict[str, Any]:
            if op == "say" and CHILD in str(args.get("text")):
                raise RuntimeError(f"driver bug while saying {args['text']!r} to {CHILD}")
            return await real(op, args)

        backend.execute = execute_with_bug

    result = execute(SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), wizard="simulated",
                                    clock="virtual", log_dir=tmp_path, console=True, child_name=CHILD,
                                    on_start=break_the_driver))
    assert result.outcome == "error"
    reports = list(tmp_path.glob("*.crash.txt"))
    assert len(reports) == 1
    report = reports[0].read_text()
    assert "RuntimeError: driver bug while saying" in report and "[Name]" in report
    assert CHILD not in report
    out = capsys.readouterr()
    assert "internal error" in out.err and CHILD not in out.out + out.err
    assert result.log_path is not None and CHILD.encode() not in everything_in(result.log_path)
