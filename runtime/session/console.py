"""What the wizard and the operator see: a status model and a plain line-by-line view.

`SessionStatus` is a bus subscriber that keeps what the wizard console shows: phase, task,
mode, the planned sequence with the current trial, the timeout's deadline, the robot link and
the screens, the last messages. `LineConsole` prints one line per notable event (for a
simulated wizard, or when no terminal is attached).
"""

from __future__ import annotations

import sys
from collections import deque
from collections.abc import Callable
from typing import Any, TextIO

from runtime.core.events import (
    PHASE,
    PROFILE,
    ROBOT_COMMAND,
    SCREEN_EVENT,
    SESSION,
    TASK_INSTANCE,
    TASK_PROGRESS,
    WIZARD,
    WIZARD_PROMPT,
    Event,
)


class SessionStatus:
    def __init__(self, clock_now: Callable[[], float]) -> None:
        self._now = clock_now
        self.phase = "—"
        self.task: dict[str, Any] | None = None
        self.plan: list[int] = []
        self.trial = 0
        self.deadline: float | None = None
        self.link = "up"
        self.paused: str | None = None
        self.prompt: str | None = None
        self.profile: dict[str, Any] | None = None
        self.screens: dict[str, str] = {"left": "connected", "right": "connected"}
        self.messages: deque[str] = deque(maxlen=6)
        self.last_said = ""

    def on_event(self, event: Event) -> None:
        data = event.data
        if event.topic == PHASE:
            self.phase = data["phase"]
            self.task = None
        elif event.topic == TASK_PROGRESS:
            self._progress(data)
        elif event.topic == TASK_INSTANCE:
            self.task, self.deadline, self.trial = None, None, 0
            result = (
                f"L{data['success_level']} at trial {data['success_trial']}" if data["success_trial"] else "no success"
            )
            self.messages.append(f"{data['task']} {data['phase']} #{data['index']} ({data['mode']}): {result}")
        elif event.topic == SESSION:
            self._session(data)
        elif event.topic == WIZARD:
            mark = "" if data["accepted"] else f" — ignored: {data.get('reason', '')}"
            hint = f" ({data['reason']})" if data["accepted"] and data.get("reason") else ""
            self.messages.append(f"wizard: {data['action']}{hint}{mark}")
            if data["accepted"]:
                self.prompt = None
        elif event.topic == WIZARD_PROMPT:
            self.prompt = _prompt_text(data)
        elif event.topic == PROFILE:
            self.profile = data
        elif event.topic == ROBOT_COMMAND and data["op"] == "say":
            self.last_said = data["args"].get("text", "")
        elif event.topic == SCREEN_EVENT and data["kind"] in ("disconnected", "connected"):
            self.screens[data["screen"]] = data["kind"]

    def _progress(self, data: dict[str, Any]) -> None:
        kind = data["kind"]
        if kind == "instance_started":
            self.task = data
            self.plan = list(data.get("plan", []))
        elif kind == "trial_started":
            self.trial = data["trial"]
            self.deadline = None
        elif kind == "action_done":
            self.deadline = data.get("deadline")
        elif kind == "trial_ended":
            self.deadline = None

    def _session(self, data: dict[str, Any]) -> None:
        kind = data["kind"]
        if kind == "pause":
            self.paused = data.get("reason", "")
        elif kind == "resume":
            self.paused = None
        elif kind == "link_lost":
            self.link = "LOST"
        elif kind == "link_restored":
            self.link = "up"
        if kind in ("pause", "link_lost", "link_restored", "warning", "screen_lost", "screen_restored"):
            self.messages.append(f"{kind}: {data.get('reason', '')}".rstrip(": "))

    def plan_text(self) -> str:
        if not self.plan:
            return "—"
        return " ".join(f"[{lvl}]" if i + 1 == self.trial else str(lvl) for i, lvl in enumerate(self.plan))

    def remaining_s(self) -> float | None:
        """Seconds left before the running trial's timeout, None when no timeout is counting down."""
        return None if self.deadline is None else max(0.0, self.deadline - self._now())

    def countdown(self) -> str:
        if self.deadline is None:
            return "acting…" if self.task and self.trial else "—"
        return f"{max(0.0, self.deadline - self._now()):.1f} s"

    def lines(self) -> list[str]:
        task = self.task
        task_text = f"{task['task']} #{task['index']}  mode {task['mode']}  screen {task['screen']}" if task else "—"
        out = [
            f"phase: {self.phase}    robot link: {self.link}    screens: "
            f"L {self.screens['left']}, R {self.screens['right']}",
            f"task: {task_text}",
            f"plan: {self.plan_text() if task else '—'}    trial: {self.trial or '—'}    timeout: {self.countdown()}",
        ]
        if self.profile:
            imit = f"  IMIT {self.profile.get('IMIT')}" if "imitation" in self.profile else ""
            out.append(f"profile: RJA {self.profile.get('RJA')}  RNA {self.profile.get('RNA')}{imit}")
        if self.paused is not None:
            where = " at the start of the interrupted trial" if task and self.trial else ""  # receiver tasks have none
            out.append(f"PAUSED ({self.paused}) — press r to resume{where}")
        if self.prompt:
            out.append(f"waiting for you: {self.prompt}")
        out.append(f"robot says: {self.last_said}")
        out.extend(self.messages)
        return out


def _prompt_text(data: dict[str, Any]) -> str:
    kind: str = data["kind"]  # a string by the /wizard/prompt schema
    if data.get("text"):  # prompts that carry their own wording (receiver codings, feedback)
        return str(data["text"])
    if kind == "ask_name":
        return f"did the child answer its name? c = child, o = parent (ask {data.get('asks')})"
    if kind == "imitation":
        return f"code the imitation ({data.get('imitation')}): 1 satisfactory, 2 below average, 3 poor"
    if kind == "precondition":
        return f"before {data.get('task')}: is the child looking at the {data.get('looks_at')}? Enter = yes"
    return kind


class LineConsole:
    """Prints notable events as plain lines (simulated wizard, logs, non-interactive runs)."""

    TOPICS = (PHASE, TASK_INSTANCE, SESSION, PROFILE)

    def __init__(self, stream: TextIO = sys.stdout) -> None:
        self._stream = stream

    def on_event(self, event: Event) -> None:
        if event.topic not in self.TOPICS:
            return
        d = event.data
        if event.topic == PHASE:
            text = f"phase {d['phase']}"
        elif event.topic == TASK_INSTANCE:
            result = (
                f"success at trial {d['success_trial']} (level {d['success_level']})"
                if d["success_trial"]
                else "no success"
            )
            text = f"{d['task']} {d['phase']} #{d['index']} {d['mode']} {d['screen']} plan {d['plan']}: {result}"
        elif event.topic == PROFILE:
            text = f"profile RJA={d['RJA']} RNA={d['RNA']}" + (f" IMIT={d.get('IMIT')}" if "imitation" in d else "")
        else:
            text = f"session {d['kind']}" + (f": {d['reason']}" if d.get("reason") else "")
        print(f"[{event.t:8.2f}] {text}", file=self._stream, flush=True)
