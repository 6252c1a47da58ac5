"""The MCAP recorder: a bus subscriber that writes the session's log.

One MCAP file per session, one JSON channel per topic with its jsonschema schema, `log_time` =
the event's session-clock time (ns), `publish_time` = wall clock (ns). The scenario and story
files are attachments; a `session` metadata record holds the scenario's path and sha256,
version, seed, participant, clock and robot backend.

Crash safety: MCAP's writer keeps the open chunk in memory, so the recorder closes it
(`Writer.flush()`) at least every `flush_interval_s` of wall time (default 0.25 s) and also
every `flush_every` events, and the session calls `tick()` every 0.1 s. Every event is therefore
in the file's bytes (the OS page cache, which survives a killed process) within 0.35 s of
happening, plus however late the event loop runs (docs/safety.md); `close()` also fsyncs. The reader
(`runtime.log.reader`) reads back what a killed writer left.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from runtime import __version__
from runtime.core.events import SCHEMA_PREFIX, SCHEMAS, Event
from runtime.core.paths import make_private_folder, open_private

FLUSH_INTERVAL_S = 0.25
FLUSH_EVERY = 256


def _ns(seconds: float) -> int:
    return max(0, round(seconds * 1e9))


class McapRecorder:
    """Writes every bus event to an MCAP file, crash-safe within `flush_interval_s`."""

    def __init__(
        self,
        path: Path,
        *,
        metadata: dict[str, str],
        attachments: dict[str, Path] | None = None,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        flush_every: int = FLUSH_EVERY,
    ) -> None:
        self.path = path
        self._channels: dict[str, int] = {}
        self._flush_interval = flush_interval_s
        self._flush_every = flush_every
        self._unflushed = 0
        self._last_flush = time.monotonic()
        self.count = 0
        self.closed = False
        make_private_folder(path.parent)
        # Written under a temporary name until its header, metadata and attachments are on disk, then
        # renamed: a log that can be seen is always readable (a signal during the start leaves no
        # half-begun log under the session's name: the `.part` file is removed).
        starting = path.with_name(f".{path.name}.part")
        self._file: BinaryIO = open_private(starting)  # the child's session: 0600; open for the recorder's life
        try:
            self._begin(metadata, attachments or {})
            os.replace(starting, path)
        except BaseException:
            self._file.close()
            starting.unlink(missing_ok=True)
            raise

    def _begin(self, metadata: dict[str, str], attachments: dict[str, Path]) -> None:
        self._writer = Writer(self._file, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"nao-session {__version__}")
        self._writer.add_metadata("session", {k: str(v) for k, v in metadata.items()})
        now = time.time_ns()
        for name, file in attachments.items():
            self._writer.add_attachment(
                create_time=now, log_time=0, name=name, media_type=_media_type(file), data=file.read_bytes()
            )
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
        self._writer.add_message(
            self._channel(event.topic),
            log_time=_ns(event.t),
            publish_time=_ns(event.wall),
            data=json.dumps(payload, separators=(",", ":")).encode(),
            sequence=event.seq,
        )
        self.count += 1
        self._unflushed += 1
        if self._unflushed >= self._flush_every or time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (survives a killed process)."""
        if self.closed:
            return
        self._writer.flush()  # type: ignore[no-untyped-call]  # mcap 1.6 leaves Writer.flush unannotated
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
        self._writer.finish()  # type: ignore[no-untyped-call]  # mcap 1.6 leaves Writer.finish unannotated
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self.closed = True


def _media_type(path: Path) -> str:
    return {".toml": "application/toml", ".json": "application/json", ".txt": "text/plain"}.get(
        path.suffix.lower(), "application/octet-stream"
    )


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- reading --------------------------------------------------------------------------------
