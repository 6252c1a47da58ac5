"""The rerun view: live (`--rerun save=…`, `connect=…`) and `nao-session replay`, read back with
rerun's own `RrdReader` and compared with the MCAP log read back with `read_log`."""
from __future__ import annotations

import collections
import contextlib
import io
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from runtime.core.events import PHASE, ROBOT_COMMAND, SCREEN_EVENT, SESSION, TASK_TRIAL, WIZARD
from runtime.log.reader import LogContents, read_log

REPO = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "runtime.cli.main"]
CHILD = "Zephyrine"
SHOWN = ("image_shown", "black_shown", "clip_started")
SKIP_COLUMNS = {"rerun.controls.RowId", "log_time", "log_tick"}


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rerun_ns(seconds: float) -> int:
    """Session time in ns as rerun stores a duration given in float seconds (it truncates)."""
    return int(seconds * 1e9)


# --- reading an .rrd back -------------------------------------------------------------------------

Rows = dict[str, list[tuple[tuple[int, ...], dict[str, Any]]]]


def rrd_rows(path: Path) -> Rows:
    """entity path → [(time values (session_time ns, wall_time ns) or (), {column: value})]."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    rows: Rows = collections.defaultdict(list)
    reader = RrdReader(path)
    (recording,) = reader.recordings()
    for chunk in reader.stream(store=recording):
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n not in SKIP_COLUMNS]
        columns = {}
        for name in names:
            column = batch.column(name)
            columns[name] = (column.cast(pa.int64()) if pa.types.is_temporal(column.type) else column).to_pylist()
        times = [n for n in ("session_time", "wall_time") if n in chunk.timeline_names]
        for i in range(chunk.num_rows):
            key = tuple(columns[t][i] for t in times)
            rows[chunk.entity_path].append((key, {n: columns[n][i] for n in names if n not in times}))
    return rows


def timed(rows: Rows, path: str, column: str) -> list[tuple[int, Any]]:
    """(session_time ns, first value of `column`) of every timed row of `path` that has it."""
    return sorted((key[0], values[column][0]) for key, values in rows.get(path, [])
                  if key and values.get(column) is not None)


def canonical(rows: Rows) -> dict[str, list[str]]:
    return {path: sorted(repr(r) for r in entries) for path, entries in rows.items()}


# --- one simulated session, recorded live and replayed ------------------------------------------------

class Recorded:
    def __init__(self, log: LogContents, live: Rows, replay: Rows, replay_path: Path, stdout: str) -> None:
        self.log, self.live, self.replay, self.replay_path, self.stdout = log, live, replay, replay_path, stdout


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    tmp = tmp_path_factory.mktemp("rerun")
    live_rrd = tmp / "live.rrd"
    run = cli("run", "scenarios/storytelling.toml", "--wizard", "simulated", "--robot", "fake", "--clock", "virtual",
              "--sim-child", "JATT=2,NAME=3", "--child-name", CHILD, "--seed", "7", "--log-dir", str(tmp),
              "--quiet", "--rerun", f"save={live_rrd}")
    assert run.returncode == 0, run.stderr
    (mcap,) = tmp.glob("*.mcap")
    replay_rrd = tmp / "replay.rrd"
    replayed = cli("replay", str(mcap), "--save", str(replay_rrd))
    assert replayed.returncode == 0, replayed.stderr
    return Recorded(read_log(mcap), rrd_rows(live_rrd), rrd_rows(replay_rrd), replay_rrd, replayed.stdout)


def test_every_trial_is_there_at_its_start_with_its_outcome(recorded: Recorded) -> None:
    trials = recorded.log.topic(TASK_TRIAL)
    assert {t["outcome"] for t in trials} >= {"success", "timeout"}, "the simulated child should also time out"
    for task in ("JATT", "NAME"):
        mine = [t for t in trials if t["task"] == task]
        expected = sorted((_rerun_ns(t["t_start"]), float(t["level"])) for t in mine)
        assert timed(recorded.replay, f"/tasks/{task}/trial", "Scalars:scalars") == expected
        for outcome in ("success", "timeout"):
            at = "success_at" if outcome == "success" else "t_end"
            marks = sorted((_rerun_ns(t[at]), float(t["level"])) for t in mine if t["outcome"] == outcome)
            assert timed(recorded.replay, f"/tasks/{task}/trial/{outcome}", "Scalars:scalars") == marks


def test_every_phase_change_is_a_band_and_a_line(recorded: Recorded) -> None:
    phases = [(_rerun_ns(e.t), e.data["phase"]) for e in recorded.log.events if e.topic == PHASE]
    assert [p for _, p in phases] == ["greeting", "assessment", "theme", "main", "farewell"]
    assert timed(recorded.replay, "/session/phase", "StateChange:state") == phases
    assert [p for _, p in timed(recorded.replay, "/session/phase", "TextLog:text")] == [p for _, p in phases]


def test_every_wizard_input_is_there(recorded: Recorded) -> None:
    inputs = [e for e in recorded.log.events if e.topic == WIZARD]
    rows = timed(recorded.replay, "/wizard/input", "TextLog:text")
    assert [t for t, _ in rows] == sorted(_rerun_ns(e.t) for e in inputs)
    by_time = collections.defaultdict(list)
    for t, text in rows:
        by_time[t].append(text)
    for event in inputs:
        assert any(text.startswith(event.data["action"]) for text in by_time[_rerun_ns(event.t)])
    successes = sum(1 for e in inputs if e.data["action"] == "success")
    assert successes >= 10 and sum(1 for _, text in rows if text.startswith("success")) == successes


def test_every_screen_change_shows_its_picture(recorded: Recorded) -> None:
    from PIL import Image

    for screen in ("left", "right"):
        shown = [e.data for e in recorded.log.events if e.topic == SCREEN_EVENT and e.data["screen"] == screen
                 and e.data["kind"] in SHOWN]
        images = timed(recorded.replay, f"/screens/{screen}", "EncodedImage:blob")
        states = timed(recorded.replay, f"/screens/{screen}", "StateChange:state")
        assert [t for t, _ in images] == [_rerun_ns(d["presented_at"]) for d in shown]
        assert {t for t, _ in states} >= {t for t, _ in images}
        for data, (_, blob) in zip(shown, images):
            picture = Image.open(io.BytesIO(bytes(blob)))
            assert picture.format == "JPEG" and picture.width <= 320 and picture.height <= 180
            brightest = max(picture.convert("L").getextrema())
            if data["kind"] == "black_shown":
                assert brightest < 20
            else:
                assert brightest > 60, f"{data} shows an (almost) black picture"
        clips = [d for d in shown if d["kind"] == "clip_started"]
        assert clips, f"no clip played on the {screen} screen"


def test_clip_shows_its_parts_still(recorded: Recorded) -> None:
    """A clip is shown by its part's still (its first frame): the same picture as `image` of that still."""
    story = recorded.log.attachments["story.toml"].decode()
    import tomllib

    stills = {p["clip"]: p["still"] for p in tomllib.loads(story)["parts"]}
    pictures: dict[str, bytes] = {}
    for screen in ("left", "right"):
        shown = [e.data for e in recorded.log.events if e.topic == SCREEN_EVENT and e.data["screen"] == screen
                 and e.data["kind"] in SHOWN]
        for data, (_, blob) in zip(shown, timed(recorded.replay, f"/screens/{screen}", "EncodedImage:blob")):
            media = data.get("media")
            if media:
                pictures.setdefault(stills.get(media, media), bytes(blob))
                assert pictures[stills.get(media, media)] == bytes(blob)


def test_robot_speech_is_there_with_the_name_redacted(recorded: Recorded) -> None:
    said = sorted((_rerun_ns(e.t), e.data["args"]["text"]) for e in recorded.log.events
                  if e.topic == ROBOT_COMMAND and e.data["op"] == "say")
    assert timed(recorded.replay, "/robot/speech", "TextLog:text") == said
    assert any("[Name]" in text for _, text in said)
    everything = repr(recorded.replay) + repr(recorded.live)
    assert CHILD.lower() not in everything.lower()


def test_session_text_link_profile_and_story(recorded: Recorded) -> None:
    session = [e for e in recorded.log.events if e.topic == SESSION]
    texts = [text for _, text in timed(recorded.replay, "/session/events", "TextLog:text")]
    assert texts[0] == "start" and texts[-1] == "end: finished" and len(texts) == len(session)
    assert [s for _, s in timed(recorded.replay, "/robot/link", "StateChange:state")] == ["up"]
    # The assessment's profile, then the same with IMIT once the imitation prompts are coded.
    profiles = [e for e in recorded.log.events if e.topic == "/profile"]
    docs = timed(recorded.replay, "/profile", "TextDocument:text")
    assert len(docs) == len(profiles) == 2 and "IMIT" in profiles[-1].data and "IMIT" not in profiles[0].data
    for profile, doc in zip(profiles, docs, strict=True):
        assert doc[0] == _rerun_ns(profile.t) and f"| RJA | {profile.data['RJA']} |" in doc[1]
    assert timed(recorded.replay, "/profile/RNA", "Scalars:scalars") == [
        (_rerun_ns(p.t), float(p.data["RNA"])) for p in profiles]
    assert len(timed(recorded.replay, "/story", "TextLog:text")) == len(recorded.log.topic("/story"))


def test_recording_carries_the_session_id_and_metadata(recorded: Recorded) -> None:
    from rerun.chunk import RrdReader

    meta = recorded.log.session
    (store,) = RrdReader(recorded.replay_path).recordings()
    assert store.application_id == "nao_session" and store.recording_id == meta["session_id"]
    ((_, props),) = recorded.replay["/__properties/session"]
    assert {k: v[0] for k, v in props.items()} == meta
    names = [v["RecordingInfo:name"][0] for _, v in recorded.replay["/__properties"] if "RecordingInfo:name" in v]
    assert names == [f"{meta['title']} · {meta['session_id']}"]


def test_wall_clock_timeline_follows_the_log(recorded: Recorded) -> None:
    wall = {_rerun_ns(e.t): round(e.wall * 1e9) for e in recorded.log.events if e.topic == WIZARD}
    for key, _ in recorded.replay["/wizard/input"]:
        assert abs(key[1] - wall[key[0]]) < 1_000  # ns: float seconds since the epoch carry ~0.2 µs
    assert recorded.replay["/wizard/input"][0][0][1] > 1.6e18  # a real date, not seconds since start


def test_default_blueprint_is_in_the_recording(recorded: Recorded) -> None:
    from rerun.chunk import RrdReader

    reader = RrdReader(recorded.replay_path)
    (blueprint,) = reader.blueprints()
    views = set()
    for chunk in reader.stream(store=blueprint):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            kind = batch.column("ViewBlueprint:class_identifier").to_pylist()[0][0]
            origin = batch.column("ViewBlueprint:space_origin").to_pylist()[0][0]
            views.add((kind, origin.strip("/")))
    assert views == {("StateTimeline", ""), ("TimeSeries", "tasks/JATT"), ("TimeSeries", "tasks/NAME"),
                     ("TimeSeries", "belief"), ("2D", "screens/left"), ("2D", "screens/right"), ("TextLog", "robot"), ("TextLog", "wizard"),
                     ("TextLog", "tasks"), ("TextLog", ""), ("TextDocument", "profile")}


def test_live_recording_equals_the_replay_of_its_log(recorded: Recorded) -> None:
    live, replay = canonical(recorded.live), canonical(recorded.replay)
    assert sorted(live) == sorted(replay)
    for path in live:
        assert live[path] == replay[path], path
    assert sum(len(v) for v in live.values()) > 500


# --- failure paths --------------------------------------------------------------------------------------

def test_unreachable_viewer_warns_and_the_session_runs_to_the_end(tmp_path: Path) -> None:
    address = f"rerun+http://127.0.0.1:{closed_port()}/proxy"
    started = time.monotonic()
    run = cli("run", "scenarios/storytelling.toml", "--wizard", "simulated", "--robot", "fake", "--clock", "virtual",
              "--log-dir", str(tmp_path), "--quiet", "--rerun", f"connect={address}")
    assert run.returncode == 0, run.stderr
    assert f"no rerun viewer answers at {address}" in run.stderr and "MCAP log is complete" in run.stderr
    assert "Traceback" not in run.stderr
    assert time.monotonic() - started < 60
    (mcap,) = tmp_path.glob("*.mcap")
    log = read_log(mcap)
    assert not log.damaged
    assert log.topic(SESSION)[-1] == {"kind": "end", "outcome": "finished"} or any(
        d.get("kind") == "end" and d.get("outcome") == "finished" for d in log.topic(SESSION))
    assert len(log.topic(TASK_TRIAL)) >= 24 and len(log.topic(PHASE)) == 5


def test_a_viewer_that_accepts_but_never_answers_drops_the_oldest_events(tmp_path: Path) -> None:
    """A viewer that accepts TCP but never speaks gRPC. Events arrive faster than the feeder drains them
    (every 0.2 s): the buffer stays bounded, the oldest are dropped and counted, and close() returns
    within its bound (the view's process is killed) although rerun's disconnect from such a viewer
    hangs for seconds."""
    script = textwrap.dedent("""
        import socket, sys, time
        from runtime.core.events import Event
        from runtime.viewer.live import RerunView, parse_target
        listener = socket.socket(); listener.bind(("127.0.0.1", 0)); listener.listen(8)
        port = listener.getsockname()[1]
        view = RerunView(parse_target(f"connect=127.0.0.1:{port}", None), {"session_id": "stuck"}, buffer_events=100)
        view._thread.start()
        time.sleep(0.3)                                 # the thread has attached its gRPC sink
        for i in range(1000):
            view.on_event(Event("/wizard", t=i * 0.01, data={"action": "mark", "accepted": True}, seq=i, wall=1.8e9))
        began = time.monotonic(); view.close(); closing = time.monotonic() - began
        print(view.dropped, view.sent_events, round(closing, 1))
        sys.stdout.flush(); import os; os._exit(0)     # skip rerun's exit-time flush to a dead viewer
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert run.returncode == 0, run.stderr
    dropped, sent, closing = run.stdout.split()
    assert int(dropped) == 900
    assert float(closing) <= 10.0
    assert "dropped 900 events" in run.stderr


def test_replay_of_a_log_whose_writer_was_killed(tmp_path: Path) -> None:
    errors = tmp_path / "stderr.txt"
    with errors.open("w") as err:
        proc = subprocess.Popen([*CLI, "run", "scenarios/smoke.toml", "--wizard", "simulated", "--robot", "fake",
                                 "--clock", "real", "--log-dir", str(tmp_path), "--quiet"], cwd=REPO,
                                stdout=subprocess.DEVNULL, stderr=err)
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and proc.poll() is None and not _trials_written(tmp_path):
                time.sleep(0.5)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL, errors.read_text()
    (mcap,) = tmp_path.glob("*.mcap")
    log = read_log(mcap)
    assert log.damaged and log.topic(TASK_TRIAL)
    run = cli("replay", str(mcap))
    assert run.returncode == 0, run.stderr
    assert "not closed properly" in run.stderr and f"replaying the {len(log.events)} events" in run.stderr
    rows = rrd_rows(mcap.with_suffix(".rrd"))
    trials = log.topic(TASK_TRIAL)
    got = [k for task in ("JATT", "NAME") for k in timed(rows, f"/tasks/{task}/trial", "Scalars:scalars")]
    assert sorted(got) == sorted((_rerun_ns(t["t_start"]), float(t["level"])) for t in trials)


def test_a_killed_session_leaves_a_readable_rrd_and_no_view_process(tmp_path: Path) -> None:
    """The view's own process ends when the session's process is killed (its stdin closes) and
    finishes the .rrd with what it had received."""
    import psutil

    live = tmp_path / "live.rrd"
    proc = subprocess.Popen([*CLI, "run", "scenarios/smoke.toml", "--wizard", "simulated", "--robot", "fake",
                             "--clock", "real", "--log-dir", str(tmp_path), "--quiet", "--rerun", f"save={live}"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and not _trials_written(tmp_path):
            time.sleep(0.5)
        views = [c for c in psutil.Process(proc.pid).children(recursive=True) if "child_main" in " ".join(c.cmdline())]
        time.sleep(1.0)                                # a few drains of the feeder
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert len(views) == 1
    _, alive = psutil.wait_procs(views, timeout=30)
    assert not alive
    rows = rrd_rows(live)
    texts = [str(v) for _, v in timed(rows, "/session/events", "TextLog:text")]
    assert texts and texts[0].startswith("start")
    trials = read_log(next(tmp_path.glob("*.mcap"))).topic(TASK_TRIAL)
    got = set(timed(rows, "/tasks/JATT/trial", "Scalars:scalars"))
    logged = {(_rerun_ns(t["t_start"]), float(t["level"])) for t in trials if t["task"] == "JATT"}
    # Not vacuous: the session was killed only after a trial was in the log and the feeder had a
    # second to pass it on, so the live recording has at least that trial (an empty set would
    # pass a bare subset check).
    assert logged and got, (logged, got)
    # The live view shows no trial the log contradicts. The killed session's log may lack its
    # newest records (flushed in order, within the crash-safety bound: docs/safety.md), so a trial
    # the view has and the log lacks must be newer than every trial the log has (seen in CI: the
    # view had trial 2, 1.8 s after trial 1, and the log had not flushed it yet).
    newest_logged = max(t_start for t_start, _ in logged)
    assert all(trial in logged or trial[0] > newest_logged for trial in got), (got, logged)


def _trials_written(folder: Path) -> bool:
    logs = list(folder.glob("*.mcap"))
    if not logs:
        return False
    try:
        return len(read_log(logs[0]).topic(TASK_TRIAL)) >= 1
    except Exception:
        return False


@pytest.mark.parametrize("spec, problem", [
    ("bogus", "unknown rerun target 'bogus'"),
    ("connect=ftp://x:1", "not a rerun viewer address"),
    ("save=", "unknown rerun target"),
])
def test_bad_rerun_option_is_a_user_error(tmp_path: Path, spec: str, problem: str) -> None:
    run = cli("run", "scenarios/smoke.toml", "--wizard", "simulated", "--robot", "fake", "--clock", "virtual",
              "--log-dir", str(tmp_path), "--quiet", "--rerun", spec)
    assert run.returncode == 2 and "--rerun" in run.stderr and problem in run.stderr, run.stderr
    assert "Traceback" not in run.stderr


def test_replay_user_errors(tmp_path: Path) -> None:
    missing = cli("replay", str(tmp_path / "nope.mcap"))
    assert missing.returncode == 2 and "no such log file" in missing.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all" * 10)
    bad = cli("replay", str(junk))
    assert bad.returncode == 2 and "junk.mcap" in bad.stderr and "Traceback" not in bad.stderr
    nowhere = cli("replay", str(junk), "--connect", f"127.0.0.1:{closed_port()}")
    assert nowhere.returncode == 2 and "Traceback" not in nowhere.stderr


def test_replay_into_an_unwritable_place_is_a_user_error(recorded: Recorded, tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("")
    log = recorded.log.path
    run = cli("replay", str(log), "--save", str(tmp_path / "a-file" / "out.rrd"))
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    assert f"--save: {tmp_path / 'a-file'} is a file, not a folder for out.rrd" in run.stderr  # issue 20
    wrong = cli("replay", str(log), "--save", str(tmp_path / "out.txt"))
    assert wrong.returncode == 2 and "--save" in wrong.stderr
    # issue 20: no folder tree is created for a mistyped path; an existing recording needs --force
    missing = cli("replay", str(log), "--save", str(tmp_path / "no" / "such" / "out.rrd"))
    assert missing.returncode == 2 and "no folder" in missing.stderr and not (tmp_path / "no").exists()
    first = cli("replay", str(log), "--save", str(tmp_path / "out.rrd"))
    assert first.returncode == 0, first.stderr
    again = cli("replay", str(log), "--save", str(tmp_path / "out.rrd"))
    assert again.returncode == 2 and "already exists (use --force" in again.stderr
    assert cli("replay", str(log), "--save", str(tmp_path / "out.rrd"), "--force").returncode == 0
    session = cli("run", str(REPO / "scenarios" / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual",
                  "--rerun", f"save={tmp_path / 'nowhere' / 'x.rrd'}", "--log-dir", str(tmp_path / "logs"))
    assert session.returncode == 2 and "--rerun: no folder" in session.stderr and not (tmp_path / "nowhere").exists()
    recover_into = cli("recover", str(log), "-o", str(tmp_path))
    assert recover_into.returncode == 2 and "is a folder: give the file to write" in recover_into.stderr


def test_no_display_is_told_apart() -> None:
    """Issue 20: a live view spawned where there is no display ends with that reason, not only
    "the viewer did not take the last events" (runtime.viewer.live)."""
    from runtime.viewer import convert

    saved = {k: os.environ.pop(k) for k in ("DISPLAY", "WAYLAND_DISPLAY") if k in os.environ}
    try:
        assert convert.no_display() is sys.platform.startswith("linux")
        os.environ["DISPLAY"] = ":0"
        assert not convert.no_display()
    finally:
        os.environ.pop("DISPLAY", None)
        os.environ.update(saved)
    assert "DISPLAY and WAYLAND_DISPLAY are not set" in convert.NO_DISPLAY


def test_a_session_names_the_rrd_it_saved(tmp_path: Path) -> None:
    done = cli("run", str(REPO / "scenarios" / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual",
               "--rerun", f"save={tmp_path / 'view.rrd'}", "--log-dir", str(tmp_path), "--quiet")
    assert done.returncode == 0, done.stderr
    assert f"rerun timeline: {tmp_path / 'view.rrd'}" in done.stdout and (tmp_path / "view.rrd").stat().st_size > 0


def test_demo_writes_the_rrd_next_to_the_log(tmp_path: Path) -> None:
    run = cli("demo", "--log-dir", str(tmp_path))
    assert run.returncode == 0, run.stderr
    (mcap,) = tmp_path.glob("*.mcap")
    assert f"rerun timeline: {mcap.with_suffix('.rrd')}" in run.stdout   # the summary says where it is
    rows = rrd_rows(mcap.with_suffix(".rrd"))
    assert len(timed(rows, "/tasks/JATT/trial", "Scalars:scalars")) == sum(
        1 for t in read_log(mcap).topic(TASK_TRIAL) if t["task"] == "JATT")


# --- the spawned viewer listens on loopback only --------------------------------------------------------

def listening_on(port: int) -> set[str]:
    import psutil

    return {c.laddr.ip for c in psutil.net_connections("inet") if c.status == psutil.CONN_LISTEN
            and c.laddr.port == port}


def stop_process_tree(pid: int) -> None:
    import psutil

    with contextlib.suppress(psutil.NoSuchProcess):
        root = psutil.Process(pid)
        procs = [*root.children(recursive=True), root]
        for proc in procs:
            with contextlib.suppress(psutil.NoSuchProcess):
                proc.terminate()
        psutil.wait_procs(procs, timeout=5)


def wait_listening(port: int, timeout_s: float = 20.0) -> set[str]:
    deadline = time.monotonic() + timeout_s
    while not (found := listening_on(port)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return found


@pytest.fixture
def viewer_shim(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A `rerun` first on PATH that notes its pid and arguments, then runs the real `rerun` with them
    plus `--serve-grpc` (its gRPC server without the window: there is no display here; `--headless`
    panics on this machine's software renderer). Returns the file with the notes."""
    noted = tmp_path / "rerun-argv"
    shim = tmp_path / "bin" / "rerun"
    shim.parent.mkdir()
    shim.write_text(f'#!/bin/sh\nprintf "%s\\n" "$$" "$@" > {noted}\n'
                    f'exec {Path(sys.executable).parent / "rerun"} "$@" --serve-grpc >/dev/null 2>&1\n')
    shim.chmod(0o755)
    monkeypatch.setenv("PATH", f"{shim.parent}{os.pathsep}{os.environ.get('PATH', '')}")
    return noted


def noted_viewer(noted: Path) -> tuple[int, str]:
    pid, *argv = noted.read_text().strip().split("\n")
    return int(pid), " ".join(argv)


def test_spawned_viewer_binds_loopback_only(viewer_shim: Path) -> None:
    """`--rerun spawn`'s viewer, started the way the session starts it, listens on 127.0.0.1 only."""
    from runtime.viewer.convert import spawn_viewer

    port = closed_port()
    spawned = spawn_viewer(port)
    pid, argv = noted_viewer(viewer_shim)
    try:
        assert spawned == pid
        assert f"--port={port}" in argv and "--bind 127.0.0.1" in argv, argv
        assert wait_listening(port) == {"127.0.0.1"}
    finally:
        stop_process_tree(pid)


def test_replay_spawn_starts_a_loopback_viewer(recorded: Recorded, viewer_shim: Path) -> None:
    """`replay --spawn` end to end: the viewer listens on 127.0.0.1:9876 only and takes the replay."""
    from runtime.viewer.convert import SPAWN_PORT

    if listening_on(SPAWN_PORT):
        pytest.skip(f"something already listens on the viewer's port {SPAWN_PORT}")
    run = cli("replay", str(recorded.log.path), "--spawn")
    pid, argv = noted_viewer(viewer_shim)
    try:
        assert run.returncode == 0 and "warning" not in run.stderr, run.stderr
        assert "replayed session" in run.stdout and "--bind 127.0.0.1" in argv, argv
        assert listening_on(SPAWN_PORT) == {"127.0.0.1"}
    finally:
        stop_process_tree(pid)
