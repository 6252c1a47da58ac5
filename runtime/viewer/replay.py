"""A logged session in rerun, through the live view's own code (`runtime/viewer/convert.py`); the
command `nao-session replay LOG.mcap` is in `runtime/cli/log_commands.py`.

The events are read back with `runtime.log.reader.read_log` (which salvages what it can from a
log whose writer was killed) and fed to the same `EventConverter` and `RerunWriter` as the live
view, so a replay shows exactly what the live viewer showed (or would have shown).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

from runtime.core.errors import UserError


@dataclass
class ReplayResult:
    session_id: str
    events: int
    rows: int
    seconds: float
    damaged: bool
    damage: str
    saved: Path | None
    problems: list[str]


def replay(log: Path, *, save: Path | None = None, spawn: bool = False, connect: str | None = None) -> ReplayResult:
    """Replay `log` into an .rrd file and/or a viewer. Raises UserError if nothing can receive it."""
    from runtime.log.reader import read_log
    from runtime.viewer.convert import (
        EventConverter,
        RerunWriter,
        ScreenFrames,
        Target,
        attach_sinks,
        new_stream,
        parse_target,
    )

    started = time.perf_counter()
    contents = read_log(log)
    for line in contents.warning_lines():  # bad messages, left out (runtime.log.reader)
        print(f"nao-session: warning: {line}", file=sys.stderr)
    targets: list[Target] = [Target("save", path=save)] if save is not None else []
    if spawn:
        targets.append(parse_target("spawn", None))
    if connect is not None:
        targets.append(parse_target(f"connect={connect}" if connect else "connect", None))
    metadata = dict(contents.session)
    session_id = metadata.get("session_id") or log.stem
    metadata.setdefault("session_id", session_id)
    stream = new_stream(session_id)
    problems = attach_sinks(stream, targets)
    if not targets:
        raise UserError("nothing to replay into: give a file to save or a viewer", where="replay")
    if len(problems) == len(targets):
        raise UserError("; ".join(problems), where="replay")
    converter = EventConverter(ScreenFrames.from_metadata(metadata))
    writer = RerunWriter(stream)
    writer.begin(metadata, converter.static_rows())
    writer.write(converter.convert_all(contents.events))
    stream.flush(timeout_sec=30.0)
    stream.disconnect()
    return ReplayResult(
        session_id,
        len(contents.events),
        writer.rows,
        time.perf_counter() - started,
        contents.damaged,
        contents.damage,
        save,
        problems,
    )
