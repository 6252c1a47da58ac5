"""The MCAP recorder (a bus subscriber) and the tolerant log reader.

Writing: one MCAP file per session, one JSON channel per topic with its jsonschema schema,
`log_time` = the event's session-clock time (ns), `publish_time` = wall clock (ns). The
scenario and story files are attachments; a `session` metadata record holds the scenario's
path and sha256, version, seed, participant, clock and robot backend.

Crash safety: MCAP's writer keeps the open chunk in memory, so the recorder closes it
(`Writer.flush()`) at least every `flush_interval_s` of wall time (default 0.25 s) and also
every `flush_every` events. Every event is therefore in the file's bytes (the OS page cache,
which survives a killed process) within 0.25 s of happening; `close()` also fsyncs.

Reading: `read_log()` first tries the seeking reader (needs the footer); if the writer was
killed it falls back to a streaming read of every intact record and says the log is damaged.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType, Writer

from runtime import __version__
from runtime.events import SCHEMAS, Event

SCHEMA_PREFIX = "nao_session"
FLUSH_INTERVAL_S = 0.25
FLUSH_EVERY = 256
_RECORD_LIMIT = 256 * 1024 * 1024  # refuse absurd record lengths in damaged files


def _ns(seconds: float) -> int:
    return max(0, int(round(seconds * 1e9)))


class McapRecorder:
    """Writes every bus event to an MCAP file, crash-safe within `flush_interval_s`."""

    def __init__(self, path: Path, *, metadata: dict[str, str], attachments: dict[str, Path] | None = None,
                 flush_interval_s: float = FLUSH_INTERVAL_S, flush_every: int = FLUSH_EVERY) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(path, "wb")
        self._writer = Writer(self._file, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"nao-session {__version__}")
        self._channels: dict[str, int] = {}
        self._flush_interval = flush_interval_s
        self._flush_every = flush_every
        self._unflushed = 0
        self._last_flush = time.monotonic()
        self.count = 0
        self.closed = False
        self._writer.add_metadata("session", {k: str(v) for k, v in metadata.items()})
        now = time.time_ns()
        for name, file in (attachments or {}).items():
            self._writer.add_attachment(create_time=now, log_time=0, name=name,
                                        media_type=_media_type(file), data=file.read_bytes())
        self.flush()

    def _channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            schema = SCHEMAS.get(topic, {"type": "object"})
            name = SCHEMA_PREFIX + topic.replace("/", ".")
            schema_id = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            channel = self._writer.register_channel(topic, "json", schema_id)
            self._channels[topic] = channel
        return channel

    def on_event(self, event: Event) -> None:
        if self.closed:
            return
        payload = {"t": event.t, "seq": event.seq, **event.data}
        self._writer.add_message(self._channel(event.topic), log_time=_ns(event.t), publish_time=_ns(event.wall),
                                 data=json.dumps(payload, separators=(",", ":")).encode(), sequence=event.seq)
        self.count += 1
        self._unflushed += 1
        if self._unflushed >= self._flush_every or time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (survives a killed process)."""
        if self.closed:
            return
        self._writer.flush()
        self._file.flush()
        self._unflushed = 0
        self._last_flush = time.monotonic()

    def tick(self) -> None:
        """Called periodically by the session: flush if events have waited too long."""
        if self._unflushed and time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()

    def close(self) -> None:
        if self.closed:
            return
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self.closed = True


def _media_type(path: Path) -> str:
    return {".toml": "application/toml", ".json": "application/json", ".txt": "text/plain"}.get(
        path.suffix.lower(), "application/octet-stream")


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- reading --------------------------------------------------------------------------------

@dataclass
class LogContents:
    """What a session log holds: events in time order, the metadata, and whether it was damaged."""

    path: Path
    events: list[Event] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    damaged: bool = False
    damage: str = ""

    def topic(self, topic: str) -> list[dict[str, Any]]:
        return [e.data for e in self.events if e.topic == topic]

    @property
    def session(self) -> dict[str, str]:
        return self.metadata.get("session", {})


def read_log(path: Path) -> LogContents:
    """Read a session log; fall back to a streaming salvage if the writer did not finish it."""
    from runtime.errors import UserError

    if not path.exists():
        raise UserError("no such log file", file=path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read: {exc.strerror or exc}", file=path) from None
    contents = LogContents(path=path)
    try:
        _read_complete(io.BytesIO(data), contents)
    except _decode_errors():
        contents = LogContents(path=path, damaged=True, damage="not finished or corrupted")
        _salvage(data, contents)
        if not contents.events and not contents.metadata:
            raise UserError("not a readable MCAP session log: no intact record (not an MCAP file, or damaged beyond repair)", file=path) from None
    contents.events.sort(key=lambda e: (e.t, e.seq))
    return contents


def _decode_errors() -> tuple[type[BaseException], ...]:
    """What mcap, zstandard and lz4 raise on damaged or hostile bytes (found by tests/test_fuzz.py)."""
    import struct

    import zstandard
    from mcap.exceptions import McapError

    # RuntimeError: lz4's corrupt-frame error; MemoryError: a forged uncompressed size.
    return (McapError, OSError, ValueError, KeyError, IndexError, EOFError, AssertionError, TypeError,
            struct.error, OverflowError, MemoryError, RuntimeError, zstandard.ZstdError)


def _decode(topic: str, log_time: int, publish_time: int, raw: bytes) -> Event | None:
    """One message as an Event, or None if its bytes are not one of ours (never raises)."""
    try:
        payload = json.loads(raw)
        if not isinstance(payload, dict):
            return None
        t = float(payload.pop("t", log_time / 1e9))
        seq = int(payload.pop("seq", 0))
    except (ValueError, TypeError, OverflowError, RecursionError):
        return None
    return Event(topic=topic, t=t, data=payload, seq=seq, wall=publish_time / 1e9)


def _read_complete(stream: BinaryIO, contents: LogContents) -> None:
    from mcap.reader import SeekingReader

    reader = SeekingReader(stream, validate_crcs=True, record_size_limit=_RECORD_LIMIT)
    summary = reader.get_summary()
    if summary is None:
        raise ValueError("log has no summary section")
    for record in reader.iter_metadata():
        contents.metadata[record.name] = dict(record.metadata)
    for attachment in reader.iter_attachments():
        contents.attachments[attachment.name] = bytes(attachment.data)
    for _schema, channel, message in reader.iter_messages(log_time_order=False):
        event = _decode(channel.topic, message.log_time, message.publish_time, message.data)
        if event is not None:
            contents.events.append(event)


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


def _salvage(data: bytes, contents: LogContents) -> None:
    """Read every intact record of a log whose writer was killed (no footer, torn last record)."""
    from mcap.records import Attachment, Channel, Message, Metadata

    channels: dict[int, str] = {}
    notes: list[str] = []
    for record in intact_records(data, notes):
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message) and record.channel_id in channels:
            event = _decode(channels[record.channel_id], record.log_time, record.publish_time, record.data)
            if event is not None:
                contents.events.append(event)
        elif isinstance(record, Metadata):
            contents.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            contents.attachments[record.name] = bytes(record.data)
    contents.damage += "".join(f"; {note}" for note in notes)


def iter_events(path: Path) -> Iterator[Event]:
    yield from read_log(path).events
