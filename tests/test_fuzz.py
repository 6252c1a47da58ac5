"""Fuzzing every decoder with hypothesis: random and mutated input gives a clear error, never a
crash or a hang.

* fake-robot protocol: random bytes, random frames and mutated JSON messages sent to a real
  `nao-session fake-robot` process, which must keep answering;
* perception events (`validate_perception`: only ValueError) and perception scripts
  (`load_perception_script`: only UserError);
* scenario and story TOML files, mutated as text and as structure (`load_scenario`: only UserError);
* MCAP logs on read, truncated and mutated (`read_log` and `recover`: only UserError, bounded time).

Each test prints how many inputs it tried (`pytest -s`).
"""
from __future__ import annotations

import contextlib
import json
import math
import shutil
import signal
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st

from conftest import SCENARIOS, STORY, FakeRobotProcess, free_port
from runtime.core.errors import UserError
from runtime.robots.perception import PERCEPTION_KINDS, validate_perception
from runtime.robots.port import PRIMITIVES

SLOW_OK = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large]
HANG_S = 10.0  # any single decode taking longer than this counts as a hang


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    def hang(signum: int, frame: Any) -> None:
        raise TimeoutError(f"hung for more than {seconds} s")

    previous = signal.signal(signal.SIGALRM, hang)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def report(name: str, count: int) -> None:
    print(f"fuzz: {name}: {count} inputs, every one handled (a result or a clear error)")


# --- JSON-ish values, including the awkward ones ----------------------------------------------------

scalars = (st.none() | st.booleans() | st.integers() | st.integers(min_value=10**300, max_value=10**400)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=30))
json_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=10), inner, max_size=4), max_leaves=12)
EVENT_KEYS = ("kind", "event", "text", "confidence", "azimuth_deg", "energy", "sensor")
events = st.dictionaries(st.sampled_from(EVENT_KEYS) | st.text(max_size=8),
                         st.sampled_from(PERCEPTION_KINDS) | json_values, max_size=5) | json_values


# --- perception events and scripts ------------------------------------------------------------------------

def test_validate_perception_raises_only_value_error() -> None:
    count = 0

    @settings(max_examples=400, deadline=None)
    @given(events)
    @example({"kind": "sound", "azimuth_deg": 10**400})
    @example({"kind": "word", "text": "NAO!", "confidence": float("nan")})
    def check(event: Any) -> None:
        nonlocal count
        count += 1
        try:
            clean = validate_perception(event)
        except ValueError:
            return
        assert clean["kind"] in PERCEPTION_KINDS
        assert all(math.isfinite(v) for v in clean.values() if isinstance(v, float))
        json.dumps(clean, allow_nan=False)  # what is injected is plain JSON

    check()
    report("perception events", count)


def _script_lines() -> st.SearchStrategy[str]:
    line = st.one_of(
        st.builds(lambda t, e: json.dumps({"t": t, **e}) if isinstance(e, dict) else json.dumps(e), json_values, events),
        st.text(max_size=60),
        st.just('{"t": 1, "event": "word", "text": "NAO!"}'),
        st.just("[" * 5000 + "]" * 5000),
    )
    return st.lists(line, min_size=0, max_size=6).map("\n".join)


def test_perception_scripts_raise_only_user_error(tmp_path: Path) -> None:
    from runtime.receiver.scripts import load_perception_script

    path, count = tmp_path / "perception.jsonl", 0

    @settings(max_examples=200, deadline=None, suppress_health_check=SLOW_OK)
    @given(_script_lines())
    def check(text: str) -> None:
        nonlocal count
        count += 1
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            script = load_perception_script(path)
        except UserError as exc:
            assert str(path) in str(exc)
            return
        assert script and all(validate_perception(dict(e.event)) for e in script)

    check()
    report("perception scripts", count)


# --- the fake robot's protocol, against a real process ---------------------------------------------------

MESSAGE_TYPES = ("hello", "heartbeat", "command", "inject", "state", "bye")
ARG_KEYS = ("text", "speed", "target", "arm", "hold_s", "pattern", "color", "duration_s", "name", "side", "enabled")
messages = st.fixed_dictionaries(
    {"type": st.sampled_from(MESSAGE_TYPES) | json_values},
    optional={"id": json_values, "op": st.sampled_from(PRIMITIVES) | json_values, "t": json_values,
              "role": st.sampled_from(("controller", "observer")) | json_values, "event": events,
              "args": st.dictionaries(st.sampled_from(ARG_KEYS) | st.text(max_size=6), json_values, max_size=4)
              | json_values})
bodies = (messages.map(lambda m: json.dumps(m).encode())
          | st.binary(max_size=300)
          | messages.map(lambda m: json.dumps(m).encode()).flatmap(
              lambda b: st.integers(0, max(0, len(b) - 1)).map(lambda i: b[:i] + b[i + 1:])))  # a byte cut out
frames = st.lists(bodies, min_size=1, max_size=3)  # one frame is a message; more must be rejected too


class ProtocolProbe:
    """A plain DEALER on the fake robot: send anything, then check the robot still answers `state`."""

    def __init__(self, address: str) -> None:
        import zmq

        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVTIMEO, 3000)
        self.sock.connect(address)

    def send(self, parts: list[bytes]) -> None:
        self.sock.send_multipart(parts)

    def alive(self) -> bool:
        import zmq

        self.sock.send(b'{"type":"state"}')
        try:
            while True:
                reply = json.loads(self.sock.recv())  # every answer is JSON
                if reply.get("type") == "state":
                    return True
        except zmq.Again:
            return False

    def close(self) -> None:
        self.sock.close(0)
        self.ctx.term()


def test_fake_robot_keeps_serving_whatever_it_receives() -> None:
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.01").start()
    probe = ProtocolProbe(robot.address)
    count = 0

    def restart() -> None:  # each example gets a live robot, even after one killed it
        nonlocal robot, probe
        probe.close()
        robot.stop()
        robot = FakeRobotProcess(robot.port, "--time-scale", "0.01").start()
        probe = ProtocolProbe(robot.address)

    # A dead server cannot be shrunk against without restarting it: report the first failure as is.
    @settings(max_examples=300, deadline=None, phases=(Phase.explicit, Phase.generate), suppress_health_check=SLOW_OK)
    @given(st.lists(frames, min_size=1, max_size=4))
    @example([[b'{"type":"inject","event":{"kind":"sound","azimuth_deg":1' + b"0" * 400 + b"}}"]])
    @example([[b"[" * 100_000 + b"]" * 100_000]])
    @example([[b'{"type":"hello"}'], [b'{"type":"command","id":1,"op":"point","args":{"hold_s":1' + b"0" * 400 + b"}}"]])
    @example([[b'{"type":"hello"}'], [b'{"type":"command","id":[[[]]],"op":"say","args":{"text":"x","speed":"fast"}}']])
    def check(batch: list[list[bytes]]) -> None:
        nonlocal count
        count += 1
        for parts in batch:
            probe.send(parts)
        if not probe.alive():
            died = robot.proc is not None and robot.proc.poll() is not None
            restart()
            raise AssertionError(f"the fake robot {'died' if died else 'stopped answering'} after {batch!r:.300}")

    try:
        check()
        # Whatever the fuzzer made it do, a stop still leaves it still and silent.
        probe.send([b'{"type":"hello"}'])
        probe.send([b'{"type":"command","id":1,"op":"stop","args":{}}'])
        time.sleep(0.2)
        assert robot.state()["still_and_silent"]
    finally:
        probe.close()
        robot.stop()
    assert robot.proc is not None and robot.proc.returncode == 0, "the fake robot did not exit cleanly"
    report("fake-robot protocol messages", count)


# --- scenario and story files ------------------------------------------------------------------------------

def toml_value(value: Any) -> str:
    """A TOML inline value (enough of TOML for the fuzzer's documents)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in value.items()) + "}"
    return json.dumps(str(value))


def toml_dump(doc: dict[str, Any]) -> str:
    lines = [f"{json.dumps(k)} = {toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for key, table in doc.items():
        if isinstance(table, dict):
            lines.append(f"[{json.dumps(key)}]")
            lines += [f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    children = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, child in children:
        out += _paths(child, (*prefix, key))
    return out


# Strings a path field should survive: empty, a folder, a name too long for the OS, a NUL byte.
hostile_strings = st.sampled_from(["", "../", "/", "a" * 300, "x/" * 3000, "media/p01.png", "x\x00y", "{name", "{nme}"])
toml_values = hostile_strings | st.recursive(
    st.booleans() | st.integers(min_value=-2**63, max_value=2**63 - 1) | st.floats() | st.text(
        st.characters(blacklist_categories=("Cs",)), max_size=40) | hostile_strings,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3), max_leaves=8)


def _get(doc: Any, path: tuple[Any, ...]) -> Any:
    for key in path:
        doc = doc[key]
    return doc


@st.composite
def mutated(draw: st.DrawFn, base: dict[str, Any]) -> dict[str, Any]:
    doc = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 4))):
        paths = _paths(doc)
        if not paths:
            break
        op = draw(st.sampled_from(("replace", "delete", "add", "hostile")))
        if op == "hostile":  # a path-like string field gets a string no file system likes
            paths = [p for p in paths if isinstance(_get(doc, p), str)] or paths
        path = draw(st.sampled_from(paths))
        parent = _get(doc, path[:-1])
        if op == "hostile":
            parent[path[-1]] = draw(hostile_strings)
        elif op == "replace":
            parent[path[-1]] = draw(toml_values)
        elif op == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=10))] = draw(toml_values)
    return doc


@pytest.fixture(scope="module")
def story_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scenario folder with the real story and placeholder media files."""
    root = tmp_path_factory.mktemp("fuzzed-scenario")
    story = tomllib.loads(STORY.read_text(encoding="utf-8"))
    for media in [story["theme_clip"], *(p[k] for p in story["parts"] for k in ("still", "clip"))]:
        (root / media).parent.mkdir(parents=True, exist_ok=True)
        (root / media).write_bytes(b"placeholder")
    shutil.copy(STORY, root / "story.toml")
    return root


def _base_scenario() -> dict[str, Any]:
    doc = tomllib.loads((SCENARIOS / "smoke.toml").read_text(encoding="utf-8"))
    doc["session"]["story"] = "story.toml"
    return doc


def _load_only_user_error(path: Path) -> None:
    from runtime.scenarios import load_scenario

    try:
        with time_limit(HANG_S):
            load_scenario(path)
    except UserError as exc:
        assert exc.file, "a file problem names the file"


def test_scenario_and_story_files_raise_only_user_error(story_dir: Path) -> None:
    scenario_base = _base_scenario()
    story_base = tomllib.loads(STORY.read_text(encoding="utf-8"))
    count = 0

    @settings(max_examples=300, deadline=None, suppress_health_check=SLOW_OK)
    @given(st.booleans(), st.data())
    def check(mutate_story: bool, data: st.DataObject) -> None:
        nonlocal count
        count += 1
        scenario = data.draw(mutated(scenario_base)) if not mutate_story else scenario_base
        story = data.draw(mutated(story_base)) if mutate_story else story_base
        (story_dir / "story.toml").write_text(toml_dump(story), encoding="utf-8")
        (story_dir / "scenario.toml").write_text(toml_dump(scenario), encoding="utf-8")
        _load_only_user_error(story_dir / "scenario.toml")

    check()
    report("scenario/story documents (structure)", count)


def test_scenario_text_mutations_raise_only_user_error(story_dir: Path) -> None:
    text = toml_dump(_base_scenario()).encode()
    count = 0

    @settings(max_examples=200, deadline=None, suppress_health_check=SLOW_OK)
    @given(st.lists(st.tuples(st.integers(0, len(text)), st.binary(max_size=8), st.integers(0, 8)), min_size=1, max_size=4))
    def check(edits: list[tuple[int, bytes, int]]) -> None:
        nonlocal count
        count += 1
        data = bytearray(text)
        for at, insert, cut in edits:
            data[at:at + cut] = insert
        (story_dir / "scenario.toml").write_bytes(bytes(data))
        shutil.copy(STORY, story_dir / "story.toml")
        _load_only_user_error(story_dir / "scenario.toml")

    check()
    report("scenario files (bytes)", count)


# --- MCAP logs on read ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions

    out = tmp_path_factory.mktemp("log")
    result = execute(SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), wizard="simulated",
                                    clock="virtual", log_dir=out, console=False, seed=3))
    assert result.log_path is not None
    return result.log_path.read_bytes()


def _mutations(size: int) -> st.SearchStrategy[tuple[str, int, int, bytes]]:
    return st.tuples(st.sampled_from(("truncate", "flip", "insert", "zero", "duplicate")),
                     st.integers(0, size - 1), st.integers(1, 4096), st.binary(min_size=1, max_size=64))


def apply_mutation(data: bytes, mutation: tuple[str, int, int, bytes]) -> bytes:
    kind, at, length, junk = mutation
    at %= len(data)
    if kind == "truncate":
        return data[:at]
    if kind == "flip":
        return data[:at] + bytes([data[at] ^ (junk[0] or 1)]) + data[at + 1:]
    if kind == "insert":
        return data[:at] + junk + data[at:]
    if kind == "zero":
        return data[:at] + bytes(min(length, len(data) - at)) + data[at + length:]
    return data[:at] + data[at:at + length] + data[at:]  # a stretch written twice


def test_read_log_on_mutated_logs_raises_only_user_error(small_log: bytes, tmp_path: Path) -> None:
    from runtime.log.reader import read_log
    from runtime.log.recover import recover

    path, count = tmp_path / "mutated.mcap", 0

    @settings(max_examples=300, deadline=None, suppress_health_check=SLOW_OK)
    @given(st.lists(_mutations(len(small_log)), min_size=1, max_size=3))
    @example([("truncate", 0, 1, b"x")])
    @example([("truncate", 7, 1, b"x")])
    def check(mutations: list[tuple[str, int, int, bytes]]) -> None:
        nonlocal count
        count += 1
        data = small_log
        for mutation in mutations:
            data = apply_mutation(data, mutation) if data else data
        path.write_bytes(data)
        fixed = tmp_path / "fixed.mcap"
        try:
            with time_limit(HANG_S):
                log = read_log(path)
                recover(path, fixed, force=True)
        except UserError:
            return
        again = read_log(fixed)
        assert not again.damaged and len(again.events) >= len(log.events)

    check()
    report("MCAP logs (mutated/truncated)", count)
