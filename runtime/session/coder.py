"""The independent coder's taps (`--coder web`): to which trial, or imitation prompt, each one counts.

In the study an autism expert in the room coded every response on their own, and Cohen's κ between
the expert and the wizard (§2.4.1) is how the wizard's coding was shown to be trustworthy. The
coder's taps never drive the robot: `CoderLog` follows the session's events, attributes each tap
and publishes it on `/coder` (schema in runtime/core/events.py).

The rule (docs/web-panels.md): a tap counts for the trial running at that moment; a tap within
the grace window (the scenario's `[timing] coder_grace_s`, 1.5 s by default) after a trial ended
counts for that trial, because the wizard's success ends a trial at once and the coder's tap often
comes just after. The same for imitation codes and the imitation prompt. A tap with nothing to
count for is logged too (`attributed: none`), so a coder's stray taps stay visible.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from runtime.core.bus import EventBus
from runtime.core.events import CODER, STORY, TASK_PROGRESS, WIZARD_PROMPT, Event

CoderAction = Literal["success", "imitation"]


@dataclass
class _Window:
    """A trial or an imitation prompt: what a tap in it is attributed to, and when it ended."""

    fields: dict[str, Any]
    ended_at: float | None = None


class CoderLog:
    """A bus subscriber that knows what is being coded now; `tap()` logs one tap on `/coder`."""

    def __init__(self, bus: EventBus, grace_s: float, now: Callable[[], float] | None = None) -> None:
        self._bus = bus
        self._now = now or bus.clock.now
        self.grace_s = grace_s
        self.trial: _Window | None = None
        self.imitation: _Window | None = None

    @property
    def imitation_open(self) -> bool:
        """Can an imitation code be given now: a prompt is waiting for its code, or ended within the
        grace window (the coder's page shows Imitation 1/2/3 meanwhile)?"""
        window = self.imitation
        return window is not None and (window.ended_at is None or self._now() - window.ended_at <= self.grace_s)

    def on_event(self, event: Event) -> None:
        data = event.data
        if event.topic == TASK_PROGRESS:
            if data["kind"] == "trial_started":
                keys = {k: data[k] for k in ("task", "phase", "index")}
                self.trial = _Window({**keys, "trial": data["trial"]})
            elif data["kind"] in ("trial_ended", "paused") and self.trial is not None and self.trial.ended_at is None:
                self.trial.ended_at = event.t
        elif event.topic == WIZARD_PROMPT and data["kind"] == "imitation":
            self.imitation = _Window({"imitation": str(data.get("imitation", ""))})
        elif event.topic == STORY and data["kind"] == "imitation" and self.imitation is not None:
            if "coding" in data:  # the prompt's end: coded by the wizard or timed out
                self.imitation.ended_at = event.t
            self.imitation.fields.setdefault("part", data["part"])

    def tap(self, action: CoderAction, value: int | None = None, *, page: str = "") -> dict[str, Any]:
        """Log one tap, attributed by the rule above; returns the `/coder` message."""
        window = self.trial if action == "success" else self.imitation
        now = self._now()
        record: dict[str, Any] = {"action": action}
        if value is not None:
            record["value"] = value
        if window is not None and window.ended_at is None:
            record.update(attributed="running", **window.fields)
        elif window is not None and window.ended_at is not None and now - window.ended_at <= self.grace_s:
            record.update(attributed="grace", late_s=round(now - window.ended_at, 3), **window.fields)
        else:
            record["attributed"] = "none"
        if page:
            record["page"] = page
        self._bus.publish(CODER, record)
        return record
