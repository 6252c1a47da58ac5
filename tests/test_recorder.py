"""The recorder's flush cadence against the documented bound, on a clock moved by hand.

README and docs/safety.md promise that a killed runtime loses at most the last 0.35 s: the
recorder closes its chunk when an event arrives 0.25 s or more after the last flush, after every
256 events, and whenever the session's 0.1 s tick finds events waiting that long. Here the
recorder's wall clock is a hand-moved one (so no scheduling noise), the session's tick is played
at its documented 0.1 s, and what a killed process would leave is read from the file's bytes with
the salvaging reader. The bound comes from the documents (`documented_flush_bound`), never from
`FLUSH_INTERVAL_S`. The kill -9 test (test_crash_safety.py) holds the real process to the same
figure.
"""
from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

from conftest import documented_flush_bound
from runtime.core.events import Event
from runtime.log import writer
from runtime.log.reader import intact_records, read_log
from runtime.log.writer import McapRecorder

SESSION_TICK_S = 0.1  # docs/safety.md: the session calls recorder.tick() every 0.1 s


class HandClock:
    """Stands in for the `time` module inside runtime.log.writer."""

    def __init__(self) -> None:
        self.now = 5000.0

    def monotonic(self) -> float:
        return self.now

    def time_ns(self) -> int:
        return int(self.now * 1e9)


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> HandClock:
    hand = HandClock()
    monkeypatch.setattr(writer, "time", hand)
    return hand


def on_disk(path: Path) -> list[int]:
    """The sequence numbers a reader finds in the file's bytes now (what a kill -9 would leave)."""
    notes: list[str] = []
    return [r.sequence for r in intact_records(path.read_bytes(), notes) if type(r).__name__ == "Message"]


def event(seq: int, t: float) -> Event:
    return Event(topic="/session", t=t, data={"kind": "warning", "reason": f"e{seq}"}, seq=seq, wall=t)


def test_the_documents_state_one_bound() -> None:
    assert documented_flush_bound() == 0.35


def test_an_event_after_a_quiet_spell_is_on_disk_at_once(tmp_path: Path, clock: HandClock) -> None:
    rec = McapRecorder(tmp_path / "a.mcap", metadata={"session_id": "x"})
    clock.now += 0.25
    rec.on_event(event(1, 0.0))
    assert on_disk(rec.path) == [1]
    clock.now += 0.01
    rec.on_event(event(2, 0.01))  # 0.01 s after a flush: it waits
    assert on_disk(rec.path) == [1]
    clock.now += 0.1
    rec.tick()
    assert on_disk(rec.path) == [1]  # 0.11 s: still waiting
    clock.now += 0.14
    rec.tick()  # 0.25 s since the flush: out
    assert on_disk(rec.path) == [1, 2]
    clock.now += 1.0
    rec.tick()  # nothing waiting: nothing written
    size = rec.path.stat().st_size
    rec.tick()
    assert rec.path.stat().st_size == size
    rec.close()


def test_every_event_is_on_disk_within_the_documented_bound(tmp_path: Path, clock: HandClock) -> None:
    """Events at random moments, the session's tick every 0.1 s: after each step the file is
    checked, and no event may be missing from it for longer than the documented bound."""
    bound = documented_flush_bound()
    rec = McapRecorder(tmp_path / "b.mcap", metadata={"session_id": "x"})
    rng = random.Random(17)
    start = clock.now
    published: dict[int, float] = {}
    next_tick = start + SESSION_TICK_S
    seq = 0
    worst = 0.0
    while clock.now < start + 20.0:
        gap = rng.choice([0.003, 0.02, 0.07, 0.2, 0.6])
        target = clock.now + gap
        while next_tick <= target:  # the session's ticks in between
            clock.now = next_tick
            rec.tick()
            worst = max(worst, _check(rec, published, clock.now, bound))
            next_tick += SESSION_TICK_S
        clock.now = target
        seq += 1
        published[seq] = clock.now
        rec.on_event(event(seq, clock.now - start))
        worst = max(worst, _check(rec, published, clock.now, bound))
    rec.close()
    assert on_disk(rec.path) == list(range(1, seq + 1))
    assert worst > 0.2  # the case the bound is about (an event right after a flush) did occur


def _check(rec: McapRecorder, published: dict[int, float], now: float, bound: float) -> float:
    """Assert nothing published more than `bound` ago is missing from the file; return the
    oldest age of what is missing (for the test to know the worst case was met)."""
    seen = set(on_disk(rec.path))
    missing = [now - t for s, t in published.items() if s not in seen]
    oldest = max(missing, default=0.0)
    assert oldest <= bound + 1e-9, f"an event {oldest:.3f} s old is not on disk (bound {bound} s)"
    return oldest


def test_a_burst_is_flushed_every_256_events(tmp_path: Path, clock: HandClock) -> None:
    rec = McapRecorder(tmp_path / "c.mcap", metadata={"session_id": "x"})
    for seq in range(1, 256):
        rec.on_event(event(seq, 0.0))
    assert on_disk(rec.path) == []  # all at one instant, fewer than 256
    rec.on_event(event(256, 0.0))
    assert on_disk(rec.path) == list(range(1, 257))
    rec.on_event(event(257, 0.0))
    assert on_disk(rec.path) == list(range(1, 257))  # the count starts again after a flush
    rec.close()


def test_close_writes_everything_fsyncs_and_ignores_later_events(tmp_path: Path, clock: HandClock,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[int] = []
    real_fsync = os.fsync
    monkeypatch.setattr(writer.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    rec = McapRecorder(tmp_path / "d.mcap", metadata={"session_id": "x"})
    rec.on_event(event(1, 1.5))
    rec.on_event(event(2, -0.2))  # a time before the session's start is logged at 0
    rec.close()
    assert rec.closed and len(synced) == 1
    rec.on_event(event(3, 2.0))
    rec.flush()
    rec.close()
    assert len(synced) == 1
    log = read_log(rec.path)
    assert not log.damaged and [e.seq for e in log.events] == [2, 1]
    assert rec.count == 2
    notes: list[str] = []
    times = {r.sequence: (r.log_time, r.publish_time) for r in intact_records(rec.path.read_bytes(), notes)
             if type(r).__name__ == "Message"}
    assert times == {1: (1_500_000_000, 1_500_000_000), 2: (0, 0)}


def test_events_get_their_topics_channels(tmp_path: Path, clock: HandClock) -> None:
    rec = McapRecorder(tmp_path / "e.mcap", metadata={"session_id": "x"})
    rec.on_event(Event(topic="/phase", t=0.1, data={"phase": "greeting"}, seq=1, wall=0.1))
    rec.on_event(Event(topic="/session", t=0.2, data={"kind": "start"}, seq=2, wall=0.2))
    rec.on_event(Event(topic="/phase", t=0.3, data={"phase": "assessment"}, seq=3, wall=0.3))
    rec.close()
    log = read_log(rec.path)
    assert log.topic("/phase") == [{"phase": "greeting"}, {"phase": "assessment"}]
    assert log.topic("/session") == [{"kind": "start"}]


def test_exactly_the_interval_after_a_flush_counts_as_waited_long_enough(tmp_path: Path, clock: HandClock) -> None:
    """"0.25 s or more since the last flush" (docs/safety.md): at exactly 0.25 s the event, or the
    session's tick, writes the chunk (times here are exact in binary floating point)."""
    rec = McapRecorder(tmp_path / "f.mcap", metadata={"session_id": "x"})  # flushed at 5000.0
    rec.on_event(event(1, 0.0))
    assert on_disk(rec.path) == []
    clock.now = 5000.25
    rec.tick()
    assert on_disk(rec.path) == [1]
    clock.now = 5000.5
    rec.on_event(event(2, 0.5))  # 0.25 s after that flush: out at once
    assert on_disk(rec.path) == [1, 2]
    rec.close()


def test_a_log_that_can_be_seen_is_readable_and_a_failed_start_leaves_none(tmp_path: Path) -> None:
    """The log appears under the session's name only once its header, metadata and attachments are
    on disk (a SIGTERM right after the file appeared found it empty); a start that fails part-way
    (here an attachment that cannot be read; in life a signal) leaves no half-begun file behind."""
    story = tmp_path / "story.toml"
    story.write_text("title = 'x'\n")
    path = tmp_path / "logs" / "s.mcap"
    recorder = McapRecorder(path, metadata={"session_id": "s"}, attachments={"story.toml": story})
    assert sorted(p.name for p in path.parent.iterdir()) == ["s.mcap"]  # no .part left beside it
    seen = read_log(path)  # readable while the session is still recording
    assert seen.session["session_id"] == "s" and seen.events == []
    recorder.close()
    broken = tmp_path / "broken" / "t.mcap"
    with pytest.raises(FileNotFoundError):
        McapRecorder(broken, metadata={}, attachments={"gone.toml": tmp_path / "gone.toml"})
    assert list(broken.parent.iterdir()) == []
