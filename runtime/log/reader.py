"""The tolerant log reader: every event of a session log, checked against the log contract.

`read_log()` first tries the seeking reader (needs the footer); if the writer was killed it
falls back to a streaming read of every intact record (the salvage, also used by `recover`) and
says the log is damaged. Either way each message is checked against its topic's schema in
runtime.core.events (the log contract): undecodable, schema-violating and unknown-topic messages
are left out of `events` and counted per topic and kind in `problems`; a file that is not a
nao-session log at all is a UserError (docs/safety.md, "Logs with bad content").
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from runtime.core.events import SCHEMA_PREFIX, SCHEMAS, Event

_RECORD_LIMIT = 256 * 1024 * 1024  # refuse absurd record lengths in damaged files


UNDECODABLE = "undecodable"
INVALID = "invalid"
UNKNOWN_TOPIC = "unknown topic"
ORPHAN = "no channel"
_PROBLEM_TEXT = {  # (one message …, n messages …)
    UNDECODABLE: ("could not be decoded", "could not be decoded"),
    INVALID: (
        "does not match the topic's schema in the log contract",
        "do not match the topic's schema in the log contract",
    ),
    UNKNOWN_TOPIC: ("is on a topic that is not in the log contract", "are on a topic that is not in the log contract"),
    ORPHAN: ("belongs to a channel whose channel record was lost", "belong to a channel whose channel record was lost"),
}


@dataclass
class LogProblem:
    """One kind of bad message on one topic: how many, and the first of them (by log time)."""

    topic: str
    kind: str  # UNDECODABLE | INVALID | UNKNOWN_TOPIC | ORPHAN
    count: int
    log_time: int  # ns, of the first offending message
    sequence: int
    detail: str  # what is wrong with the first one

    def line(self, path: Path) -> str:
        first = f"first at log time {self.log_time / 1e9:.3f} s, sequence {self.sequence}"
        detail = f": {self.detail}" if self.detail else ""
        one, many = _PROBLEM_TEXT[self.kind]
        count = f"1 message {one}" if self.count == 1 else f"{self.count} messages {many}"
        return f"{path}: {self.topic}: {count} ({first}{detail}); left out"

    def as_json(self) -> dict[str, Any]:
        return {
            "topic": self.topic,
            "kind": self.kind,
            "count": self.count,
            "first_log_time_ns": self.log_time,
            "first_sequence": self.sequence,
            "detail": self.detail,
        }


@dataclass
class LogContents:
    """What a session log holds: the valid events in time order, the metadata, what was wrong.

    `events` holds only messages that decode and match their topic's schema (runtime.core.events);
    every other message is counted in `problems`, one entry per topic and kind of problem.
    """

    path: Path
    events: list[Event] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    damaged: bool = False
    damage: str = ""
    problems: list[LogProblem] = field(default_factory=list)

    def topic(self, topic: str) -> list[dict[str, Any]]:
        return [e.data for e in self.events if e.topic == topic]

    @property
    def session(self) -> dict[str, str]:
        return self.metadata.get("session", {})

    @property
    def left_out(self) -> int:
        return sum(p.count for p in self.problems)

    def attachment_mismatches(self) -> list[str]:
        """The attached files (scenario, story, behaviours) whose bytes are no longer those the
        session recorded: the metadata's `<label>_sha256` against the attachment named by
        `<label>_path` (a CRC only says the bytes were stored as written, not that they are these)."""
        found = []
        for key, recorded in self.session.items():
            label = key.removesuffix("_sha256")
            if not key.endswith("_sha256") or f"{label}_path" not in self.session:
                continue
            name = Path(self.session[f"{label}_path"]).name
            data = self.attachments.get(name)
            if data is None:
                found.append(f"the {label} file {name} is not attached")
            elif hashlib.sha256(data).hexdigest() != recorded:
                found.append(
                    f"the attached {label} file {name} does not match its recorded sha256 (the log's copy was altered)"
                )
        return found

    def warning_lines(self) -> list[str]:
        """One line per kind of problem (without the `nao-session: warning:` prefix), printable."""
        lines = (
            []
            if "session" in self.metadata
            else [f"{self.path}: no 'session' metadata record (session id, participant and seed are unknown)"]
        )
        lines += [f"{self.path}: {mismatch}" for mismatch in self.attachment_mismatches()]
        return [printable(line) for line in lines + [p.line(self.path) for p in self.problems]]


def printable(text: str, limit: int = 0) -> str:
    """`text` with control characters escaped (no terminal escapes from a hostile log), cut at `limit`."""
    if limit and len(text) > limit:
        text = text[:limit] + "…"
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() or c == " " else repr(c)[1:-1] for c in text)


def read_log(path: Path) -> LogContents:
    """Read a session log: every valid event, the problems of the rest, salvaging an unfinished file.

    Raises UserError if the file cannot be read, holds no intact MCAP record, or is an MCAP that
    is not a nao-session log (neither a `session` metadata record nor one of our channels).
    """
    from runtime.core.errors import UserError

    if not path.exists():
        raise UserError("no such log file", file=path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read: {exc.strerror or exc}", file=path) from None
    reader = _LogReader(LogContents(path=path))
    try:
        _read_complete(io.BytesIO(data), reader)
    except _decode_errors():
        reader = _LogReader(LogContents(path=path, damaged=True, damage="not finished or corrupted"))
        _salvage(data, reader)
        if reader.empty:
            raise UserError(
                "not a readable MCAP session log: no intact record (not an MCAP file, or damaged beyond repair)",
                file=path,
            ) from None
    return reader.finish()


def _decode_errors() -> tuple[type[BaseException], ...]:
    """What mcap, zstandard and lz4 raise on damaged or hostile bytes (found by tests/test_fuzz.py)."""
    import struct

    import zstandard
    from mcap.exceptions import McapError

    # RuntimeError: lz4's corrupt-frame error; MemoryError: a forged uncompressed size.
    return (
        McapError,
        OSError,
        ValueError,
        KeyError,
        IndexError,
        EOFError,
        AssertionError,
        TypeError,
        struct.error,
        OverflowError,
        MemoryError,
        RuntimeError,
        zstandard.ZstdError,
    )


# --- the log contract, checked per message ---------------------------------------------------------

Check = Callable[[Any], bool]


def compile_schema(schema: Any) -> Check | None:
    """A yes/no check of one topic's schema, compiled by fastjsonschema (~4 µs a message, where
    jsonschema takes ~70), or None if it cannot compile `schema` (jsonschema then checks it).

    Defaults in a schema are never filled in: the log is read as written. jsonschema itself
    explains the first rejected message of each topic (`schema_problem`); tests/test_hostile_logs.py
    checks that both agree on every topic's schema.
    """
    import fastjsonschema

    try:
        validate = fastjsonschema.compile(schema, use_default=False, use_formats=False)
    except (fastjsonschema.JsonSchemaDefinitionException, TypeError, ValueError):
        return None

    def check(value: Any) -> bool:
        try:
            validate(value)
        except fastjsonschema.JsonSchemaValueException:
            return False
        return True

    return check


def schema_problem(schema: dict[str, Any], data: Any) -> str | None:
    """jsonschema's own verdict: None if `data` is valid, else what is wrong, in one short phrase.

    Wrong values first (`task: 5 is not one of ['JATT', 'NAME']`), then the missing fields in
    one go (`missing index, level, outcome`).
    """
    from jsonschema import validators
    from jsonschema.exceptions import relevance

    errors = sorted(validators.validator_for(schema)(schema).iter_errors(data), key=relevance, reverse=True)
    if not errors:
        return None
    missing = [printable(_missing_name(e), 30) for e in errors if e.validator == "required"]
    wrong = [_error_text(e) for e in errors if e.validator != "required"]
    parts = wrong[:2] + ([f"+{len(wrong) - 2} more"] if len(wrong) > 2 else [])
    if missing:
        parts.append("missing " + ", ".join(missing))
    return printable("; ".join(parts), 200)


def _missing_name(error: Any) -> str:
    """The property a `required` error is about (jsonschema says "'x' is a required property")."""
    message = str(error.message)
    return message.split("' is a required property")[0].lstrip("'") if message.startswith("'") else message


def _error_text(error: Any) -> str:
    where = "/".join(str(p) for p in error.absolute_path)
    return printable(f"{where}: {error.message}" if where else error.message, 80)


@dataclass
class _Channel:
    topic: str
    encoding: str
    ours: bool  # one of our topics, with the schema our writer gives it
    described: str  # for the "not a nao-session log" message
    check: Check | None = None
    messages: int = 0


class _Undecodable(Exception):
    pass


def _reject_constant(name: str) -> Any:
    raise _Undecodable(f"{name} is not JSON")


class _LogReader:
    """Turns MCAP records into events, checking each message against its topic's schema."""

    def __init__(self, contents: LogContents) -> None:
        self.contents = contents
        self.channels: dict[int, _Channel] = {}
        self.library = ""
        self._problems: dict[tuple[str, str], LogProblem] = {}
        self._validators: dict[str, Any] = {}
        self._details: dict[tuple[str, str], Callable[[], str]] = {}

    @property
    def empty(self) -> bool:
        return not (self.contents.metadata or self.channels or self._problems)

    def channel(self, channel_id: int, topic: str, message_encoding: str, schema: Any) -> None:
        name, encoding = (getattr(schema, "name", ""), getattr(schema, "encoding", "")) if schema else ("", "")
        ours = topic in SCHEMAS and name == SCHEMA_PREFIX + topic.replace("/", ".")
        described = printable(
            f"{topic} [{name or 'no schema'}{f', {encoding}' if encoding else ''}; "
            f"{message_encoding or 'no encoding'}]",
            100,
        )
        self.channels[channel_id] = _Channel(topic, message_encoding, ours, described, _topic_check(topic))

    def message(self, channel_id: int, log_time: int, publish_time: int, sequence: int, raw: bytes) -> None:
        channel = self.channels.get(channel_id)
        if channel is None:
            self._problem(f"channel {channel_id}", ORPHAN, log_time, sequence, str)
            return
        channel.messages += 1
        if channel.topic not in SCHEMAS:
            self._problem(printable(channel.topic, 80), UNKNOWN_TOPIC, log_time, sequence, str)
            return
        try:
            event = _decode(channel, log_time, publish_time, sequence, raw)
        except _Undecodable as exc:
            reason = str(exc)
            self._problem(channel.topic, UNDECODABLE, log_time, sequence, lambda: reason)
            return
        if not self._valid(channel, event.data):
            schema = SCHEMAS[channel.topic]
            self._problem(channel.topic, INVALID, log_time, sequence, lambda: schema_problem(schema, event.data) or "")
            return
        self.contents.events.append(event)

    def _valid(self, channel: _Channel, data: dict[str, Any]) -> bool:
        if channel.check is not None:
            return channel.check(data)
        validator = self._validators.get(channel.topic)
        if validator is None:  # a schema fastjsonschema could not compile: jsonschema, built once per topic
            from jsonschema import validators

            schema = SCHEMAS[channel.topic]
            validator = self._validators[channel.topic] = validators.validator_for(schema)(schema)
        return bool(validator.is_valid(data))

    def _problem(self, topic: str, kind: str, log_time: int, sequence: int, detail: Callable[[], str]) -> None:
        """Count it; `detail` is kept for the first offending message (by log time), worked out at the end."""
        key = (topic, kind)
        problem = self._problems.get(key)
        if problem is None:
            self._problems[key] = LogProblem(topic, kind, 1, log_time, sequence, "")
            self._details[key] = detail
            return
        problem.count += 1
        if (log_time, sequence) < (problem.log_time, problem.sequence):
            problem.log_time, problem.sequence = log_time, sequence
            self._details[key] = detail

    def finish(self) -> LogContents:
        """The contents, events in time order; UserError if this is not a nao-session log at all."""
        from runtime.core.errors import UserError

        contents = self.contents
        foreign = [c for c in self.channels.values() if not c.ours]
        if not any(c.ours for c in self.channels.values()) and (
            "session" not in contents.metadata or any(c.messages for c in foreign)
        ):
            raise UserError(f"not a nao-session log ({self._found()})", file=contents.path)
        contents.events.sort(key=lambda e: (e.t, e.seq))
        for key, problem in self._problems.items():
            problem.detail = self._details[key]()
        contents.problems = sorted(self._problems.values(), key=lambda p: (p.topic, p.kind))
        return contents

    def _found(self) -> str:
        names = sorted(self.contents.metadata)
        parts = [
            f"metadata records {', '.join(repr(printable(n, 40)) for n in names[:5])}"
            if names
            else "no 'session' metadata record"
        ]
        messages = sum(c.messages for c in self.channels.values())
        shown = sorted({c.described for c in self.channels.values()})
        more = f", … ({len(shown) - 5} more)" if len(shown) > 5 else ""
        parts.append(
            f"{messages} messages on {len(self.channels)} channels: {', '.join(shown[:5])}{more}"
            if self.channels
            else "no channels"
        )
        if self.library:
            parts.append(f"written by {printable(self.library, 60)!r}")
        return "; ".join(parts)


@functools.cache
def _topic_check(topic: str) -> Check | None:
    """The compiled check of a contract topic, made on first use (compiling all costs ~25 ms)."""
    return compile_schema(SCHEMAS[topic]) if topic in SCHEMAS else None


_STRICT_JSON = json.JSONDecoder(parse_constant=_reject_constant)  # NaN and Infinity are not JSON


def _decode(channel: _Channel, log_time: int, publish_time: int, sequence: int, raw: bytes) -> Event:
    """One message as an Event (times from the MCAP record when the payload lacks them)."""
    if channel.encoding != "json":
        raise _Undecodable(f"message encoding {printable(channel.encoding, 40)!r}, expected 'json'")
    try:
        payload = _STRICT_JSON.decode(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise _Undecodable("not UTF-8 text") from None
    except RecursionError:
        raise _Undecodable("JSON nested too deeply") from None
    except ValueError:
        raise _Undecodable("not JSON") from None
    if not isinstance(payload, dict):
        raise _Undecodable(f"a JSON {type(payload).__name__}, not an object")
    t, seq = payload.pop("t", log_time / 1e9), payload.pop("seq", sequence)
    if not _finite_number(t):
        raise _Undecodable(f"t is {_short(t)}, not a time in seconds")
    if not isinstance(seq, int) or isinstance(seq, bool):
        raise _Undecodable(f"seq is {_short(seq)}, not an integer")
    return Event(topic=channel.topic, t=float(t), data=payload, seq=seq, wall=publish_time / 1e9)


def _finite_number(value: Any) -> bool:
    try:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    except OverflowError:  # an integer too large for a float
        return False


def _short(value: Any) -> str:
    """A JSON value named in a message: scalars shown (cut), containers by their kind."""
    if isinstance(value, (dict, list)):
        return f"a JSON {'object' if isinstance(value, dict) else 'array'}"
    return printable(repr(value) if not isinstance(value, int) or abs(value) < 10**30 else "a huge integer", 40)


def _read_complete(stream: BinaryIO, reader: _LogReader) -> None:
    from mcap.reader import SeekingReader

    mcap = SeekingReader(stream, validate_crcs=True, record_size_limit=_RECORD_LIMIT)
    summary = mcap.get_summary()
    if summary is None:
        raise ValueError("log has no summary section")
    reader.library = mcap.get_header().library
    contents = reader.contents
    for record in mcap.iter_metadata():
        contents.metadata[record.name] = dict(record.metadata)
    for attachment in mcap.iter_attachments():
        contents.attachments[attachment.name] = bytes(attachment.data)
    for channel in summary.channels.values():
        reader.channel(channel.id, channel.topic, channel.message_encoding, summary.schemas.get(channel.schema_id))
    for _schema, channel, message in mcap.iter_messages(log_time_order=False):
        reader.message(channel.id, message.log_time, message.publish_time, message.sequence, message.data)


def intact_records(data: bytes, notes: list[str]) -> Iterator[Any]:
    """Every intact record of a possibly damaged MCAP, in file order, with chunks opened.

    A chunk that fails its CRC or does not decompress is skipped; reading stops at the first
    torn record (a killed writer's last bytes). What was skipped is appended to `notes`.
    """
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    errors = _decode_errors()
    try:
        for record in StreamReader(io.BytesIO(data), emit_chunks=True, record_size_limit=_RECORD_LIMIT).records:
            if not isinstance(record, Chunk):
                yield record
            elif record.uncompressed_size > _RECORD_LIMIT:
                notes.append("skipped a chunk of impossible size")
            else:
                try:
                    yield from breakup_chunk(record, validate_crc=True)
                except errors:  # a torn or corrupted chunk
                    notes.append("skipped a damaged chunk")
    except errors:
        notes.append("stopped at a torn record")


def _salvage(data: bytes, reader: _LogReader) -> None:
    """Read every intact record of a log whose writer was killed (no footer, torn last record)."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

    schemas: dict[int, Any] = {}
    notes: list[str] = []
    contents = reader.contents
    for record in intact_records(data, notes):
        if isinstance(record, Message):
            reader.message(record.channel_id, record.log_time, record.publish_time, record.sequence, record.data)
        elif isinstance(record, Channel):
            if record.id not in reader.channels:
                reader.channel(record.id, record.topic, record.message_encoding, schemas.get(record.schema_id))
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Metadata):
            contents.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            contents.attachments[record.name] = bytes(record.data)
        elif isinstance(record, Header):
            reader.library = record.library
    contents.damage += "".join(f"; {note}" for note in notes)
