"""The live view: a child process, fed through a pipe, that streams the running session to rerun.

`RerunView` is a bus subscriber in the session's process; the rerun work itself (converting
events to rows and sending them) is `runtime/viewer/convert.py`'s, done in the child
(`child_main`). The live view hands each event over exactly as the MCAP recorder writes it
(`encode_logged`) and reads it back as `read_log` does (`decode_logged`), so a live recording
and the replay of its log hold the same rows.

Live streaming never slows the session: `on_event` only appends to a bounded deque; the oldest
events are dropped (and counted) if the viewer cannot keep up. A feeder thread encodes what has
arrived every `DRAIN_INTERVAL_S` exactly as the MCAP recorder does and pipes it to a child process
(`child_main`), which does all the rerun work, so none of it holds the session process's GIL.
Connecting to a viewer happens in the child; a viewer that does not answer gives a warning (on
stderr and in the session log) and the session goes on with its MCAP log complete. Where the rows
go (`Target`, `parse_target`, `attach_sinks`, `spawn_viewer`) is the converter module's too: replay
uses it without any process.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.core.events import Event
from runtime.viewer.convert import (
    NO_DISPLAY,
    EventConverter,
    RerunWriter,
    Row,
    ScreenFrames,
    Target,
    attach_sinks,
    new_stream,
    no_display,
    parse_target,
)

BUFFER_EVENTS = 20_000  # events held for a slow viewer before the oldest are dropped
DRAIN_INTERVAL_S = 0.2  # how often the background thread sends what has arrived (fewer, bigger calls)
CLOSE_TIMEOUT_FILE_S = 30.0
CLOSE_TIMEOUT_NETWORK_S = 3.0


# --- the live view: a child process fed through a pipe ------------------------------------------------
#
# The session's process only appends events to a bounded deque (on the bus) and, in a feeder
# thread, encodes them exactly as the MCAP recorder does (one json.dumps, ~10 µs each) and writes
# them to the child's stdin in pickled chunks. The feeder sleeps briefly after every few events:
# a thread that merely calls into C releases the GIL for microseconds and usually takes it back
# before a waiting thread wakes, and CPython only forces the hand-over after 5 ms. The child, `python -c "…child_main()"`, does all the
# rerun work: decoding the story's pictures, converting events to rows, rerun's Python-side
# column building and its sinks. None of that holds the session process's GIL any more: in a
# thread it did, 60 µs an event plus 0.4-4 ms a send_columns call, and the session's thread
# waited for it (CPython hands the GIL over only after 5 ms unless the holder lets go).
# The child reports on its stdout, one line each: ready, a problem, a warning, done.

REPORT_PREFIX = "nao-session-rerun-view "
CHUNK_EVENTS = 64  # records pickled per pipe write
YIELD_EVERY = 4  # events the feeder encodes (~40 µs holding the GIL) before it sleeps
YIELD_S = 50e-6  # that sleep: long enough for the session's thread to take the GIL
READY_TIMEOUT_S = 20.0  # start() waits this long for the child's imports and pictures
CHILD_NICE = 5  # the child yields the CPU to the session and the robot processes
_END_OF_DRAIN = None  # a pipe message: the chunks of one drain are complete, send them


LoggedRecord = tuple[str, int, int, bytes]


def logged_json() -> json.JSONEncoder:
    """The recorder's JSON (compact; `str` of anything JSON has no type for). Make one and reuse it:
    `json.dumps` with arguments builds a new encoder on every call."""
    return json.JSONEncoder(separators=(",", ":"), default=str)


def _log_ns(seconds: float) -> int:
    return max(0, round(seconds * 1e9))  # the recorder's log and publish times


def encode_logged(event: Event, encoder: json.JSONEncoder | None = None) -> LoggedRecord:
    """The event as the MCAP recorder writes it: topic, log time ns, publish time ns, JSON bytes."""
    payload = {"t": event.t, "seq": event.seq, **event.data}
    return event.topic, _log_ns(event.t), _log_ns(event.wall), (encoder or logged_json()).encode(payload).encode()


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def decode_logged(record: LoggedRecord) -> Event | None:
    """The event as `read_log` reads such a record back (None where it would skip it: NaN,
    Infinity, not a JSON object). Kept here rather than calling the recorder's private decoder."""
    topic, log_time, publish_time, raw = record
    try:
        payload = json.loads(raw, parse_constant=_no_constant)
        if not isinstance(payload, dict):
            return None
        t, seq = float(payload.pop("t", log_time / 1e9)), int(payload.pop("seq", 0))
    except (ValueError, TypeError, OverflowError, RecursionError):
        return None
    return Event(topic=topic, t=t, data=payload, seq=seq, wall=publish_time / 1e9)


def as_logged(event: Event) -> Event:
    """The event exactly as `read_log` will read it back from the MCAP log (JSON, ns times)."""
    return decode_logged(encode_logged(event)) or event


def _warn(text: str) -> None:
    print(f"nao-session: warning: rerun: {text}", file=sys.stderr, flush=True)


@dataclass
class _Buffer:
    events: collections.deque[Event] = field(default_factory=lambda: collections.deque(maxlen=BUFFER_EVENTS))
    dropped: int = 0


def _child_argv() -> list[str]:
    return [sys.executable, "-c", "from runtime.viewer.live import child_main; raise SystemExit(child_main())"]


def _child_env() -> dict[str, str]:
    root = str(Path(__file__).resolve().parents[2])
    path = os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{path}" if path else root}


class RerunView:
    """A bus subscriber that streams the session to rerun through a child process."""

    def __init__(
        self,
        target: Target,
        metadata: dict[str, str],
        *,
        bus: Any = None,
        loop: asyncio.AbstractEventLoop | None = None,
        buffer_events: int = BUFFER_EVENTS,
    ) -> None:
        import pickle
        import subprocess

        self.target = target
        self.metadata = dict(metadata)
        self._bus = bus
        self._loop = loop
        self._buffer = _Buffer(collections.deque(maxlen=buffer_events))
        self._open = True
        self._closing = threading.Event()
        self._ready = threading.Event()
        self._finished = threading.Event()
        self.failure: str | None = None
        self.sent_events = 0  # events handed to the child
        self.rows = 0  # rows the child sent to rerun (known once it is done)
        # Its own process group: a Ctrl-C at the terminal reaches the session only, which closes
        # the view; the child ends when its stdin closes, also when the session's process is
        # killed. Not its own session: with the kernel's autogroup scheduling, a new session is
        # a new group with a CPU share equal to the session's whole process, and `nice` would
        # count only inside it.
        self._child = subprocess.Popen(
            _child_argv(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=_child_env(), process_group=0
        )
        assert self._child.stdin is not None
        self._pipe = self._child.stdin.fileno()
        config = {
            "target": (target.kind, target.address, str(target.path) if target.path else None),
            "metadata": self.metadata,
        }
        self._write(pickle.dumps(config, protocol=5))
        self._reader = threading.Thread(target=self._read_reports, name="rerun-view-reports", daemon=True)
        self._reader.start()
        self._thread = threading.Thread(target=self._feed, name="rerun-view", daemon=True)

    @classmethod
    def start(cls, spec: str, bus: Any, metadata: dict[str, str], log_path: Path | None = None) -> RerunView:
        """Start the child and wait (bounded) until it has imported rerun and read the pictures, so
        that work is done before the session starts rather than during it."""
        target = parse_target(spec, log_path)
        try:
            loop: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            loop = None
        view = cls(target, metadata, bus=bus, loop=loop)
        bus.subscribe(view)
        view._thread.start()
        view._ready.wait(READY_TIMEOUT_S)
        return view

    @property
    def dropped(self) -> int:
        return self._buffer.dropped

    # -- the session side: never blocks
    def on_event(self, event: Event) -> None:
        if not self._open:
            return
        events = self._buffer.events
        if len(events) == events.maxlen:
            self._buffer.dropped += 1
        events.append(event)

    def close(self) -> None:
        """Stop taking events, let the child send what is left (bounded wait), report drops."""
        if self._bus is not None:
            self._bus.unsubscribe(self)
        self._closing.set()
        timeout = CLOSE_TIMEOUT_NETWORK_S if self.target.network else CLOSE_TIMEOUT_FILE_S
        deadline = time.monotonic() + timeout
        if self._thread.is_alive():
            self._thread.join(timeout)
        in_time = self._wait_child(max(0.0, deadline - time.monotonic()))
        self._open = False
        if not in_time:
            why = f"{NO_DISPLAY}; " if self.target.kind == "spawn" and no_display() else ""
            _warn(
                f"{why}the viewer did not take the last events within {timeout:g} s; "
                f"the MCAP log is complete (replay it with `nao-session replay`)"
            )
        if self.dropped:
            _warn(
                f"the live view dropped {self.dropped} events (the viewer was too slow); "
                f"the MCAP log has them all (replay it with `nao-session replay`)"
            )

    def _wait_child(self, timeout: float) -> bool:
        """Wait for the child to exit; kill it after `timeout`. Whether it ended by itself."""
        import subprocess

        if not self._thread.is_alive():  # else the feeder closes the pipe (never under its feet)
            self._close_pipe()
        try:
            self._child.wait(timeout)
            in_time = True
        except subprocess.TimeoutExpired:
            self._child.kill()
            self._child.wait()
            in_time = False
        self._reader.join(1.0)
        if self._child.stdout is not None:
            self._child.stdout.close()
        return in_time

    # -- the feeder thread
    def _feed(self) -> None:
        try:
            while not self._ready.wait(0.05):
                if self.failure is not None or self._finished.is_set():
                    return
            self._pump()
        except OSError:  # the child went away: its report or exit says why
            pass
        finally:
            self._close_pipe()

    def _pump(self) -> None:
        import pickle

        events, encoder = self._buffer.events, logged_json()
        while self._open:
            closing = self._closing.wait(DRAIN_INTERVAL_S)
            sent = False
            while events and self._open:
                chunk = self._encode_chunk(events, encoder)
                self._write(pickle.dumps(chunk, protocol=5))
                self.sent_events += len(chunk)
                sent = True
            if sent:
                self._write(pickle.dumps(_END_OF_DRAIN, protocol=5))
            if closing:
                return

    @staticmethod
    def _encode_chunk(events: collections.deque[Event], encoder: json.JSONEncoder) -> list[LoggedRecord]:
        """Up to CHUNK_EVENTS records, sleeping after every YIELD_EVERY so the session's thread,
        if it waits for the GIL, gets it within ~40 µs."""
        chunk: list[LoggedRecord] = []
        while events and len(chunk) < CHUNK_EVENTS:
            chunk += [encode_logged(events.popleft(), encoder) for _ in range(min(len(events), YIELD_EVERY))]
            time.sleep(YIELD_S)
        return chunk

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._pipe, view) :]

    def _close_pipe(self) -> None:
        stdin = self._child.stdin
        if stdin is not None and not stdin.closed:
            with contextlib.suppress(OSError):
                stdin.close()

    # -- the child's reports
    def _read_reports(self) -> None:
        stdout = self._child.stdout
        assert stdout is not None
        with contextlib.suppress(OSError, ValueError):
            for line in stdout:
                text = line.decode(errors="replace")
                if text.startswith(REPORT_PREFIX):
                    self._on_report(json.loads(text[len(REPORT_PREFIX) :]))
        if not self._finished.is_set() and not self._closing.is_set() and self.failure is None:
            self._give_up(f"live view stopped (its process exited with {self._child.wait()})")
        self._ready.set()

    def _on_report(self, report: dict[str, Any]) -> None:
        if "ready" in report:
            self._ready.set()
        if "problem" in report:
            self._give_up(str(report["problem"]))
        if "warning" in report:
            _warn(str(report["warning"]))
        if "done" in report:
            self.rows = int(report.get("rows", 0))
            self._finished.set()

    def _give_up(self, why: str) -> None:
        self._open = False
        self._buffer.events.clear()
        self.failure = why
        message = f"{why}: live view off; the session goes on and its MCAP log is complete"
        _warn(message)
        if self._loop is not None and self._bus is not None:
            from runtime.core.events import SESSION as topic

            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(
                    self._bus.publish, topic, {"kind": "warning", "reason": f"rerun: {message}"}
                )


# --- the child process --------------------------------------------------------------------------------


def _report(**fields: Any) -> None:
    """One line to the session's process; if it is gone, nobody listens (and nothing is printed)."""
    try:
        sys.stdout.write(REPORT_PREFIX + json.dumps(fields) + "\n")
        sys.stdout.flush()
    except OSError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the exit-time flush has nowhere to fail
        os.close(devnull)


def child_main() -> int:
    """The live view's process: config, then chunks of logged events on stdin until it closes."""
    import pickle
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the session decides when the view ends
    with contextlib.suppress(OSError):  # first, so that rerun's own threads inherit it
        os.nice(CHILD_NICE)
    source = sys.stdin.buffer
    try:
        config = pickle.load(source)
        kind, address, path = config["target"]
        target = Target(kind, address, Path(path) if path else None)
        _child_stream(target, config["metadata"], source)
    except EOFError:
        return 0
    except Exception as exc:  # a broken view must never stop a session: say why and leave
        _report(problem=f"live view stopped ({type(exc).__name__}: {exc})")
    return 0


def _child_stream(target: Target, metadata: dict[str, str], source: Any) -> None:
    import pickle

    frames = ScreenFrames.from_metadata(metadata)
    frames.preload()
    stream = new_stream(metadata.get("session_id") or "session")
    converter = EventConverter(frames)
    writer = RerunWriter(stream)
    writer.begin(metadata, converter.static_rows())  # rerun buffers it until a sink is attached
    _report(ready=True)
    problems = attach_sinks(stream, [target])
    if problems:
        _report(problem="; ".join(problems))
        return
    rows: list[Row] = []
    while True:
        try:
            chunk = pickle.load(source)
        except EOFError:
            break
        if chunk is _END_OF_DRAIN:
            writer.write(rows)
            rows = []
            continue
        for record in chunk:
            event = decode_logged(record)
            if event is not None:
                rows += converter.convert(event)
    writer.write(rows)
    _child_finish(stream, target, writer.rows)


def _child_finish(stream: Any, target: Target, rows: int) -> None:
    timeout = CLOSE_TIMEOUT_NETWORK_S - 0.5 if target.network else CLOSE_TIMEOUT_FILE_S
    try:
        stream.flush(timeout_sec=timeout)
    except RuntimeError as exc:
        _report(warning=f"the viewer did not take every event ({exc}); the MCAP log is complete")
    _report(done=True, rows=rows)
    stream.disconnect()
