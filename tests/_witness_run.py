"""Run `nao-session …` with a witness: every bus event's seq, wall time and topic, appended to a file.

Used by tests/test_crash_safety.py to know exactly which events the runtime published before it
was killed. Each line is written with one unbuffered `os.write` on an O_APPEND descriptor, so it
is in the OS page cache (which survives `kill -9`) the moment the event is published — an
independent record to hold the MCAP recorder's crash-safety bound against.

usage: python tests/_witness_run.py WITNESS_FILE ARGS…   (ARGS as for nao-session)
"""
from __future__ import annotations

import asyncio
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from runtime.core import bus as bus_module  # noqa: E402
from runtime.cli.main import main  # noqa: E402
from runtime.core.events import Event  # noqa: E402
from runtime.log import writer as writer_module  # noqa: E402


LAG_PERIOD_S = 0.02


class Witness:
    """Each event as `SEQ WALL TOPIC`; and, from the first event on, the event loop's lateness:
    a task that sleeps LAG_PERIOD_S writes `lag WALL LATE` each time it wakes (LATE = how much
    later than asked). docs/safety.md's bound is 0.35 s *plus however late the event loop runs*:
    the test adds exactly that measured lateness, nothing more."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._monitor: asyncio.Task[None] | None = None

    def on_event(self, event: Event) -> None:
        os.write(self._fd, f"{event.seq} {event.wall:.6f} {event.topic}\n".encode())
        if self._monitor is None:
            self._monitor = asyncio.get_running_loop().create_task(self._lateness())

    async def _lateness(self) -> None:
        while True:
            asked = time.time() + LAG_PERIOD_S
            await asyncio.sleep(LAG_PERIOD_S)
            now = time.time()
            os.write(self._fd, f"lag {now:.6f} {max(0.0, now - asked):.6f}\n".encode())


def install(path: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    flush = writer_module.McapRecorder.flush

    def witnessed_flush(self: writer_module.McapRecorder) -> None:
        """Each flush as `flush WALL -` once its bytes are in the file: when events reached the disk."""
        flush(self)
        os.write(fd, f"flush {time.time():.6f} -\n".encode())

    writer_module.McapRecorder.flush = witnessed_flush  # type: ignore[method-assign]
    original = bus_module.EventBus.__init__

    def init(self: bus_module.EventBus, *args: object, **kwargs: object) -> None:
        original(self, *args, **kwargs)  # type: ignore[arg-type]
        self.subscribe(Witness(fd))

    bus_module.EventBus.__init__ = init  # type: ignore[method-assign]


if __name__ == "__main__":
    install(sys.argv[1])
    sys.exit(main(sys.argv[2:]))
