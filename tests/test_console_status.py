"""The wizard console's status lines, fed real events (the console's model, no terminal)."""
from __future__ import annotations

from runtime.session.console import SessionStatus
from runtime.core.events import SESSION, TASK_PROGRESS, Event


def status_after(*events: tuple[str, dict]) -> list[str]:
    status = SessionStatus(lambda: 0.0)
    for seq, (topic, data) in enumerate(events, start=1):
        status.on_event(Event(topic, float(seq), data, seq))
    return status.lines()


def test_a_pause_during_a_trial_says_the_trial_is_run_again() -> None:
    lines = status_after((TASK_PROGRESS, {"kind": "instance_started", "task": "JATT", "index": 1, "mode": "therapy",
                                          "screen": "left", "plan": [1, 2, 3, 4]}),
                         (TASK_PROGRESS, {"kind": "trial_started", "trial": 2}),
                         (SESSION, {"kind": "pause", "reason": "robot link lost"}))
    assert "PAUSED (robot link lost) — press r to resume at the start of the interrupted trial" in lines


def test_a_pause_without_a_trial_does_not_promise_one() -> None:
    """The reversed tasks have no trials: the console must not speak of one."""
    lines = status_after((SESSION, {"kind": "pause", "reason": "robot link problem"}))
    assert "PAUSED (robot link problem) — press r to resume" in lines
    assert not any("interrupted trial" in line for line in lines)
