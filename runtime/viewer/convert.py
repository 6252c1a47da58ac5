"""Session events → rerun: the rows, the default blueprint and the writer, for live and replay.

The live view's process (`runtime/viewer/live.py`) and `nao-session replay` (`runtime/viewer/replay.py`)
use this module alone to put a session into rerun; nothing here starts a process or a thread.

One converter, `EventConverter`, turns session events into rerun rows; `RerunWriter` sends them
with `send_columns` on a dedicated `rr.RecordingStream` (application id "nao_session",
recording id = the session id, the session metadata as recording properties). Live sessions and
`nao-session replay` use the very same two classes, so a live recording and the replay of its
log hold the same rows. `Target`, `parse_target` and `attach_sinks` say where the rows go (an
.rrd file, a running viewer, a viewer spawned on 127.0.0.1).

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
  profile                  TextDocument (the assessed profile) and profile/RJA, profile/RNA, profile/IMIT scalars
  belief/<TASK>/profile    Scalars (mode adaptive, after each trial outcome): the posterior mean of the
                           child's profile; belief/<TASK>/profile/low|high its mean ∓ one standard
                           deviation; the summary and any re-plan also go to tasks/<TASK>/log
  events/<topic>           TextLog of any other topic (receiver tasks, training), as JSON
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import socket
import sys
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from runtime.core.errors import UserError
from runtime.core.events import (
    PHASE,
    PROFILE,
    ROBOT_COMMAND,
    ROBOT_EVENT,
    SCREEN_COMMAND,
    SCREEN_EVENT,
    SESSION,
    STORY,
    TASK_BELIEF,
    TASK_INSTANCE,
    TASK_PROGRESS,
    TASK_TRIAL,
    WIZARD,
    WIZARD_PROMPT,
    Event,
)
from runtime.core.facts import belief_text
from runtime.core.paths import is_file, is_folder

APPLICATION_ID = "nao_session"
SESSION_TIME = "session_time"
WALL_TIME = "wall_time"
DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"
SPAWN_PORT = 9876
SPAWN_BIND = "127.0.0.1"  # the spawned viewer's gRPC server (the viewer's own default is 0.0.0.0)
BATCH_EVENTS = 256  # events converted per batch of send_columns calls
PROBE_TIMEOUT_S = 1.0  # a viewer that does not accept a TCP connection within this is absent
SCREEN_FRAME_MAX = (320, 180)  # downscaled screen pictures (pixels)

OUTCOMES = ("success", "timeout", "aborted")
CLIP_CHANGES = {"clip_ended": "ended", "clip_stopped": "stopped", "clip_unmuted": "sound on"}  # screen events
CLIP_COMMANDS = {"stop": "stopped", "unmute": "sound on"}  # screen commands
PHASE_COLOURS = {
    "greeting": 0x90CAF9FF,
    "assessment": 0xFFB74DFF,
    "theme": 0xCE93D8FF,
    "main": 0x81C784FF,
    "farewell": 0xB0BEC5FF,
}
LINK_COLOURS = {"up": 0x66BB6AFF, "lost": 0xEF5350FF}
SERIES_STYLE = {
    "trial": (0x42A5F5FF, "circle", 5.0),
    "success": (0x2E7D32FF, "diamond", 9.0),
    "timeout": (0xC62828FF, "cross", 9.0),
    "aborted": (0x757575FF, "asterisk", 9.0),
    "belief": (0x6A1B9AFF, "circle", 6.0),
    "belief_band": (0xB39DDBFF, "plus", 4.0),
}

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
    return round((event.wall + shift) * 1e9)


# --- what the screens show --------------------------------------------------------------------------


class ScreenFrames:
    """Downscaled JPEG pictures of story media, read from the story folder and cached.

    A clip is shown by its part's still (the clip's first frame); a clip without a still (the
    theme) by its first frame decoded with PyAV when available.
    """

    def __init__(
        self, story_dir: Path | None, clip_stills: dict[str, str] | None = None, other_media: Iterable[str] = ()
    ) -> None:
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
    def from_metadata(cls, metadata: dict[str, str]) -> ScreenFrames:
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
                return _jpeg(frame.to_image())  # type: ignore[no-untyped-call]  # av 18's stub leaves to_image unannotated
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
            SESSION: self._session,
            PHASE: self._phase,
            STORY: self._story,
            TASK_TRIAL: self._trial,
            TASK_INSTANCE: self._instance,
            TASK_PROGRESS: self._progress,
            TASK_BELIEF: self._belief,
            PROFILE: self._profile,
            WIZARD: self._wizard,
            WIZARD_PROMPT: self._prompt,
            ROBOT_COMMAND: self._robot_command,
            ROBOT_EVENT: self._robot_event,
            SCREEN_COMMAND: self._screen_command,
            SCREEN_EVENT: self._screen_event,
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
        level = {
            "warning": "WARN",
            "error": "ERROR",
            "abort": "WARN",
            "link_lost": "WARN",
            "screen_lost": "WARN",
            "pause": "WARN",
        }.get(kind, "INFO")
        rows = [self._text(event, "session/events", f"{kind}: {detail}" if detail else kind, level)]
        if kind == "start":
            rows.append(self._at(event, "robot/link", STATE, "up"))
        elif kind in ("link_lost", "link_restored"):
            state = "lost" if kind == "link_lost" else "up"
            rows += [
                self._at(event, "robot/link", STATE, state),
                self._text(event, "robot/link", f"link {state} {detail}".strip(), level),
            ]
        return rows

    def _phase(self, event: Event) -> list[Row]:
        phase = str(event.data.get("phase", "?"))
        mode = event.data.get("mode")
        return [
            self._at(event, "session/phase", STATE, phase),
            self._text(event, "session/phase", f"{phase} ({mode})" if mode else phase),
        ]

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
        t_mark = float(
            d.get("success_at", d.get("t_end", event.t)) if outcome == "success" else d.get("t_end", event.t)
        )
        rows = self._task_rows_style(task)
        rows.append(self._at(event, f"tasks/{task}/trial", SCALAR, level, at=t_start))
        if outcome in OUTCOMES:
            rows.append(self._at(event, f"tasks/{task}/trial/{outcome}", SCALAR, level, at=t_mark))
        text = (
            f"{d.get('phase', '?')} #{d.get('index', '?')} trial {d.get('trial', '?')}: level {int(level)} "
            f"→ {outcome} ({d.get('mode', '?')}, {d.get('screen', '?')} screen)"
        )
        rows.append(self._text(event, f"tasks/{task}/log", text, "WARN" if outcome == "aborted" else "INFO", at=t_mark))
        return rows

    def _instance(self, event: Event) -> list[Row]:
        d = event.data
        task = str(d.get("task", "?"))
        result = (
            f"success at trial {d['success_trial']} (level {d.get('success_level')})"
            if d.get("success_trial")
            else "no success"
        )
        skipped = " — skipped" if d.get("skipped") else ""
        text = (
            f"{d.get('phase', '?')} #{d.get('index', '?')} done ({d.get('mode', '?')}, {d.get('screen', '?')} "
            f"screen, part {d.get('part', '?')}): executed {_levels(d.get('executed', []))} of plan "
            f"{_levels(d.get('plan', []))}, {result}{skipped}"
        )
        return [self._text(event, f"tasks/{task}/log", text)]

    def _progress(self, event: Event) -> list[Row]:
        d = event.data
        task = str(d.get("task", "?"))
        kind = d.get("kind")
        if kind == "instance_started":
            text = (
                f"{d.get('phase', '?')} #{d.get('index', '?')} starts: {d.get('mode', '?')}, "
                f"{d.get('screen', '?')} screen, plan {_levels(d.get('plan', []))}"
            )
            return [*self._task_rows_style(task), self._text(event, f"tasks/{task}/log", text)]
        if kind == "trial_started":
            text = f"{d.get('phase', '?')} #{d.get('index', '?')} trial {d.get('trial', '?')} (level {d.get('level', '?')}) starts"
            return [self._text(event, f"tasks/{task}/log", text, "DEBUG")]
        return []

    def _belief(self, event: Event) -> list[Row]:
        d = event.data
        task = str(d.get("task", "?"))
        base = f"belief/{task}/profile"
        rows: list[Row] = []
        if f"belief/{task}" not in self._styled:
            self._styled.add(f"belief/{task}")
            rows += [
                Row(base, SERIES, (f"{task} profile (posterior mean)", *SERIES_STYLE["belief"])),
                Row(f"{base}/low", SERIES, (f"{task} mean − sd", *SERIES_STYLE["belief_band"])),
                Row(f"{base}/high", SERIES, (f"{task} mean + sd", *SERIES_STYLE["belief_band"])),
            ]
        mean, sd = d.get("profile_mean"), d.get("profile_sd")
        if isinstance(mean, (int, float)) and isinstance(sd, (int, float)):
            rows += [
                self._at(event, base, SCALAR, float(mean)),
                self._at(event, f"{base}/low", SCALAR, float(mean) - float(sd)),
                self._at(event, f"{base}/high", SCALAR, float(mean) + float(sd)),
            ]
        rows.append(self._text(event, f"tasks/{task}/log", belief_text(d), "DEBUG"))
        return rows

    def _profile(self, event: Event) -> list[Row]:
        d = event.data
        samples = d.get("samples", {}) if isinstance(d.get("samples"), dict) else {}
        lines = ["## Assessed profile", "", "| feature | value | samples |", "|---|---|---|"]
        lines += [f"| {f} | {d.get(f, '?')} | {_levels(samples.get(f, []))} |" for f in ("RJA", "RNA")]
        counts = d.get("imitation")
        if isinstance(counts, dict):  # the imitation feature (§2.4.2), logged once its prompts were coded
            value = d.get("IMIT")
            lines.append(f"| IMIT | {value if value is not None else 'none'} | {_levels(samples.get('IMIT', []))} |")
            lines += ["", f"_imitation: {counts.get('coded', '?')} of {counts.get('given', '?')} prompts coded_"]
        if d.get("assessed") is False:
            lines += ["", "_not every assessment instance ran: the profile is incomplete_"]
        rows = [self._at(event, "profile", DOC, "\n".join(lines))]
        rows += [
            self._at(event, f"profile/{f}", SCALAR, float(d[f]))
            for f in ("RJA", "RNA", "IMIT")
            if isinstance(d.get(f), (int, float))
        ]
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
            return [
                self._text(
                    event,
                    "robot/link",
                    f"backend reports {kind} {d.get('address', '')}".strip(),
                    "WARN" if kind == "link_lost" else "INFO",
                )
            ]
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
        if kind == "media_loaded":  # a page's cache, not what the screen shows
            return []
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
            rrb.StateTimelineView(
                origin="/",
                contents=["session/phase", "robot/link", "screens/left", "screens/right"],
                name="phase · robot link · screens",
                time_view=rrb.TimeAxis(view_range=whole),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(
                    origin="tasks/JATT",
                    name="JATT trials (level; ◆ success, ✕ timeout)",
                    axis_y=levels,
                    axis_x=rrb.TimeAxis(view_range=whole),
                ),
                rrb.TimeSeriesView(
                    origin="tasks/NAME",
                    name="NAME trials (level; ◆ success, ✕ timeout)",
                    axis_y=levels,
                    axis_x=rrb.TimeAxis(view_range=whole),
                ),
                rrb.TimeSeriesView(
                    origin="belief",
                    name="belief about the child's profile (adaptive: mean ± sd)",
                    axis_y=rrb.ScalarAxis(range=(0.5, 4.5)),
                    axis_x=rrb.TimeAxis(view_range=whole),
                ),
                rrb.Spatial2DView(origin="screens/left", name="left screen"),
                rrb.Spatial2DView(origin="screens/right", name="right screen"),
                column_shares=[3, 3, 2, 2, 2],
            ),
            rrb.Horizontal(
                rrb.TextLogView(origin="robot", name="robot: speech, actions, link"),
                rrb.TextLogView(origin="wizard", name="wizard inputs and prompts"),
                rrb.TextLogView(origin="tasks", name="trials and task instances"),
                rrb.Vertical(
                    rrb.TextLogView(
                        origin="/", contents=["session/**", "story/**", "events/**"], name="session and story"
                    ),
                    rrb.TextDocumentView(origin="profile", name="assessed profile"),
                ),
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
            # the flag by name (its default), so that no metadata key can be taken for it
            self.stream.send_property("session", rr.AnyValues(drop_untyped_nones=True, **values))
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
        indexes = [
            rr.TimeColumn(SESSION_TIME, duration=np.array([r.t for r in rows], dtype=np.float64)),
            rr.TimeColumn(WALL_TIME, timestamp=np.array([r.wall_ns for r in rows], dtype="datetime64[ns]")),
        ]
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
        raise UserError(
            f"not a rerun viewer address: {address!r} (expected HOST:PORT or rerun+http://HOST:PORT/proxy)",
            where="--rerun",
        )
    try:
        port = parts.port or 9876
    except ValueError:
        raise UserError(f"bad port in {address!r}", where="--rerun") from None
    scheme = parts.scheme if parts.scheme.startswith("rerun") else f"rerun+{parts.scheme}"
    return f"{scheme}://{parts.hostname}:{port}{parts.path or '/proxy'}"


def checked_rrd_path(path: Path, *, where: str) -> Path:
    """Where an .rrd may be written: into an existing folder (none is created: a mistyped path must
    not become a new folder tree), and not over a folder."""
    parent = path.parent
    if is_file(parent):
        raise UserError(f"{parent} is a file, not a folder for {path.name}", where=where)
    if not is_folder(parent):
        raise UserError(f"no folder {parent} for {path.name} (create it first)", where=where)
    if is_folder(path):
        raise UserError(f"{path} is a folder: give the .rrd file to write", where=where)
    return path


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
                raise UserError(
                    "save=auto puts the .rrd next to the session log, but this session writes no log; give save=PATH",
                    where="--rerun",
                )
            return Target("save", path=log_path.with_suffix(".rrd"))
        return Target("save", path=checked_rrd_path(Path(arg), where="--rerun"))
    raise UserError(
        f"unknown rerun target {spec!r}: expected off, spawn, connect[=ADDR], save=PATH or save=auto", where="--rerun"
    )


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
    return {
        "port": port,
        "memory_limit": "75%",
        "server_memory_limit": "1GiB",
        "hide_welcome_screen": False,
        "detach_process": True,
        "executable_name": "rerun",
        "executable_path": None,
        "extra_args": ["--bind", SPAWN_BIND],
        "extra_env": [("RERUN_APP_ONLY", "true")],
    }


NO_DISPLAY = (
    "there is no display here (DISPLAY and WAYLAND_DISPLAY are not set), so the spawned viewer cannot open its "
    "window; write an .rrd file instead, or connect to a viewer on a machine with a screen"
)


def no_display() -> bool:
    """Whether a spawned viewer has no display to open its window on (Linux without X or Wayland)."""
    return sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def foreign_listener(port: int) -> str | None:
    """Why what listens on TCP `port` is not a rerun viewer of ours; None when nothing listens there or
    it is a `rerun` process of this user (one a previous `--rerun spawn` started, say). A stranger's
    server on that port would otherwise receive the session's events (`rr.spawn` reuses whatever
    listens)."""
    import psutil

    for conn in psutil.net_connections("tcp"):
        if conn.status != psutil.CONN_LISTEN or tuple(conn.laddr)[1:2] != (port,):  # laddr: (ip, port) or ()
            continue
        if conn.pid is None:
            return "a process of another user listens there"
        try:
            process = psutil.Process(conn.pid)
            name, uid = process.name(), process.uids().real
        except psutil.Error:
            return f"process {conn.pid} listens there and cannot be checked"
        if uid != os.getuid():
            return f"{name} (pid {conn.pid}) of another user listens there"
        if not name.startswith("rerun"):
            return f"{name} (pid {conn.pid}) listens there, not a rerun viewer (stop it, or use --rerun connect=ADDR)"
    return None


def spawn_viewer(port: int = SPAWN_PORT) -> int | None:
    """Start the `rerun` viewer listening on 127.0.0.1:`port` only; its pid (None: one was already there).

    Like `rr.spawn(connect=False)`: no new viewer when something already listens on the port, and it
    returns once the viewer accepts connections. Raises RuntimeError when it cannot be started.
    """
    import rerun_bindings

    _ensure_viewer_on_path()
    try:
        pid: int | None = rerun_bindings.spawn(**viewer_spawn_options(port))
    except TypeError as exc:  # a rerun whose binding takes no viewer arguments: never open 0.0.0.0
        raise RuntimeError(
            f"this rerun cannot bind its viewer to {SPAWN_BIND} ({exc}); start "
            f"`rerun --bind {SPAWN_BIND}` yourself and use --rerun connect"
        ) from None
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
                target.path.open("wb").close()  # rerun would only fail later, in set_sinks
            except OSError as exc:
                problems.append(f"cannot write {target.path} ({exc.strerror or exc})")
                continue
            sinks.append(rr.FileSink(str(target.path)))
            continue
        if target.kind == "spawn":
            foreign = foreign_listener(SPAWN_PORT)
            if foreign is not None:  # the session's events must not go to whatever took the port first
                problems.append(f"not streaming to port {SPAWN_PORT}: {foreign}")
                continue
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
