"""kill -9 a real-clock session at random moments: the log survives (after `recover`) and the robot
(a fake robot in its own process) is sent to its safe state by its own watchdog.

Which events were published is known from a witness (tests/_witness_run.py): the runtime is the
real `nao-session run`, plus one bus subscriber that appends each event's seq, wall time and topic
to a file with an unbuffered write. After the kill and `nao-session recover`, every event the
witness saw longer ago than the bound before the kill must be in the recovered log, in order, with no
gaps or duplicates. The bound is the documented one (README and docs/safety.md, 0.35 s: the
recorder's 0.25 s plus the session's 0.1 s tick) plus however late the session's event loop ran
around the kill, which the witness measures in the same loop; the test reports the oldest event
actually lost and counts those older than the bound.
"""
from __future__ import annotations

import bisect
import json
import random
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import CLI, REPO, SCENARIOS, FakeRobotProcess, documented_flush_bound, free_port, wait_until
from runtime.log.reader import intact_records, read_log

WITNESS = REPO / "tests" / "_witness_run.py"
KILLS = 20
LANES = 5                      # sessions killed in parallel, each against its own fake robot process
LAG_PERIOD_S = 0.02            # tests/_witness_run.py's lateness probe
WATCHDOG_S = 0.6


@dataclass
class Witnessed:
    seq: int
    wall: float
    topic: str


@dataclass
class KillOutcome:
    delay_s: float
    published: int
    recovered: int
    lost: int
    oldest_lost_age_s: float
    lost_older_than_bound: int     # lost events older than the documented bound + the measured lateness
    late_to_disk: int              # flushed events that reached the file later than that
    slowest_to_disk_s: float
    oldest_excess_s: float         # the most any lost event exceeded the bare documented bound by
    lateness_s: float              # the event loop's lateness near the kill
    watchdog_stops_before: int
    state: dict


@dataclass
class WitnessRecord:
    events: list[Witnessed]
    lags: list[tuple[float, float]]  # the lateness probe's (wall, late) wake-ups, in time order
    flushes: list[float]             # when the recorder's flushes had put their bytes in the file

    def lateness_between(self, start: float, end: float) -> float:
        """How late the event loop ran from `start` to `end`: the worst wake-up of the probe in
        that span, and a stall still going on at `end` (the probe overdue since its last wake-up)."""
        walls = [wall for wall, _ in self.lags]
        lo, hi = bisect.bisect_left(walls, start), bisect.bisect_right(walls, end)
        woke = [late for _, late in self.lags[lo:hi]]
        last = walls[hi - 1] if hi else start
        return max([0.0, end - last - LAG_PERIOD_S, *woke])

    def allowance(self, start: float, end: float, bound: float) -> float:
        """The documented bound plus the loop's lateness from `start` to `end`, as the probe can
        know it: to within one probe period, since the session's 0.1 s tick may fall due up to one
        period before the probe inside the same late callback and so be later than the probe saw."""
        return bound + self.lateness_between(start, end) + LAG_PERIOD_S


def read_witness(path: Path) -> WitnessRecord:
    record = WitnessRecord([], [], [])
    for line in path.read_text().splitlines():
        parts = line.split(" ")
        if len(parts) != 3 or not parts[2]:  # the very last line may be torn by the kill
            continue
        try:
            if parts[0] == "lag":
                record.lags.append((float(parts[1]), float(parts[2])))
            elif parts[0] == "flush":
                record.flushes.append(float(parts[1]))
            else:
                record.events.append(Witnessed(int(parts[0]), float(parts[1]), parts[2]))
        except ValueError:  # torn inside a number
            continue
    return record


def late_to_disk(record: WitnessRecord, bound: float) -> tuple[int, float]:
    """Events that reached the file (a later flush) more than `bound` plus the loop's lateness
    after being published, and the longest publish-to-disk delay seen."""
    late, worst = 0, 0.0
    for event in record.events:
        i = bisect.bisect_left(record.flushes, event.wall)
        if i == len(record.flushes):
            continue  # never flushed: lost at the kill, judged by the lost-events rule
        delay = record.flushes[i] - event.wall
        worst = max(worst, delay)
        if delay > record.allowance(event.wall, record.flushes[i], bound):
            late += 1
    return late, worst


def kill_one_session(robot: FakeRobotProcess, workdir: Path, delay_s: float, seed: int) -> KillOutcome:
    workdir.mkdir(parents=True)
    witness = workdir / "witness.txt"
    before = robot.state()["state"]["watchdog_stops"]
    proc = subprocess.Popen([sys.executable, str(WITNESS), str(witness), "run", str(SCENARIOS / "smoke.toml"),
                             "--wizard", "simulated", "--robot", f"fake+{robot.address}", "--seed", str(seed),
                             "--log-dir", str(workdir / "logs"), "--quiet"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert wait_until(lambda: witness.exists() and witness.stat().st_size > 0, timeout=30), \
            proc.stderr.read().decode() if proc.poll() is not None and proc.stderr else "no session start"
        time.sleep(delay_s)
        assert proc.poll() is None, "the session ended before the kill"
        kill_wall = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # The robot's own watchdog notices the silent heartbeat and stops it.
    assert wait_until(lambda: robot.state()["state"]["watchdog_stops"] == before + 1, timeout=10, interval=0.2)
    state = robot.state()

    logs = list((workdir / "logs").glob("*.mcap"))
    assert len(logs) == 1, logs
    fixed = workdir / "fixed.mcap"
    done = subprocess.run([*CLI, "recover", str(logs[0]), "-o", str(fixed)], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "was damaged" in done.stdout

    record = read_witness(witness)
    published = record.events
    recovered = check_recovered_log(fixed, published)
    lost = published[len(recovered):]
    bound = documented_flush_bound()
    ages = [kill_wall - w.wall for w in lost]
    # Each lost event's allowance: the documented bound plus the loop's lateness since it was published.
    over = sum(1 for w, age in zip(lost, ages, strict=True) if age > record.allowance(w.wall, kill_wall, bound))
    late, slowest = late_to_disk(record, bound)
    return KillOutcome(delay_s, len(published), len(recovered), len(lost), max(ages, default=0.0), over, late, slowest,
                       max((age - bound for age in ages), default=0.0),
                       record.lateness_between(kill_wall - bound, kill_wall), before, state)


def check_recovered_log(fixed: Path, published: list[Witnessed]) -> list[int]:
    """The recovered log is a valid MCAP whose events are a gap-free prefix of what was published."""
    log = read_log(fixed)
    assert not log.damaged, log.damage
    assert log.session.get("session_id") and log.attachments, "metadata and attachments survive"
    assert log.metadata["recovery"]["was_damaged"] == "true"
    # File order: the messages' sequence numbers rise one by one from 1.
    notes: list[str] = []
    in_file = [r.sequence for r in intact_records(fixed.read_bytes(), notes) if type(r).__name__ == "Message"]
    assert not notes
    assert in_file == list(range(1, len(in_file) + 1)), "gaps, duplicates or disorder in the recovered log"
    # read_log's time order is the same order, and each event is the one the witness saw.
    assert [e.seq for e in log.events] == in_file
    by_seq = {w.seq: w for w in published}
    for event in log.events:
        assert event.seq in by_seq, f"event {event.seq} was never published"
        assert by_seq[event.seq].topic == event.topic
        assert abs(by_seq[event.seq].wall - event.wall) < 1e-3
    return in_file


@pytest.mark.slow
def test_kill_9_at_random_moments_loses_nothing_older_than_the_bound(tmp_path: Path) -> None:
    rng = random.Random(20261213)
    delays = [round(rng.uniform(0.1, 5.0), 2) for _ in range(KILLS)]
    robots = [FakeRobotProcess(free_port(), "--time-scale", "0.25", "--watchdog", str(WATCHDOG_S)).start()
              for _ in range(LANES)]
    try:
        def lane(i: int) -> list[KillOutcome]:
            return [kill_one_session(robots[i], tmp_path / f"lane{i}" / f"kill{k:02d}", delays[k], seed=k)
                    for k in range(i, KILLS, LANES)]

        with ThreadPoolExecutor(LANES) as pool:
            outcomes = [o for lane_outcomes in pool.map(lane, range(LANES)) for o in lane_outcomes]
    finally:
        for robot in robots:
            robot.stop()

    assert len(outcomes) == KILLS
    for o in outcomes:
        assert o.lost_older_than_bound == 0, o
        assert o.late_to_disk == 0, o  # every event that was flushed, flushed within the bound
        assert o.state["still_and_silent"], o.state
        assert o.state["state"]["speaking"] is None and o.state["state"]["moving"] == []
        assert o.state["state"]["posture"] == "Stand" and o.state["state"]["stiff"], "never limp while standing"
    summary = {"kills": KILLS, "survived": len(outcomes),  # each: recovered, checked, robot safe
               "events_published": sum(o.published for o in outcomes),
               "events_recovered": sum(o.recovered for o in outcomes),
               "events_lost_total": sum(o.lost for o in outcomes),
               "events_lost_older_than_bound": sum(o.lost_older_than_bound for o in outcomes),
               "events_on_disk_later_than_bound": sum(o.late_to_disk for o in outcomes),
               "slowest_to_disk_s": round(max(o.slowest_to_disk_s for o in outcomes), 3),
               "oldest_lost_age_s": round(max(o.oldest_lost_age_s for o in outcomes), 3),
               "documented_bound_s": documented_flush_bound(),
               "worst_loop_lateness_at_a_kill_s": round(max(o.lateness_s for o in outcomes), 3),
               "kills_losing_an_event_older_than_the_bare_bound": sum(o.oldest_excess_s > 0 for o in outcomes),
               "watchdog_safe_stops": len(outcomes)}
    print("crash-safety:", json.dumps(summary))


def damaged_copy(tmp_path: Path, seed: int) -> tuple[Path, int]:
    """A whole virtual session's log cut in the middle of its last chunk, where a killed writer
    leaves it: no footer, no summary, a torn last record. Returns it and the complete event count."""
    from mcap.reader import make_reader

    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions

    result = execute(SessionOptions(program=load_scenario(SCENARIOS / "storytelling.toml"), wizard="simulated", clock="virtual", log_dir=tmp_path, console=False, seed=seed))
    assert result.log_path is not None
    with result.log_path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 2
    last = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(result.log_path.read_bytes()[: last.chunk_start_offset + last.chunk_length // 2])
    return damaged, len(read_log(result.log_path).events)


def test_inspect_and_replay_say_when_they_read_a_damaged_log(tmp_path: Path) -> None:
    damaged, complete = damaged_copy(tmp_path, seed=1)
    salvaged = read_log(damaged)
    assert salvaged.damaged and 0 < len(salvaged.events) < complete

    inspected = subprocess.run([*CLI, "inspect", str(damaged)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert inspected.returncode == 0 and "damaged" in inspected.stderr and "nao-session recover" in inspected.stderr
    assert f"{damaged} is damaged: not finished or corrupted; " in inspected.stderr
    assert_plain(inspected.stderr)
    assert "session " in inspected.stdout
    replayed = subprocess.run([*CLI, "replay", str(damaged), "--save", str(tmp_path / "r.rrd")], cwd=REPO,
                              capture_output=True, text=True, timeout=120)
    assert replayed.returncode == 0, replayed.stderr
    assert "not closed properly" in replayed.stderr and f"{len(salvaged.events)} events" in replayed.stdout
    assert_plain(replayed.stderr)

    fixed = tmp_path / "fixed.mcap"
    done = subprocess.run([*CLI, "recover", str(damaged), "-o", str(fixed)], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0 and f"wrote {len(salvaged.events)} messages" in done.stdout
    assert_plain(done.stdout)
    clean = subprocess.run([*CLI, "inspect", str(fixed)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert clean.returncode == 0 and "damaged" not in clean.stderr
    again = subprocess.run([*CLI, "recover", str(damaged), "-o", str(fixed)], cwd=REPO, capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 2 and "already exists" in again.stderr


def assert_plain(message: str) -> None:
    """A user-facing message about a damaged log: no exception class names, inner errors or huge numbers."""
    for internal in ("Error", "Exceeded", "EndOfFile", "InvalidMagic", "unpack", "opcode", "limit"):
        assert internal not in message, message
    assert message.count("(") <= 2 and not any(len(w) > 12 and w.isdigit() for w in message.split()), message


def test_unreadable_logs_and_directories_get_short_plain_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from runtime.cli.main import main as cli_main

    forged = tmp_path / "forged.mcap"  # MCAP magic, then a record claiming an absurd length
    forged.write_bytes(b"\x89MCAP0\r\n" + bytes([0x79]) + (6200683832749616).to_bytes(8, "little") + b"x" * 64)
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    for command in ("inspect", "recover", "report"):
        for path in (forged, text):
            assert cli_main([command, str(path)]) == 2
            err = capsys.readouterr().err.strip()
            assert err == (f"nao-session: error: {path}: not a readable MCAP session log: no intact record "
                           "(not an MCAP file, or damaged beyond repair)")
        assert cli_main([command, str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert f"{tmp_path}: is a directory; give" in err and "no such" not in err and "Traceback" not in err
    assert not list(tmp_path.glob("*.recovered.mcap*"))


def test_recovered_log_reads_in_rerun_and_the_mcap_library(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from runtime.log.recover import recover

    damaged, _ = damaged_copy(tmp_path, seed=2)
    recovery = recover(damaged)
    assert recovery.messages > 0
    with recovery.output.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == recovery.messages
        assert sum(1 for _ in reader.iter_messages()) == recovery.messages
    import rerun.chunk  # noqa: F401 - rerun reads it without --recover (it refuses unfinished files)

    rows = sum(c.num_rows for c in rerun.chunk.McapReader(str(recovery.output)).stream() if not c.is_static)
    assert rows == recovery.messages  # one row per message, per topic entity
