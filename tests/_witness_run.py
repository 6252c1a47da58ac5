"""Run `nao-session …` with a witness: every bus event's seq, wall time and topic, appended to a file.

Used by tests/test_crash_safety.py to know exactly which events the runtime published before it
was killed. Each line is written with one unbuffered `os.write` on an O_APPEND descriptor, so it
is in the OS page cache (which survives `kill -9`) the moment the event is published — an
independent record to hold the MCAP recorder's crash-safety bound against.

usage: python tests/_witness_run.py WITNESS_FILE ARGS…   (ARGS as for nao-session)
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from runtime.core import bus as bus_module  # noqa: E402
from runtime.cli.main import main  # noqa: E402
from runtime.core.events import Event  # noqa: E402


class Witness:
    def __init__(self, fd: int) -> None:
        self._fd = fd

    def on_event(self, event: Event) -> None:
        os.write(self._fd, f"{event.seq} {event.wall:.6f} {event.topic}\n".encode())


def install(path: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    original = bus_module.EventBus.__init__

    def init(self: bus_module.EventBus, *args: object, **kwargs: object) -> None:
        original(self, *args, **kwargs)  # type: ignore[arg-type]
        self.subscribe(Witness(fd))

    bus_module.EventBus.__init__ = init  # type: ignore[method-assign]


if __name__ == "__main__":
    install(sys.argv[1])
    sys.exit(main(sys.argv[2:]))
