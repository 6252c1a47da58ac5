"""Rewrite a killed writer's log as a valid MCAP (`nao-session recover DAMAGED.mcap [-o FIXED.mcap]`,
in runtime.cli.log_commands).

A recorder killed mid-session leaves a file with no footer, no summary and perhaps a torn last
record. The salvage path of `runtime.log.reader` (`intact_records`) reads every intact record;
`recover` writes them again, byte for byte (schemas, channels, every message with its
times, sequence number and data, the metadata, the attachments), into a new, finished MCAP
with a summary and indexes, then adds a `recovery` metadata record saying what happened. The
damaged file is never modified.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from runtime import __version__
from runtime.core.errors import UserError
from runtime.core.paths import open_private

RECOVERED_SUFFIX = ".recovered.mcap"


@dataclass
class Recovery:
    source: Path
    output: Path
    messages: int = 0
    metadata: int = 0
    attachments: int = 0
    notes: list[str] = field(default_factory=list)
    was_damaged: bool = True
    mismatches: list[str] = field(default_factory=list)  # attachments that no longer match their sha256, kept so


class _Rewriter:
    """Copies salvaged records into a fresh `mcap.writer.Writer`, renumbering schema and channel ids."""

    def __init__(self, stream: BinaryIO, result: Recovery) -> None:
        from mcap.writer import CompressionType, Writer

        self.writer = Writer(stream, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=f"nao-session {__version__} (recovered)")
        self.result = result
        self._schemas: dict[int, int] = {0: 0}
        self._channels: dict[int, int] = {}

    def take(self, record: Any) -> None:
        from mcap.records import Attachment, Channel, Message, Metadata, Schema

        w = self.writer
        if isinstance(record, Schema) and record.id not in self._schemas:
            self._schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel) and record.id not in self._channels:
            schema = self._schemas.get(record.schema_id)
            if schema is None:
                self.result.notes.append(f"channel {record.topic} lost its schema; kept it schemaless")
                schema = 0
            self._channels[record.id] = w.register_channel(
                record.topic, record.message_encoding, schema, dict(record.metadata)
            )
        elif isinstance(record, Message) and record.channel_id in self._channels:
            w.add_message(
                self._channels[record.channel_id],
                log_time=record.log_time,
                data=record.data,
                publish_time=record.publish_time,
                sequence=record.sequence,
            )
            self.result.messages += 1
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, dict(record.metadata))
            self.result.metadata += 1
        elif isinstance(record, Attachment):
            w.add_attachment(
                create_time=record.create_time,
                log_time=record.log_time,
                name=record.name,
                media_type=record.media_type,
                data=bytes(record.data),
            )
            self.result.attachments += 1

    def finish(self) -> None:
        r = self.result
        self.writer.add_metadata(
            "recovery",
            {
                "source": str(r.source),
                "was_damaged": str(r.was_damaged).lower(),
                "messages": str(r.messages),
                "notes": "; ".join(r.notes),
                "recovered_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                "tool": f"nao-session {__version__}",
            },
        )
        self.writer.finish()  # type: ignore[no-untyped-call]  # mcap 1.6 leaves Writer.finish unannotated


def default_output(source: Path) -> Path:
    name = source.name.removesuffix(".mcap")
    return source.with_name(name + RECOVERED_SUFFIX)


def recover(source: Path, output: Path | None = None, *, force: bool = False) -> Recovery:
    """Rewrite `source` into `output` (default: SOURCE.recovered.mcap) with every intact record."""
    from runtime.log.reader import intact_records, read_log  # here: `--help` reads RECOVERED_SUFFIX without mcap

    if source.is_dir():
        raise UserError("is a directory; give the damaged log file (e.g. DIR/NAME.mcap)", file=source)
    if not source.is_file():
        raise UserError("no such log file", file=source)
    output = output or default_output(source)
    if output.resolve() == source.resolve():
        raise UserError("the output must be a new file (the damaged log is kept as it is)", where="-o")
    if output.exists() and not force:
        raise UserError("already exists (use --force to replace it)", file=output)
    before = read_log(source)  # UserError if nothing at all can be read
    result = Recovery(
        source=source, output=output, was_damaged=before.damaged, mismatches=before.attachment_mismatches()
    )
    data = source.read_bytes()
    tmp = output.with_name(output.name + ".part")
    try:
        with open_private(tmp) as stream:
            rewriter = _Rewriter(stream, result)
            for record in intact_records(data, result.notes):
                rewriter.take(record)
            rewriter.finish()
        tmp.replace(output)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write: {exc.strerror or exc}", file=output) from None
    after = read_log(output)
    if after.damaged or len(after.events) < len(before.events):
        raise UserError(
            f"recovery check failed: wrote {len(after.events)} events, read {len(before.events)} ({after.damage})",
            file=output,
        )
    return result
