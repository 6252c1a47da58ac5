"""The session in the rerun viewer: live (a bus subscriber) and replayed (from an MCAP log).

One converter, `EventConverter`, turns session events into rerun rows; `RerunWriter` sends them
with `send_columns` on a dedicated `rr.RecordingStream` (application id "nao_session",
recording id = the session id, the session metadata as recording properties). Live sessions and
`nao-session replay` use the very same two classes, and the live view hands each event over
exactly as the MCAP recorder writes it (`encode_logged`) and reads it back as `read_log` does
(`decode_logged`), so a live recording and the replay of its log hold the same rows.

Entities (timelines `session_time`, a duration since the session started, and `wall_time`):

  session/phase            StateChange band + TextLog: greeting, assessment, theme, main, farewell
  session/events           TextLog: start, pause, resume, warnings, errors, end
  story                    TextLog: which story part and what kind of line is being told
  tasks/<TASK>/trial       Scalars: each trial's action level, at the trial's start
  tasks/<TASK>/trial/success | timeout | aborted
                           Scalars: the same level at the moment of the outcome (marked points)
  tasks/<TASK>/log         TextLog: instance plans, trial results, instance summaries
  wizard/input             TextLog: every wizard input (refused ones as warnings)
  wizard/prompt            TextLog: what the session waits for from the wizard
  robot/speech             TextLog: what the robot says (the child's name already redacted)
  robot/action             TextLog: every other robot command, failures as errors
  robot/perception         TextLog: touch, words, sounds
  robot/link               StateChange band + TextLog: up / lost
  screens/left|right       EncodedImage (what the screen shows, downscaled; a clip shows its part's
                           still, i.e. its first frame) + StateChange band (still / clip / black)
  profile                  TextDocument (the assessed profile) and profile/RJA, profile/RNA scalars
  events/<topic>           TextLog of any other topic (receiver tasks, training), as JSON

Live streaming never slows the session: `on_event` only appends to a bounded deque; the oldest
events are dropped (and counted) if the viewer cannot keep up. A feeder thread encodes what has
arrived every `DRAIN_INTERVAL_S` exactly as the MCAP recorder does and pipes it to a child process
(`child_main`), which does all the rerun work, so none of it holds the session process's GIL.
Connecting to a viewer happens in the child; a viewer that does not answer gives a warning (on
stderr and in the session log) and the session goes on with its MCAP log complete.
"""
from __future__ import annotations

import asyncio
import collections
import contextlib
import io
import json
import os
import shutil
import socket
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from runtime.errors import UserError
from runtime.events import (PHASE, PROFILE, ROBOT_COMMAND, ROBOT_EVENT, SCREEN_COMMAND, SCREEN_EVENT, SESSION,
                            STORY, TASK_INSTANCE, TASK_PROGRESS, TASK_TRIAL, WIZARD, WIZARD_PROMPT, Event)

APPLICATION_ID = "nao_session"
SESSION_TIME = "session_time"
WALL_TIME = "wall_time"
DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"
SPAWN_PORT = 9876
SPAWN_BIND = "127.0.0.1"        # the spawned viewer's gRPC server (the viewer's own default is 0.0.0.0)
BUFFER_EVENTS = 20_000          # events held for a slow viewer before the oldest are dropped
DRAIN_INTERVAL_S = 0.2          # how often the background thread sends what has arrived (fewer, bigger calls)
BATCH_EVENTS = 256              # events converted per batch of send_columns calls
PROBE_TIMEOUT_S = 1.0           # a viewer that does not accept a TCP connection within this is absent
CLOSE_TIMEOUT_FILE_S = 30.0
CLOSE_TIMEOUT_NETWORK_S = 3.0
SCREEN_FRAME_MAX = (320, 180)   # downscaled screen pictures (pixels)

OUTCOMES = ("success", "timeout", "aborted")
CLIP_CHANGES = {"clip_ended": "ended", "clip_stopped": "stopped", "clip_unmuted": "sound on"}  # screen events
CLIP_COMMANDS = {"stop": "stopped", "unmute": "sound on"}                                     # screen commands
PHASE_COLOURS = {"greeting": 0x90CAF9FF, "assessment": 0xFFB74DFF, "theme": 0xCE93D8FF,
                 "main": 0x81C784FF, "farewell": 0xB0BEC5FF}
LINK_COLOURS = {"up": 0x66BB6AFF, "lost": 0xEF5350FF}
SERIES_STYLE = {"trial": (0x42A5F5FF, "circle", 5.0), "success": (0x2E7D32FF, "diamond", 9.0),
                "timeout": (0xC62828FF, "cross", 9.0), "aborted": (0x757575FF, "asterisk", 9.0)}

# --- rows: what the converter produces ------------------------------------------------------------

TEXT, STATE, SCALAR, IMAGE, DOC, SERIES, STATES = "text", "state", "scalar", "image", "doc", "series", "states"
STATIC_KINDS = (SERIES, STATES)


@dataclass(frozen=True, slots=True)
class Row:
    """One rerun row: `kind` says which archetype `value` fills; static rows have no time."""

    path: str
    kind: str
    value: Any
    t: float = 0.0
    wall_ns: int = 0


def _wall_ns(event: Event, at: float | None = None) -> int:
    """Wall-clock ns of session time `at` (default: the event's own time)."""
    shift = 0.0 if at is None else at - event.t
    return int(round((event.wall + shift) * 1e9))


# --- what the screens show --------------------------------------------------------------------------

class ScreenFrames:
    """Downscaled JPEG pictures of story media, read from the story folder and cached.

    A clip is shown by its part's still (the clip's first frame); a clip without a still (the
    theme) by its first frame decoded with PyAV when available.
    """

    def __init__(self, story_dir: Path | None, clip_stills: dict[str, str] | None = None,
                 other_media: Iterable[str] = ()) -> None:
        self.story_dir = story_dir
        self.clip_stills = clip_stills or {}
        self.other_media = tuple(other_media)
        self._cache: dict[str, bytes | None] = {}

    def preload(self) -> None:
        """Read every picture of the story now (the live view does this before the session starts)."""
        self.black()
        for media in (*self.clip_stills.values(), *self.other_media):
            self.frame(media)

    @classmethod
    def from_metadata(cls, metadata: dict[str, str]) -> "ScreenFrames":
        story = metadata.get("story_path")
        if not story:
            return cls(None)
        path = Path(story)
        stills: dict[str, str] = {}
        other: list[str] = []
        with contextlib.suppress(OSError, tomllib.TOMLDecodeError):
            data = tomllib.loads(path.read_text(encoding="utf-8"))
            parts = data.get("parts", [])
            stills = {p["clip"]: p["still"] for p in parts if isinstance(p, dict) and "clip" in p and "still" in p}
            other = [data["theme_clip"]] if isinstance(data.get("theme_clip"), str) else []
        return cls(path.parent, stills, other)

    def frame(self, media: str | None) -> bytes | None:
        if media is None:
            return self.black()
        if media not in self._cache:
            self._cache[media] = self._load(media)
        return self._cache[media]

    def black(self) -> bytes:
        if "" not in self._cache:
            from PIL import Image

            self._cache[""] = _jpeg(Image.new("RGB", SCREEN_FRAME_MAX))
        return self._cache[""] or b""

    def _load(self, media: str) -> bytes | None:
        if self.story_dir is None:
            return None
        still = self.clip_stills.get(media)
        path = self.story_dir / (still or media)
        try:
            if still is not None or path.suffix.lower() in (".png", ".jpg", ".jpeg", ".webp", ".gif"):
                from PIL import Image

                with Image.open(path) as image:
                    return _jpeg(image)
            return _first_video_frame(path)
        except (OSError, ValueError):
            return None


def _jpeg(image: Any) -> bytes:
    picture = image.convert("RGB")
    picture.thumbnail(SCREEN_FRAME_MAX)
    out = io.BytesIO()
    picture.save(out, "JPEG", quality=80)
    return out.getvalue()


def _first_video_frame(path: Path) -> bytes | None:
    try:
        import av
    except ImportError:
        return None
    try:
        with av.open(str(path)) as container:
            for frame in container.decode(video=0):
                return _jpeg(frame.to_image())
    except (av.FFmpegError, OSError, ValueError):
        return None
    return None


# --- events → rows -----------------------------------------------------------------------------------

def _media_name(media: Any) -> str:
    return Path(str(media)).name if media else "?"


def _levels(levels: Any) -> str:
    return "-".join(str(v) for v in levels) if isinstance(levels, list) else str(levels)


class EventConverter:
    """Turns session events into rerun rows. Stateful (screen commands, styles already sent), so
    feed it every event of a session in order; live and replay do exactly that."""

    def __init__(self, frames: ScreenFrames) -> None:
        self.frames = frames
        self._screen_commands: dict[int, dict[str, Any]] = {}
        self._screen_state: dict[str, str] = {}
        self._styled: set[str] = set()
        self._handlers: dict[str, Callable[[Event], list[Row]]] = {
            SESSION: self._session, PHASE: self._phase, STORY: self._story, TASK_TRIAL: self._trial,
            TASK_INSTANCE: self._instance, TASK_PROGRESS: self._progress, PROFILE: self._profile,
            WIZARD: self._wizard, WIZARD_PROMPT: self._prompt, ROBOT_COMMAND: self._robot_command,
            ROBOT_EVENT: self._robot_event, SCREEN_COMMAND: self._screen_command, SCREEN_EVENT: self._screen_event,
        }

    def static_rows(self) -> list[Row]:
        """Styles sent once at the start: phase and link band colours."""
        return [Row("session/phase", STATES, PHASE_COLOURS), Row("robot/link", STATES, LINK_COLOURS)]

    def convert(self, event: Event) -> list[Row]:
        handler = self._handlers.get(event.topic, self._other)
        return handler(event)

    def convert_all(self, events: Iterable[Event]) -> list[Row]:
        rows: list[Row] = []
        for event in events:
            rows += self.convert(event)
        return rows

    # -- helpers
    @staticmethod
    def _text(event: Event, path: str, text: str, level: str = "INFO", at: float | None = None) -> Row:
        return Row(path, TEXT, (text, level), event.t if at is None else at, _wall_ns(event, at))

    @staticmethod
    def _at(event: Event, path: str, kind: str, value: Any, at: float | None = None) -> Row:
        return Row(path, kind, value, event.t if at is None else at, _wall_ns(event, at))

    # -- session, phase, story
    def _session(self, event: Event) -> list[Row]:
        d = event.data
        kind = str(d.get("kind", "?"))
        detail = d.get("reason") or d.get("outcome") or ""
        level = {"warning": "WARN", "error": "ERROR", "abort": "WARN", "link_lost": "WARN",
                 "screen_lost": "WARN", "pause": "WARN"}.get(kind, "INFO")
        rows = [self._text(event, "session/events", f"{kind}: {detail}" if detail else kind, level)]
        if kind == "start":
            rows.append(self._at(event, "robot/link", STATE, "up"))
        elif kind in ("link_lost", "link_restored"):
            state = "lost" if kind == "link_lost" else "up"
            rows += [self._at(event, "robot/link", STATE, state),
                     self._text(event, "robot/link", f"link {state} {detail}".strip(), level)]
        return rows

    def _phase(self, event: Event) -> list[Row]:
        phase = str(event.data.get("phase", "?"))
        mode = event.data.get("mode")
        return [self._at(event, "session/phase", STATE, phase),
                self._text(event, "session/phase", f"{phase} ({mode})" if mode else phase)]

    def _story(self, event: Event) -> list[Row]:
        d = event.data
        return [self._text(event, "story", f"{d.get('part', '?')} · {d.get('kind', '?')}")]

    # -- tasks
    def _task_rows_style(self, task: str) -> list[Row]:
        if task in self._styled:
            return []
        self._styled.add(task)
        rows = [Row(f"tasks/{task}/trial", SERIES, (f"{task} trial level", *SERIES_STYLE["trial"]))]
        rows += [Row(f"tasks/{task}/trial/{o}", SERIES, (f"{task} {o}", *SERIES_STYLE[o])) for o in OUTCOMES]
        return rows

    def _trial(self, event: Event) -> list[Row]:
        d = event.data
        task, level, outcome = str(d.get("task", "?")), float(d.get("level", 0)), str(d.get("outcome", "?"))
        t_start = float(d.get("t_start", event.t))
        t_mark = float(d.get("success_at", d.get("t_end", event.t)) if outcome == "success" else d.get("t_end", event.t))
        rows = self._task_rows_style(task)
        rows.append(self._at(event, f"tasks/{task}/trial", SCALAR, level, at=t_start))
        if outcome in OUTCOMES:
            rows.append(self._at(event, f"tasks/{task}/trial/{outcome}", SCALAR, level, at=t_mark))
        text = (f"{d.get('phase', '?')} #{d.get('index', '?')} trial {d.get('trial', '?')}: level {int(level)} "
                f"→ {outcome} ({d.get('mode', '?')}, {d.get('screen', '?')} screen)")
        rows.append(self._text(event, f"tasks/{task}/log", text, "WARN" if outcome == "aborted" else "INFO",
                               at=t_mark))
        return rows

    def _instance(self, event: Event) -> list[Row]:
        d = event.data
        task = str(d.get("task", "?"))
        result = (f"success at trial {d['success_trial']} (level {d.get('success_level')})"
                  if d.get("success_trial") else "no success")
        skipped = " — skipped" if d.get("skipped") else ""
        text = (f"{d.get('phase', '?')} #{d.get('index', '?')} done ({d.get('mode', '?')}, {d.get('screen', '?')} "
                f"screen, part {d.get('part', '?')}): executed {_levels(d.get('executed', []))} of plan "
                f"{_levels(d.get('plan', []))}, {result}{skipped}")
        return [self._text(event, f"tasks/{task}/log", text)]

    def _progress(self, event: Event) -> list[Row]:
        d = event.data
        task = str(d.get("task", "?"))
        kind = d.get("kind")
        if kind == "instance_started":
            text = (f"{d.get('phase', '?')} #{d.get('index', '?')} starts: {d.get('mode', '?')}, "
                    f"{d.get('screen', '?')} screen, plan {_levels(d.get('plan', []))}")
            return self._task_rows_style(task) + [self._text(event, f"tasks/{task}/log", text)]
        if kind == "trial_started":
            text = f"{d.get('phase', '?')} #{d.get('index', '?')} trial {d.get('trial', '?')} (level {d.get('level', '?')}) starts"
            return [self._text(event, f"tasks/{task}/log", text, "DEBUG")]
        return []

    def _profile(self, event: Event) -> list[Row]:
        d = event.data
        samples = d.get("samples", {}) if isinstance(d.get("samples"), dict) else {}
        lines = ["## Assessed profile", "", "| feature | value | samples |", "|---|---|---|"]
        lines += [f"| {f} | {d.get(f, '?')} | {_levels(samples.get(f, []))} |" for f in ("RJA", "RNA")]
        if d.get("assessed") is False:
            lines += ["", "_not every assessment instance ran: the profile is incomplete_"]
        rows = [self._at(event, "profile", DOC, "\n".join(lines))]
        rows += [self._at(event, f"profile/{f}", SCALAR, float(d[f])) for f in ("RJA", "RNA")
                 if isinstance(d.get(f), (int, float))]
        return rows

    # -- wizard
    def _wizard(self, event: Event) -> list[Row]:
        d = event.data
        text = str(d.get("action", "?"))
        if "value" in d:
            text += f" = {d['value']}"
        if "task" in d:
            text += f"  [{d['task']} trial {d.get('trial', '?')}]"
        if d.get("key"):
            text += f"  (key {d['key']})"
        if not d.get("accepted", True):
            text += f"  — refused: {d.get('reason', '')}"
        return [self._text(event, "wizard/input", text, "INFO" if d.get("accepted", True) else "WARN")]

    def _prompt(self, event: Event) -> list[Row]:
        d = event.data
        extra = ", ".join(f"{k}={v}" for k, v in d.items() if k != "kind")
        return [self._text(event, "wizard/prompt", f"{d.get('kind', '?')}" + (f" ({extra})" if extra else ""))]

    # -- robot
    def _robot_command(self, event: Event) -> list[Row]:
        d = event.data
        op = str(d.get("op", "?"))
        args = d.get("args", {}) if isinstance(d.get("args"), dict) else {}
        if op == "say":
            return [self._text(event, "robot/speech", str(args.get("text", "")))]
        detail = " ".join(f"{k}={json.dumps(v) if isinstance(v, (dict, list)) else v}" for k, v in args.items())
        return [self._text(event, "robot/action", f"{op} {detail}".strip(), "WARN" if op == "stop" else "DEBUG")]

    def _robot_event(self, event: Event) -> list[Row]:
        d = event.data
        kind = str(d.get("kind", "?"))
        if kind == "failed":
            return [self._text(event, "robot/action", f"{d.get('op', '?')} failed: {d.get('error', '')}", "ERROR")]
        if kind in ("touch", "word", "sound"):
            detail = ", ".join(f"{k}={v}" for k, v in d.items() if k != "kind")
            return [self._text(event, "robot/perception", f"{kind}: {detail}")]
        if kind in ("link_lost", "link_restored"):
            return [self._text(event, "robot/link", f"backend reports {kind} {d.get('address', '')}".strip(),
                               "WARN" if kind == "link_lost" else "INFO")]
        return []

    # -- screens
    def _screen_command(self, event: Event) -> list[Row]:
        d = event.data
        screen, op = str(d.get("screen", "?")), str(d.get("op", "?"))
        if isinstance(d.get("id"), int):
            self._screen_commands[d["id"]] = d
        if op in CLIP_COMMANDS and screen in self._screen_state:
            label = f"{self._screen_state[screen].split(' · ')[0]} · {CLIP_COMMANDS[op]}"
            self._screen_state[screen] = label
            return [self._at(event, f"screens/{screen}", STATE, label)]
        return []

    def _screen_event(self, event: Event) -> list[Row]:
        d = event.data
        screen, kind = str(d.get("screen", "?")), str(d.get("kind", "?"))
        at = float(d["presented_at"]) if isinstance(d.get("presented_at"), (int, float)) else event.t
        command_id = d.get("command_id")
        command = self._screen_commands.get(command_id, {}) if isinstance(command_id, int) else {}
        args = command.get("args", {}) if isinstance(command.get("args"), dict) else {}
        media = d.get("media") or args.get("media")
        path = f"screens/{screen}"
        if kind in CLIP_CHANGES:
            base = self._screen_state.get(screen, f"clip {_media_name(media)}").split(" · ")[0]
            return [self._at(event, path, STATE, self._set_state(screen, f"{base} · {CLIP_CHANGES[kind]}"), at)]
        if kind not in ("image_shown", "black_shown", "clip_started"):
            return [self._at(event, path, STATE, self._set_state(screen, kind.replace("_shown", "")), at)]
        frame: bytes | None
        if kind == "black_shown":
            label, frame = "black", self.frames.black()
        elif kind == "image_shown":
            label, frame = f"still {_media_name(media)}", self.frames.frame(media)
        else:
            sound = "muted" if args.get("muted") else "sound"
            label, frame = f"clip {_media_name(media)} · {sound}", self.frames.frame(media)
        rows = [self._at(event, path, STATE, self._set_state(screen, label), at)]
        if frame is not None:
            rows.append(self._at(event, path, IMAGE, frame, at))
        return rows

    def _set_state(self, screen: str, label: str) -> str:
        self._screen_state[screen] = label
        return label

    # -- anything else
    def _other(self, event: Event) -> list[Row]:
        path = "events/" + event.topic.strip("/").replace("/", "_")
        return [self._text(event, path, json.dumps(event.data, separators=(",", ":"), default=str))]


# --- rows → rerun ----------------------------------------------------------------------------------

def default_blueprint() -> Any:
    """Bands on top, trials and screens in the middle, text logs at the bottom."""
    import rerun.blueprint as rrb

    levels = rrb.ScalarAxis(range=(0.5, 5.5))
    whole = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.StateTimelineView(origin="/", contents=["session/phase", "robot/link", "screens/left",
                                                         "screens/right"], name="phase · robot link · screens",
                                  time_view=rrb.TimeAxis(view_range=whole)),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="tasks/JATT", name="JATT trials (level; ◆ success, ✕ timeout)",
                                   axis_y=levels, axis_x=rrb.TimeAxis(view_range=whole)),
                rrb.TimeSeriesView(origin="tasks/NAME", name="NAME trials (level; ◆ success, ✕ timeout)",
                                   axis_y=levels, axis_x=rrb.TimeAxis(view_range=whole)),
                rrb.Spatial2DView(origin="screens/left", name="left screen"),
                rrb.Spatial2DView(origin="screens/right", name="right screen"),
                column_shares=[3, 3, 2, 2],
            ),
            rrb.Horizontal(
                rrb.TextLogView(origin="robot", name="robot: speech, actions, link"),
                rrb.TextLogView(origin="wizard", name="wizard inputs and prompts"),
                rrb.TextLogView(origin="tasks", name="trials and task instances"),
                rrb.Vertical(rrb.TextLogView(origin="/", contents=["session/**", "story/**", "events/**"],
                                             name="session and story"),
                             rrb.TextDocumentView(origin="profile", name="assessed profile")),
            ),
            row_shares=[3, 4, 4],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=SESSION_TIME, state="collapsed"),
    )


class RerunWriter:
    """Sends rows to a recording stream, one `send_columns` call per entity and archetype."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream
        self.rows = 0
        self._started = False

    def begin(self, metadata: dict[str, str], static_rows: list[Row], *, blueprint: bool = True) -> None:
        import rerun as rr

        if blueprint:
            self.stream.send_blueprint(default_blueprint())
        title = metadata.get("title", "session")
        self.stream.send_recording_name(f"{title} · {metadata.get('session_id', '?')}")
        if metadata:
            values = {k: str(v) for k, v in sorted(metadata.items())}
            self.stream.send_property("session", rr.AnyValues(**values))  # type: ignore[arg-type]
        self.write(static_rows)

    def write(self, rows: list[Row]) -> None:
        if not rows:
            return
        timed = [r for r in rows if r.kind not in STATIC_KINDS]
        if timed and not self._started:
            self._started = True
            self.stream.send_recording_start_time_nanos(min(r.wall_ns for r in timed))
        groups: dict[tuple[str, str], list[Row]] = {}
        for row in rows:
            groups.setdefault((row.path, row.kind), []).append(row)
        for (path, kind), group in groups.items():
            self._send(path, kind, group)
        self.rows += len(rows)

    def _send(self, path: str, kind: str, rows: list[Row]) -> None:
        import numpy as np
        import rerun as rr

        if kind in STATIC_KINDS:
            for row in rows:
                self.stream.log(path, _static_archetype(kind, row.value), static=True)
            return
        indexes = [rr.TimeColumn(SESSION_TIME, duration=np.array([r.t for r in rows], dtype=np.float64)),
                   rr.TimeColumn(WALL_TIME, timestamp=np.array([r.wall_ns for r in rows], dtype="datetime64[ns]"))]
        self.stream.send_columns(path, indexes=indexes, columns=_columns(kind, [r.value for r in rows]))


def _columns(kind: str, values: list[Any]) -> Any:
    import numpy as np
    import rerun as rr

    if kind == TEXT:
        return rr.TextLog.columns(text=[v[0] for v in values], level=[v[1] for v in values])
    if kind == STATE:
        return rr.StateChange.columns(state=values)
    if kind == SCALAR:
        return rr.Scalars.columns(scalars=np.array(values, dtype=np.float64))
    if kind == IMAGE:
        return rr.EncodedImage.columns(blob=values, media_type=["image/jpeg"] * len(values))
    if kind == DOC:
        return rr.TextDocument.columns(text=values, media_type=["text/markdown"] * len(values))
    raise ValueError(f"unknown row kind {kind!r}")


def _static_archetype(kind: str, value: Any) -> Any:
    import rerun as rr

    if kind == SERIES:
        name, colour, marker, size = value
        return rr.SeriesPoints(colors=[colour], markers=[marker], names=[name], marker_sizes=[size])
    values = list(value)
    return rr.StateConfiguration(values=values, colors=[value[v] for v in values])


def new_stream(recording_id: str) -> Any:
    import rerun as rr

    # send_properties=False: no automatic start time (it would be "now"); RerunWriter sends the session's own.
    return rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=False)


# --- where the rows go -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Target:
    """Parsed `--rerun` spec: kind is spawn, connect or save."""

    kind: str
    address: str = ""
    path: Path | None = None

    @property
    def network(self) -> bool:
        return self.kind in ("spawn", "connect")


def viewer_url(address: str) -> str:
    """`host:port`, `rerun+http://host:port[/proxy]` → a gRPC URL rerun accepts."""
    text = address.strip()
    if "://" not in text:
        text = f"rerun+http://{text}"
    parts = urlsplit(text)
    if parts.scheme not in ("rerun+http", "rerun+https", "rerun", "http", "https") or not parts.hostname:
        raise UserError(f"not a rerun viewer address: {address!r} (expected HOST:PORT or "
                        f"rerun+http://HOST:PORT/proxy)", where="--rerun")
    try:
        port = parts.port or 9876
    except ValueError:
        raise UserError(f"bad port in {address!r}", where="--rerun") from None
    scheme = parts.scheme if parts.scheme.startswith("rerun") else f"rerun+{parts.scheme}"
    return f"{scheme}://{parts.hostname}:{port}{parts.path or '/proxy'}"


def parse_target(spec: str, log_path: Path | None) -> Target:
    """spawn | connect | connect=ADDR | save=PATH | save=auto (next to the MCAP, same stem, .rrd)."""
    kind, sep, arg = spec.strip().partition("=")
    if kind == "spawn" and not sep:
        return Target("spawn", address=f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy")
    if kind == "connect":
        return Target("connect", address=viewer_url(arg) if sep else DEFAULT_VIEWER)
    if kind == "save" and arg:
        if arg == "auto":
            if log_path is None:
                raise UserError("save=auto puts the .rrd next to the session log, but this session "
                                "writes no log; give save=PATH", where="--rerun")
            return Target("save", path=log_path.with_suffix(".rrd"))
        return Target("save", path=Path(arg))
    raise UserError(f"unknown rerun target {spec!r}: expected off, spawn, connect[=ADDR], save=PATH or "
                    f"save=auto", where="--rerun")


def viewer_answers(url: str, timeout_s: float = PROBE_TIMEOUT_S) -> bool:
    """Whether something accepts TCP connections at the viewer's address (gRPC would block ~5 s)."""
    parts = urlsplit(url)
    try:
        with socket.create_connection((parts.hostname or "127.0.0.1", parts.port or 9876), timeout=timeout_s):
            return True
    except OSError:
        return False


def _ensure_viewer_on_path() -> None:
    """`rr.spawn` looks for the `rerun` executable on PATH; the venv's copy sits next to python."""
    here = Path(sys.executable).parent
    if shutil.which("rerun") is None and (here / "rerun").exists():
        os.environ["PATH"] = f"{here}{os.pathsep}{os.environ.get('PATH', '')}"


def viewer_spawn_options(port: int = SPAWN_PORT) -> dict[str, Any]:
    """The arguments of `rerun_bindings.spawn`: `rr.spawn`'s own, plus `--bind 127.0.0.1` for the viewer.

    `rr.spawn` cannot say where the viewer binds (rerun issue #5882), so the viewer would listen on
    0.0.0.0: on every interface of the lab machine. The binding it calls takes extra viewer arguments.
    """
    return {"port": port, "memory_limit": "75%", "server_memory_limit": "1GiB", "hide_welcome_screen": False,
            "detach_process": True, "executable_name": "rerun", "executable_path": None,
            "extra_args": ["--bind", SPAWN_BIND], "extra_env": [("RERUN_APP_ONLY", "true")]}


def spawn_viewer(port: int = SPAWN_PORT) -> int | None:
    """Start the `rerun` viewer listening on 127.0.0.1:`port` only; its pid (None: one was already there).

    Like `rr.spawn(connect=False)`: no new viewer when something already listens on the port, and it
    returns once the viewer accepts connections. Raises RuntimeError when it cannot be started.
    """
    import rerun_bindings

    _ensure_viewer_on_path()
    try:
        pid: int | None = rerun_bindings.spawn(**viewer_spawn_options(port))
    except TypeError as exc:   # a rerun whose binding takes no viewer arguments: never open 0.0.0.0
        raise RuntimeError(f"this rerun cannot bind its viewer to {SPAWN_BIND} ({exc}); start "
                           f"`rerun --bind {SPAWN_BIND}` yourself and use --rerun connect") from None
    return pid


def attach_sinks(stream: Any, targets: list[Target]) -> list[str]:
    """Attach the stream to every reachable target; return what could not be reached, and why.

    Viewers are probed first: rerun's gRPC connect to an address nobody listens on blocks ~5 s,
    then stalls the process's exit for as long.
    """
    import rerun as rr

    sinks: list[Any] = []
    problems: list[str] = []
    for target in targets:
        if target.kind == "save":
            assert target.path is not None
            try:
                target.path.parent.mkdir(parents=True, exist_ok=True)
                target.path.open("wb").close()  # rerun would only fail later, in set_sinks
            except OSError as exc:
                problems.append(f"cannot write {target.path} ({exc.strerror or exc})")
                continue
            sinks.append(rr.FileSink(str(target.path)))
            continue
        if target.kind == "spawn":
            try:
                spawn_viewer(SPAWN_PORT)
            except (RuntimeError, OSError) as exc:
                problems.append(f"could not start the rerun viewer ({str(exc).strip().splitlines()[0]})")
                continue
        if viewer_answers(target.address):
            sinks.append(rr.GrpcSink(target.address))
        else:
            problems.append(f"no rerun viewer answers at {target.address}")
    if sinks:
        stream.set_sinks(*sinks)
    return problems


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
CHUNK_EVENTS = 64               # records pickled per pipe write
YIELD_EVERY = 4                 # events the feeder encodes (~40 µs holding the GIL) before it sleeps
YIELD_S = 50e-6                 # that sleep: long enough for the session's thread to take the GIL
READY_TIMEOUT_S = 20.0          # start() waits this long for the child's imports and pictures
CHILD_NICE = 5                  # the child yields the CPU to the session and the robot processes
_END_OF_DRAIN = None            # a pipe message: the chunks of one drain are complete, send them


LoggedRecord = tuple[str, int, int, bytes]


def logged_json() -> json.JSONEncoder:
    """The recorder's JSON (compact; `str` of anything JSON has no type for). Make one and reuse it:
    `json.dumps` with arguments builds a new encoder on every call."""
    return json.JSONEncoder(separators=(",", ":"), default=str)


def _log_ns(seconds: float) -> int:
    return max(0, int(round(seconds * 1e9)))      # the recorder's log and publish times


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
    return [sys.executable, "-c", "from runtime.rerun_view import child_main; raise SystemExit(child_main())"]


def _child_env() -> dict[str, str]:
    root = str(Path(__file__).resolve().parent.parent)
    path = os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{path}" if path else root}


class RerunView:
    """A bus subscriber that streams the session to rerun through a child process."""

    def __init__(self, target: Target, metadata: dict[str, str], *, bus: Any = None,
                 loop: asyncio.AbstractEventLoop | None = None, buffer_events: int = BUFFER_EVENTS) -> None:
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
        self.sent_events = 0      # events handed to the child
        self.rows = 0             # rows the child sent to rerun (known once it is done)
        # Its own process group: a Ctrl-C at the terminal reaches the session only, which closes
        # the view; the child ends when its stdin closes, also when the session's process is
        # killed. Not its own session: with the kernel's autogroup scheduling, a new session is
        # a new group with a CPU share equal to the session's whole process, and `nice` would
        # count only inside it.
        self._child = subprocess.Popen(_child_argv(), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       env=_child_env(), process_group=0)
        assert self._child.stdin is not None
        self._pipe = self._child.stdin.fileno()
        config = {"target": (target.kind, target.address, str(target.path) if target.path else None),
                  "metadata": self.metadata}
        self._write(pickle.dumps(config, protocol=5))
        self._reader = threading.Thread(target=self._read_reports, name="rerun-view-reports", daemon=True)
        self._reader.start()
        self._thread = threading.Thread(target=self._feed, name="rerun-view", daemon=True)

    @classmethod
    def start(cls, spec: str, bus: Any, metadata: dict[str, str], log_path: Path | None = None) -> "RerunView":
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
            _warn(f"the viewer did not take the last events within {timeout:g} s; "
                  f"the MCAP log is complete (replay it with `nao-session replay`)")
        if self.dropped:
            _warn(f"the live view dropped {self.dropped} events (the viewer was too slow); "
                  f"the MCAP log has them all (replay it with `nao-session replay`)")

    def _wait_child(self, timeout: float) -> bool:
        """Wait for the child to exit; kill it after `timeout`. Whether it ended by itself."""
        import subprocess

        if not self._thread.is_alive():   # else the feeder closes the pipe (never under its feet)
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
        except OSError:                       # the child went away: its report or exit says why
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
            view = view[os.write(self._pipe, view):]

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
                    self._on_report(json.loads(text[len(REPORT_PREFIX):]))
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
            from runtime.events import SESSION as topic

            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._bus.publish, topic, {"kind": "warning",
                                                                           "reason": f"rerun: {message}"})


# --- the child process --------------------------------------------------------------------------------

def _report(**fields: Any) -> None:
    """One line to the session's process; if it is gone, nobody listens (and nothing is printed)."""
    try:
        sys.stdout.write(REPORT_PREFIX + json.dumps(fields) + "\n")
        sys.stdout.flush()
    except OSError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())    # so that the exit-time flush has nowhere to fail
        os.close(devnull)


def child_main() -> int:
    """The live view's process: config, then chunks of logged events on stdin until it closes."""
    import pickle
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the session decides when the view ends
    with contextlib.suppress(OSError):             # first, so that rerun's own threads inherit it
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
    writer.begin(metadata, converter.static_rows())   # rerun buffers it until a sink is attached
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
