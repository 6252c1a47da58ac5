"""What the wizard's inputs are, whatever the scenario kind and whatever the input device.

A `Key` binds a key of the console to a wizard action; each runner has its `keymap` (the
storytelling study's and the receiver tasks' differ). Every input, accepted or not, is logged on
`/wizard` as `input_record` makes it. `SimulatedOperator` is the persistent wizard of simulated
runs of either kind.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from runtime.core.events import SESSION, TASK_PROGRESS, Event


class Press(Protocol):
    """Hands one wizard input to the runner (`Runner.wizard_input`); True if it was accepted."""

    def __call__(
        self, action: str, *, source: str = "keyboard", key: str | None = None, value: int | None = None
    ) -> bool: ...


@dataclass(frozen=True)
class Key:
    key: str  # prompt_toolkit key name
    label: str  # as printed on the console
    action: str  # wizard action
    help: str
    value: int | None = None
    title: str = ""  # the button's accessible name on the web panel; default from the action

    @property
    def name(self) -> str:
        """What a screen reader and the web panel call this input ("Confirm abort", "Imitation 2")."""
        base = self.title or self.action.replace("_", " ").capitalize()
        return base if self.value is None else f"{base} {self.value}"


def input_record(
    action: str,
    accepted: bool,
    *,
    source: str,
    key: str | None = None,
    value: int | None = None,
    reason: str = "",
    **context: Any,
) -> dict[str, Any]:
    """The `/wizard` message for one input: what was pressed, by whom, and whether it counted."""
    data: dict[str, Any] = {"action": action, "accepted": accepted, "source": source}
    for name, item in (("key", key), ("value", value), ("reason", reason or None)):
        if item is not None:
            data[name] = item
    data.update(context)
    return data


class SimulatedOperator:
    """What a persistent wizard does after a fault pause (robot link lost, robot stuck): once the
    link is up again, press resume; after `MAX_FAULT_RESUMES` faults in a row without a finished
    trial in between, give up and abort (with the confirmation), as a person would."""

    RETRY_S = 1.0
    MAX_FAULT_RESUMES = 5

    def __init__(self, press: Press) -> None:
        self._press = press
        self._retry: asyncio.TimerHandle | None = None
        self._faults_in_a_row = 0

    def on_event(self, event: Event) -> None:
        if event.topic == SESSION:
            kind, reason = event.data.get("kind"), event.data.get("reason", "")
            if kind == "pause" and reason != "wizard":
                self._faults_in_a_row += 1
                self._schedule()
            elif kind in ("resume", "end") and self._retry is not None:
                self._retry.cancel()
                self._retry = None
        elif (
            event.topic == TASK_PROGRESS
            and event.data.get("kind") == "trial_ended"
            and event.data.get("outcome") != "aborted"
        ):
            self._faults_in_a_row = 0

    def _schedule(self) -> None:
        if self._retry is not None:
            self._retry.cancel()
        self._retry = asyncio.get_running_loop().call_later(self.RETRY_S, self._try_resume)

    def _try_resume(self) -> None:
        self._retry = None
        if self._faults_in_a_row > self.MAX_FAULT_RESUMES:
            self._press("abort", source="simulated")
            self._press("confirm_abort", source="simulated")
        elif not self._press("resume", source="simulated"):  # refused while the link is down
            self._schedule()


ABORT_ACTIONS = ("abort", "confirm_abort", "cancel_abort")
PAUSE_ACTIONS = ("pause", "resume")
LINK_DOWN = "the robot link is down: wait for it to come back"


class AbortConfirmation:
    """The two-step abort of every scenario kind: `abort` asks for a confirmation (`prompt` says
    how), `confirm_abort` then ends the session (`on_confirmed`), `cancel_abort` forgets the request."""

    def __init__(self, prompt: str, on_confirmed: Callable[[], None]) -> None:
        self.prompt = prompt
        self.pending = False
        self._on_confirmed = on_confirmed

    def handle(self, action: str) -> tuple[bool, str]:
        """One of ABORT_ACTIONS → (accepted, reason), as logged on `/wizard`."""
        if action == "abort":
            self.pending = True
            return True, self.prompt
        if action == "cancel_abort":
            self.pending = False
            return True, ""
        if not self.pending:
            return False, "no abort to confirm"
        self._on_confirmed()
        return True, ""


def pause_or_resume(
    action: str, *, paused: bool, link_up: bool, pause: Callable[[], None], resume: Callable[[], None]
) -> tuple[bool, str]:
    """The wizard's pause and resume, whatever the kind: refused when already in that state, and a
    resume refused while the robot link is down (the robot must be there, and stopped, first)."""
    if action == "pause":
        if paused:
            return False, "already paused"
        pause()
        return True, ""
    if not paused:
        return False, "not paused"
    if not link_up:
        return False, LINK_DOWN
    resume()
    return True, ""


def common_input(
    action: str,
    *,
    known: tuple[str, ...],
    abort: AbortConfirmation,
    paused: bool,
    link_up: bool,
    pause: Callable[[], None],
    resume: Callable[[], None],
) -> tuple[bool, str] | None:
    """The inputs every kind handles alike: unknown ones refused, a mark accepted, the abort and the
    pause/resume; (accepted, reason), or None for an input of the kind's own."""
    if action not in known:
        return False, "unknown action"
    if action == "mark":
        return True, ""
    if action in ABORT_ACTIONS:
        return abort.handle(action)
    if action in PAUSE_ACTIONS:
        return pause_or_resume(action, paused=paused, link_up=link_up, pause=pause, resume=resume)
    return None
