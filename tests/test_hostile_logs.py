"""Logs with bad content (issue 8): valid MCAP files whose messages break the log contract.

Every hostile log here is written with the mcap library's own `Writer` (real files): the
messages of a real simulated storytelling session, copied record by record, plus injected
messages that violate their topic's schema, do not decode, sit on foreign topics or channels;
and MCAP files that are not nao-session logs at all. The real command line (`inspect`,
`replay`, `report`, `fit`, `recover`) runs on them: the valid rest gives exactly what the clean
log gives, each kind of problem is one warning line naming file, topic, count and the first
offending message, and a foreign file is a user error (exit 2).
"""
from __future__ import annotations

import csv
import json
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import SCENARIOS, nao_session
from runtime.core.events import PHASE, PROFILE, SCHEMAS, SESSION, TASK_INSTANCE, TASK_TRIAL
from runtime.log.reader import INVALID, UNDECODABLE, UNKNOWN_TOPIC, compile_schema, read_log

WARNING = "nao-session: warning: "


@dataclass(frozen=True)
class Inject:
    """A message to add to a copied log (on the topic's own channel unless encoding/schema differ)."""

    topic: str
    data: bytes
    at: float  # log time, seconds on the session clock
    seq: int
    encoding: str = "json"
    schema: str | None = None  # None: the nao-session schema of the topic


def payload(at: float, seq: int, **data: Any) -> bytes:
    return json.dumps({"t": at, "seq": seq, **data}).encode()


def bad_trials(n: int, start: float = 10.0, first_seq: int = 900_001) -> list[Inject]:
    """`n` /task/trial messages {"task": 5} (the audit's example), one a second from `start`."""
    return [Inject(TASK_TRIAL, payload(start + i, first_seq + i, task=5), start + i, first_seq + i) for i in range(n)]


def write_copy(base: Path, out: Path, inject: Sequence[Inject] = (),
               alter: Callable[[str, bytes], bytes] = lambda name, data: data) -> Path:
    """`base`'s header, metadata, attachments (through `alter`), schemas, channels and messages,
    plus `inject`, to `out`: every record with a valid CRC."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with base.open("rb") as f:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        assert summary is not None
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        attachments = list(reader.iter_attachments())
        messages = [(c.topic, m) for _, c, m in reader.iter_messages()]
    with out.open("wb") as stream:
        writer = Writer(stream, chunk_size=16 * 1024, compression=CompressionType.ZSTD)
        writer.start(header.profile, header.library)
        for name, values in metadata:
            writer.add_metadata(name, values)
        for a in attachments:
            writer.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name,
                                  media_type=a.media_type, data=alter(a.name, bytes(a.data)))
        channels = _Channels(writer, {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()})
        merged = [(m.log_time, m.sequence, topic, "json", None, m.data, m.publish_time) for topic, m in messages]
        merged += [(int(i.at * 1e9), i.seq, i.topic, i.encoding, i.schema, i.data, 0) for i in inject]
        for log_time, sequence, topic, encoding, schema, data, published in sorted(merged, key=lambda r: r[:2]):
            writer.add_message(channels.get(topic, encoding, schema), log_time=log_time, data=data,
                               publish_time=published, sequence=sequence)
        writer.finish()
    return out


class _Channels:
    """Channel ids of a copy: the original topic's channel, or a new one for another encoding/schema."""

    def __init__(self, writer: Any, schemas: dict[str, Any]) -> None:
        self.writer, self.schemas = writer, schemas
        self.ids: dict[tuple[str, str, str | None], int] = {}

    def get(self, topic: str, encoding: str, schema: str | None) -> int:
        key = (topic, encoding, schema)
        if key not in self.ids:
            if schema is None and topic in self.schemas:
                original = self.schemas[topic]
                schema_id = self.writer.register_schema(original.name, original.encoding, original.data)
            elif schema is None:  # a topic outside the contract, schema named as ours would name it
                schema_id = self.writer.register_schema("nao_session" + topic.replace("/", "."), "jsonschema",
                                                        b'{"type":"object"}')
            else:
                schema_id = self.writer.register_schema(schema, "ros2msg" if "/msg/" in schema else "jsonschema",
                                                        b"")
            self.ids[key] = self.writer.register_channel(topic, encoding, schema_id)
        return self.ids[key]


def foreign_mcap(out: Path, channels: Iterable[tuple[str, str, str]], *, metadata: dict[str, str] | None = None,
                 messages_per_channel: int = 20) -> Path:
    """A valid MCAP from another tool: (topic, schema name, message encoding) channels with messages."""
    from mcap.writer import Writer

    with out.open("wb") as stream:
        writer = Writer(stream)
        writer.start("ros2", "rosbag2 (imitated)")
        if metadata is not None:
            writer.add_metadata("session", metadata)
        for n, (topic, schema, encoding) in enumerate(channels):
            schema_id = writer.register_schema(schema, "ros2msg", b"uint8[] data")
            channel = writer.register_channel(topic, encoding, schema_id)
            for i in range(messages_per_channel):
                writer.add_message(channel, log_time=(n + i) * 10**8, data=bytes([i]) * 16, publish_time=0, sequence=i)
        writer.finish()
    return out


# --- the real logs the hostile ones are made from ------------------------------------------------------

def session_log(folder: Path, seed: int, child: dict[str, int]) -> Path:
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions

    options = SessionOptions(program=load_scenario(SCENARIOS / "storytelling.toml"), wizard="simulated",
                             clock="virtual", log_dir=folder, console=False, seed=seed, sim_child=child)
    result = execute(options)
    assert result.outcome == "finished" and result.log_path is not None
    return result.log_path


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three finished storytelling sessions with different simulated children (enough to fit)."""
    folder = tmp_path_factory.mktemp("sessions")
    children = ({"JATT": 2, "NAME": 3}, {"JATT": 4, "NAME": 1}, {"JATT": 1, "NAME": 4})
    return [session_log(folder, seed, child) for seed, child in zip((3, 5, 7), children)]


def warnings(stderr: str) -> list[str]:
    return [line[len(WARNING):] for line in stderr.splitlines() if line.startswith(WARNING)]


def one_warning(lines: list[str], path: Path, topic: str) -> str:
    mine = [w for w in lines if w.startswith(f"{path}: {topic}: ")]
    assert len(mine) == 1, lines
    return mine[0]


def ok(*args: str) -> Any:
    done = nao_session(*args)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    return done


# --- bad messages in a nao-session log ----------------------------------------------------------------

HOSTILE = [
    *bad_trials(28),
    Inject(TASK_INSTANCE, b"{not json at all", 30.5, 910_001),
    Inject(TASK_INSTANCE, b"\x00\xff" * 8, 31.5, 910_002),
    Inject(PHASE, "{\"t\": 32.5, \"seq\": 910003, \"phase\": \"caf\xe9\"}".encode("latin-1"), 32.5, 910_003),
    Inject(SESSION, b"[1, 2, 3]", 33.5, 910_004),
    Inject(SESSION, b'{"t": NaN, "seq": 910005, "kind": "end"}', 34.5, 910_005),
    Inject(PHASE, b"\x08\x01\x12\x04main", 35.5, 910_006, encoding="protobuf"),  # a second /phase channel
    Inject("/debug/thing", payload(36.5, 910_007, note="x"), 36.5, 910_007),
    Inject("/debug/thing", payload(37.5, 910_008, note="y"), 37.5, 910_008),
    Inject(PROFILE, payload(900.0, 910_009, RJA="high", RNA=2, samples={}), 900.0, 910_009),  # after the real one
]


@pytest.fixture(scope="module")
def hostile(logs: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_copy(logs[0], tmp_path_factory.mktemp("hostile") / "hostile.mcap", HOSTILE)


def test_the_reader_keeps_every_valid_event_and_counts_the_rest(logs: list[Path], hostile: Path) -> None:
    clean, bad = read_log(logs[0]), read_log(hostile)
    assert not bad.damaged
    assert bad.events == clean.events  # nothing valid dropped, nothing invalid kept
    counts = {(p.topic, p.kind): p.count for p in bad.problems}
    assert counts == {(TASK_TRIAL, INVALID): 28, (TASK_INSTANCE, UNDECODABLE): 2, (PHASE, UNDECODABLE): 2,
                      (SESSION, UNDECODABLE): 2, ("/debug/thing", UNKNOWN_TOPIC): 2, (PROFILE, INVALID): 1}
    assert bad.left_out == len(HOSTILE)
    details = {(p.topic, p.kind): (p.log_time, p.sequence, p.detail) for p in bad.problems}
    assert details[(TASK_TRIAL, INVALID)][:2] == (10 * 10**9, 900_001)
    assert details[(TASK_TRIAL, INVALID)][2] == ("task: 5 is not one of ['JATT', 'NAME']; "
                                                 "missing index, level, outcome, phase, t_end, t_start, trial")
    assert details[(TASK_INSTANCE, UNDECODABLE)][1:] == (910_001, "not JSON")
    assert details[(PHASE, UNDECODABLE)][1:] == (910_003, "not UTF-8 text")
    assert details[(SESSION, UNDECODABLE)][1:] == (910_004, "a JSON list, not an object")
    assert details[(PROFILE, INVALID)][2] == "RJA: 'high' is not of type 'integer'"
    assert not read_log(logs[0]).problems and not read_log(logs[0]).warning_lines()


def test_inspect_csv_and_json_leave_the_bad_records_out_and_warn_once_per_kind(logs: list[Path], hostile: Path,
                                                                               tmp_path: Path) -> None:
    clean_csv, bad_csv = tmp_path / "clean.csv", tmp_path / "bad.csv"
    ok("inspect", str(logs[0]), "--csv", str(clean_csv))
    done = ok("inspect", str(hostile), "--csv", str(bad_csv))
    assert bad_csv.read_text() == clean_csv.read_text()
    rows = list(csv.DictReader(bad_csv.open()))
    assert rows and {r["task"] for r in rows} == {"JATT", "NAME"}
    lines = warnings(done.stderr)
    assert len(lines) == 6, lines  # one per topic and kind of problem
    trial = one_warning(lines, hostile, TASK_TRIAL)
    assert "28 messages do not match the topic's schema" in trial
    assert "first at log time 10.000 s, sequence 900001" in trial and "task: 5 is not one of" in trial
    assert trial.endswith("; left out")
    assert "2 messages could not be decoded (first at log time 30.500 s, sequence 910001: not JSON)" in \
        one_warning(lines, hostile, TASK_INSTANCE)
    assert "2 messages are on a topic that is not in the log contract" in one_warning(lines, hostile, "/debug/thing")
    clean_json = json.loads(ok("inspect", str(logs[0]), "--json").stdout)
    bad_json = json.loads(ok("inspect", str(hostile), "--json").stdout)
    for key in ("phases", "instances", "trials", "profile", "outcome", "session"):
        assert bad_json[key] == clean_json[key], key
    assert clean_json["problems"] == []
    assert sum(p["count"] for p in bad_json["problems"]) == len(HOSTILE)


def test_report_and_replay_give_the_clean_logs_figures_with_warnings(logs: list[Path], hostile: Path,
                                                                     tmp_path: Path) -> None:
    clean, bad = ok("report", str(logs[0])), ok("report", str(hostile))
    assert bad.stdout == clean.stdout and "no task instances" not in bad.stdout
    assert re.search(r"^1 log\(s\), [1-9]\d* task instances$", bad.stdout, re.M)
    assert len(warnings(bad.stderr)) == 6
    replayed = ok("replay", str(hostile), "--save", str(tmp_path / "hostile.rrd"))
    events = len(read_log(logs[0]).events)
    assert re.search(rf"replayed session \S+: {events} events, \d+ rerun rows", replayed.stdout), replayed.stdout
    assert "28 messages do not match" in one_warning(warnings(replayed.stderr), hostile, TASK_TRIAL)
    assert (tmp_path / "hostile.rrd").stat().st_size > 0


def test_fit_uses_only_valid_trials_and_the_valid_profile(logs: list[Path], tmp_path: Path) -> None:
    modes = ("--modes", "assess,therapy,explore,optimal")
    hostile = [write_copy(log, tmp_path / f"h{i}.mcap", HOSTILE) for i, log in enumerate(logs)]
    clean = ok("fit", *map(str, logs), *modes)
    bad = ok("fit", *map(str, hostile), *modes)
    assert bad.stdout == clean.stdout and "fitted on 3 log(s)" in bad.stdout
    lines = warnings(bad.stderr)
    assert {w.split(": ")[0] for w in lines} == {str(p) for p in hostile}
    assert "no assessed profile" not in bad.stderr  # the bad /profile after the real one is left out
    profile = one_warning(lines, hostile[0], PROFILE)
    assert "1 message does not match the topic's schema" in profile and "RJA: 'high' is not of type" in profile


def test_a_damaged_hostile_log_is_salvaged_and_still_reported(hostile: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(hostile.read_bytes()[: int(hostile.stat().st_size * 0.7)])
    done = ok("inspect", str(cut))
    assert f"{cut} is damaged" in done.stderr
    trial = one_warning(warnings(done.stderr), cut, TASK_TRIAL)
    assert "first at log time 10.000 s, sequence 900001" in trial
    salvaged = read_log(cut)
    assert salvaged.damaged and all(e.topic != TASK_TRIAL or e.data["task"] in ("JATT", "NAME")
                                    for e in salvaged.events)


def test_terminal_escapes_in_a_log_never_reach_the_terminal(logs: list[Path], tmp_path: Path) -> None:
    escape = "\x1b]0;owned\x07\x1b[2J"
    log = write_copy(logs[0], tmp_path / "escape.mcap", [
        Inject(PHASE, payload(20.0, 920_001, phase=f"main{escape}"), 20.0, 920_001),  # valid: phase is a string
        Inject(f"/x{escape}", payload(21.0, 920_002), 21.0, 920_002),
        Inject(TASK_TRIAL, payload(22.0, 920_003, task=escape), 22.0, 920_003)])
    done = ok("inspect", str(log))
    assert "\x1b" not in done.stdout and "\x1b" not in done.stderr and "\x07" not in done.stderr
    assert "main\\x1b]0;owned\\x07\\x1b[2J" in done.stdout
    assert len(warnings(done.stderr)) == 2


# --- files that are not nao-session logs --------------------------------------------------------------

ROS_CHANNELS = [("/camera/image", "sensor_msgs/msg/Image", "cdr"), ("/tf", "tf2_msgs/msg/TFMessage", "cdr")]


@pytest.mark.parametrize("command", ["inspect", "replay", "report", "fit", "recover"])
def test_a_foreign_mcap_is_a_user_error_for_every_command(command: str, tmp_path: Path) -> None:
    foreign = foreign_mcap(tmp_path / "foreign.mcap", ROS_CHANNELS)
    done = nao_session(command, str(foreign))
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "Traceback" not in done.stderr
    line = done.stderr.strip().splitlines()[-1]
    assert line.startswith(f"nao-session: error: {foreign}: not a nao-session log (no 'session' metadata record; "
                           "40 messages on 2 channels: /camera/image [sensor_msgs/msg/Image, ros2msg; cdr], /tf"), line
    assert "written by 'rosbag2 (imitated)'" in line
    assert not list(tmp_path.glob("*.rrd")) and not list(tmp_path.glob("*.recovered.mcap"))


def test_other_non_session_mcaps_are_refused_and_say_what_they_hold(tmp_path: Path) -> None:
    from runtime.core.errors import UserError

    cases = {
        "empty": (foreign_mcap(tmp_path / "empty.mcap", []), "no 'session' metadata record; no channels"),
        # our topic names with another tool's schemas, no metadata
        "lookalike": (foreign_mcap(tmp_path / "lookalike.mcap", [(SESSION, "foxglove.Log", "json")]),
                      "20 messages on 1 channels: /session [foxglove.Log, ros2msg; json]"),
        # a 'session' metadata record, but every message on someone else's topics
        "metadata": (foreign_mcap(tmp_path / "metadata.mcap", ROS_CHANNELS, metadata={"session_id": "x"}),
                     "metadata records 'session'; 40 messages on 2 channels"),
    }
    for name, (path, found) in cases.items():
        with pytest.raises(UserError) as caught:
            read_log(path)
        assert caught.value.problem.startswith("not a nao-session log (") and found in caught.value.problem, name
    torn = tmp_path / "torn.mcap"  # a foreign file cut short goes through the salvage and is still refused
    torn.write_bytes(cases["lookalike"][0].read_bytes()[:-200])
    with pytest.raises(UserError, match="not a nao-session log"):
        read_log(torn)


def test_a_session_log_without_metadata_is_read_with_a_warning(logs: list[Path], tmp_path: Path) -> None:
    stripped = tmp_path / "stripped.mcap"
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with logs[0].open("rb") as f, stripped.open("wb") as out:
        reader, writer = make_reader(f), Writer(out)
        writer.start("", "nao-session")
        ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages():
            if channel.id not in ids:
                ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding,
                    writer.register_schema(schema.name, schema.encoding, schema.data))
            writer.add_message(ids[channel.id], log_time=message.log_time, data=message.data,
                               publish_time=message.publish_time, sequence=message.sequence)
        writer.finish()
    done = ok("inspect", str(stripped))
    assert warnings(done.stderr) == [f"{stripped}: no 'session' metadata record (session id, participant and seed "
                                     "are unknown)"]
    assert "session ?" in done.stdout and "outcome: finished" in done.stdout


# --- the compiled schema check is jsonschema's verdict ---------------------------------------------------

_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-3, 6), st.sampled_from([1.0, 2.5, -1.0, 0.0, 1e300]),
                     st.sampled_from(["", "x", "JATT", "NAME", "main", "assessment", "left", "right", "success",
                                      "timeout", "aborted", "therapy", "explore", "start", "end", "done"]))
_VALUES = st.recursive(_SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.sampled_from(["RJA", "RNA", "a"]), inner,
                                                                         max_size=3)), max_leaves=8)


def _valid(schema: dict[str, Any]) -> st.SearchStrategy[Any]:
    """Values a schema accepts, drawn from the keywords our schemas use."""
    if "enum" in schema:
        return st.sampled_from(schema["enum"])
    kinds = schema.get("type", "object")
    kinds = kinds if isinstance(kinds, list) else [kinds]
    return st.one_of([_valid_of_type(kind, schema) for kind in kinds])


def _valid_of_type(kind: str, schema: dict[str, Any]) -> st.SearchStrategy[Any]:
    low = schema.get("minimum", -5)
    simple = {"string": st.sampled_from(["", "x", "main"]), "boolean": st.booleans(), "null": st.none(),
              "integer": st.one_of(st.integers(low, low + 5), st.just(float(low + 1))),
              "number": st.one_of(st.integers(low, low + 5), st.floats(low, low + 100))}
    if kind in simple:
        return simple[kind]
    if kind == "array":
        return st.lists(_valid(schema.get("items", {"type": "null"})), max_size=4)
    props, required = schema.get("properties", {}), schema.get("required", [])
    return st.fixed_dictionaries({k: _valid(props[k]) for k in required},
                                 optional={k: _valid(v) for k, v in props.items() if k not in required})


@st.composite
def _instances(draw: st.DrawFn, schema: dict[str, Any]) -> Any:
    """A valid object with some fields deleted or replaced by anything; now and then anything at all."""
    if draw(st.integers(0, 9)) == 0:
        return draw(_VALUES)
    value = draw(_valid(schema))
    for name in draw(st.lists(st.sampled_from(sorted(value)), unique=True, max_size=2)) if value else []:
        if draw(st.booleans()):
            del value[name]
        else:
            value[name] = draw(_VALUES)
    return value


@pytest.mark.parametrize("topic", sorted(SCHEMAS))
def test_the_compiled_check_agrees_with_jsonschema(topic: str) -> None:
    from jsonschema import validators

    schema = SCHEMAS[topic]
    check, reference = compile_schema(schema), validators.validator_for(schema)(schema)
    assert check is not None  # every topic's schema compiles
    seen: set[bool] = set()

    @settings(max_examples=120, deadline=None, database=None)
    @given(_instances(schema))
    def agree(value: Any) -> None:
        verdict = reference.is_valid(value)
        seen.add(verdict)
        assert check(value) == verdict, value

    agree()
    assert seen == {True, False}


def test_the_compiled_check_covers_more_than_our_schemas_use_and_never_fills_defaults() -> None:
    pattern = compile_schema({"type": "string", "pattern": "^a"})
    closed = compile_schema({"type": "object", "additionalProperties": False})
    assert pattern is not None and pattern("abc") and not pattern("bc")
    assert closed is not None and closed({}) and not closed({"x": 1})
    with_default = compile_schema({"type": "object", "properties": {"a": {"type": "integer", "default": 3}}})
    value: dict[str, Any] = {}
    assert with_default is not None and with_default(value) and value == {}   # read as written
    assert compile_schema({"type": "no such type"}) is None                    # left to jsonschema


def test_a_schema_that_does_not_compile_is_checked_by_jsonschema_itself(tmp_path: Path) -> None:
    from mcap.records import Schema

    from runtime.log.reader import LogContents, _LogReader

    reader = _LogReader(LogContents(path=tmp_path / "x.mcap"))
    reader.channel(1, PHASE, "json", Schema(id=1, data=b"{}", encoding="jsonschema", name="nao_session.phase"))
    reader.channels[1].check = None  # as for a schema compile_schema leaves to jsonschema
    reader.message(1, 10**9, 0, 1, payload(1.0, 1, phase="main"))
    reader.message(1, 2 * 10**9, 0, 2, payload(2.0, 2, phase=3))
    reader.message(1, 3 * 10**9, 0, 3, payload(3.0, 3, mode="x"))
    assert [e.data["phase"] for e in reader.contents.events] == ["main"]
    assert [(p.count, p.sequence, p.detail) for p in reader._problems.values()] == [(2, 2, "")]
    (problem,) = reader.finish().problems
    assert problem.detail == "phase: 3 is not of type 'string'"


# --- attachments that are not what the session recorded (issue 20, bug 5) ----------------------------------

def test_an_altered_attachment_is_named_by_every_reader_and_recover_keeps_it_visible(logs: list[Path],
                                                                                     tmp_path: Path) -> None:
    def flip(name: str, data: bytes) -> bytes:  # bytes flipped inside the story, its CRC valid again
        return data.replace(b"Pip", b"Pop", 1) if name == "story.toml" else data

    altered = write_copy(logs[0], tmp_path / "altered.mcap", alter=flip)
    expected = (f"{altered}: the attached story file story.toml does not match its recorded sha256 "
                "(the log's copy was altered)")
    untouched = write_copy(logs[0], tmp_path / "copy.mcap")
    assert not [w for w in warnings(ok("inspect", str(untouched)).stderr) if "sha256" in w]
    for args in (("inspect", str(altered)), ("report", str(altered)),
                 ("replay", str(altered), "--save", str(tmp_path / "view.rrd"))):
        assert expected in warnings(ok(*args).stderr), args
    recovered = ok("recover", str(altered))
    assert "story.toml does not match its recorded sha256" in recovered.stderr and "stays visible" in recovered.stderr
    copy = tmp_path / "altered.recovered.mcap"
    assert any("story.toml does not match its recorded sha256" in w for w in warnings(ok("inspect", str(copy)).stderr))
