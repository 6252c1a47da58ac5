"""What a session's events say: phases, task instances, trials, profile, summary.

Works on events from a live bus or read back from an MCAP log, so `run`'s summary, `inspect`
and `report` all read the same contract.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from typing import Any

from runtime.core.events import NO_SUCCESS, PHASE, PROFILE, SESSION, TASK_BELIEF, TASK_INSTANCE, TASK_TRIAL, Event

TRIAL_COLUMNS = (
    "session_id",
    "participant",
    "phase",
    "task",
    "index",
    "mode",
    "screen",
    "trial",
    "level",
    "outcome",
    "t_start",
    "t_end",
    "profile_RJA",
    "profile_RNA",
)


class SessionFacts:
    """Collects the facts of a session; usable as a bus subscriber or fed from a log."""

    # What `on_event` keeps (subscribe with these): the robot's and screens' many events are not
    # facts. A session's last event is its /session end, so `end_t` is the same either way.
    TOPICS = frozenset({PHASE, TASK_INSTANCE, TASK_TRIAL, TASK_BELIEF, PROFILE, SESSION})

    def __init__(self) -> None:
        self.phases: list[tuple[str, float]] = []
        self.instances: list[dict[str, Any]] = []
        self.trials: list[dict[str, Any]] = []
        self.beliefs: list[dict[str, Any]] = []  # mode adaptive: the belief after each trial outcome
        self.profile: dict[str, Any] | None = None
        self.session_events: list[dict[str, Any]] = []
        self.end_t = 0.0

    def on_event(self, event: Event) -> None:
        topic = event.topic
        if topic == PHASE:
            self.phases.append((event.data["phase"], event.t))
        elif topic == TASK_INSTANCE:
            self.instances.append(event.data)
        elif topic == TASK_TRIAL:
            self.trials.append(event.data)
        elif topic == TASK_BELIEF:
            self.beliefs.append(event.data)
        elif topic == PROFILE:
            self.profile = event.data
        elif topic == SESSION:
            self.session_events.append({"t": event.t, **event.data})
        if event.t > self.end_t:  # (not max(): this runs for every event of a session)
            self.end_t = event.t

    @classmethod
    def from_events(cls, events: Iterable[Event]) -> SessionFacts:
        facts = cls()
        for event in events:
            facts.on_event(event)
        return facts

    @property
    def outcome(self) -> str:
        for item in reversed(self.session_events):
            if item.get("kind") == "end":
                return str(item.get("outcome", "finished"))
        return "unfinished"

    @property
    def counterbalancing(self) -> dict[str, Any] | None:
        """The start record's (first screen, first mode) of a storytelling session (§2.3.3)."""
        for item in self.session_events:
            if item.get("kind") == "start" and isinstance(item.get("counterbalancing"), dict):
                return dict(item["counterbalancing"])
        return None

    def counterbalancing_line(self) -> str | None:
        cb = self.counterbalancing
        if cb is None:
            return None
        fixed = cb.get("fixed") or []
        note = f" ({', '.join(str(f).replace('_', ' ') for f in fixed)} fixed by the scenario)" if fixed else ""
        return (
            f"counterbalancing: first screen {cb.get('first_screen', '?')} (assessment), "
            f"first mode {cb.get('first_mode', '?')} (main phase){note}"
        )

    def imitation_line(self) -> str | None:
        """'imitation: IMIT=2 (samples [1, 2, 3], 3 of 4 prompts coded)' once the log has it."""
        return imitation_text(self.profile)

    def successes_per_mode(self) -> dict[str, dict[str, tuple[int, int]]]:
        """mode → task → (instances with a success, instances)."""
        table: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
        for inst in self.instances:
            if inst.get("skipped"):
                continue
            cell = table[inst["mode"]][inst["task"]]
            cell[1] += 1
            cell[0] += inst.get("success_trial") is not None
        return {m: {t: (c[0], c[1]) for t, c in tasks.items()} for m, tasks in table.items()}

    def trial_rows(self, session: dict[str, str]) -> list[dict[str, Any]]:
        profile = self.profile or {}
        return [
            {
                "session_id": session.get("session_id", ""),
                "participant": session.get("participant", ""),
                **{k: trial.get(k) for k in TRIAL_COLUMNS if k in trial},
                "profile_RJA": profile.get("RJA"),
                "profile_RNA": profile.get("RNA"),
            }
            for trial in self.trials
        ]

    def final_beliefs(self) -> dict[str, dict[str, Any]]:
        """Task → the last belief about the child (mode adaptive; empty without it)."""
        return {b["task"]: b for b in self.beliefs if "task" in b}

    def belief_lines(self) -> list[str]:
        """Where the belief about the child started the main phase and where it ended."""
        lines = []
        for task, last in self.final_beliefs().items():
            before_main = [b for b in self.beliefs if b.get("task") == task and b.get("phase") == "assessment"]
            start = f"from {_profile_text(before_main[-1])} after the assessment " if before_main else ""
            lines.append(
                f"belief about the child in {task}: profile {start}to {_profile_text(last)} "
                f"after {last.get('observations', '?')} outcomes (p = {' '.join(_two(p) for p in last.get('p', []))})"
            )
        return lines

    def summary_lines(self) -> list[str]:
        lines = [f"phases: {' → '.join(p for p, _ in self.phases)}  ({self.end_t:.1f} s on the session clock)"]
        if not self.instances and self.profile is None:  # not a provider session (e.g. receiver training)
            return [*lines, f"outcome: {self.outcome}"]
        counterbalancing = self.counterbalancing_line()
        if counterbalancing:
            lines.append(counterbalancing)
        per_phase: dict[str, int] = defaultdict(int)
        for inst in self.instances:
            per_phase[inst["phase"]] += 1
        lines.append("task instances: " + ", ".join(f"{phase} {n}" for phase, n in per_phase.items()))
        for mode, tasks in sorted(self.successes_per_mode().items()):
            cells = ", ".join(f"{task} {ok}/{n}" for task, (ok, n) in sorted(tasks.items()))
            lines.append(f"successes in {mode}: {cells}")
        if self.profile:
            samples = self.profile.get("samples", {})
            lines.append(
                f"assessed profile: RJA={self.profile.get('RJA')} (samples {samples.get('RJA')}), "
                f"RNA={self.profile.get('RNA')} (samples {samples.get('RNA')})"
            )
            if NO_SUCCESS in (*samples.get("RJA", ()), *samples.get("RNA", ())):
                lines.append(f"  (a sample of {NO_SUCCESS}: no success at any level of that assessment instance)")
            imitation = self.imitation_line()
            if imitation:
                lines.append(imitation)
        else:
            lines.append("assessed profile: none (assessment not completed)")
        lines += self.belief_lines()
        lines.append(f"outcome: {self.outcome}")
        return lines


def imitation_text(profile: dict[str, Any] | None) -> str | None:
    """The imitation feature of a /profile record (§2.4.2), or None before it was logged."""
    if not profile or "imitation" not in profile:
        return None
    counts = profile["imitation"] if isinstance(profile["imitation"], dict) else {}
    samples = profile.get("samples", {}).get("IMIT", []) if isinstance(profile.get("samples"), dict) else []
    value = profile.get("IMIT")
    given, prompts = counts.get("given"), counts.get("prompts")
    reached = "" if given == prompts else f"; {given} of {prompts} prompts given"
    return (
        f"imitation: IMIT={value if value is not None else 'none'} (samples {samples}, "
        f"{counts.get('coded', len(samples))} of {given} prompts coded{reached})"
    )


def _two(value: Any) -> str:
    return f"{value:.2f}" if isinstance(value, (int, float)) else "?"


def _profile_text(belief: dict[str, Any]) -> str:
    return f"{_two(belief.get('profile_mean'))} ± {_two(belief.get('profile_sd'))}"


def belief_text(d: dict[str, Any]) -> str:
    """One line of a `/task/belief` record (the rerun log, `inspect`)."""
    raw = d.get("p")
    probs: list[Any] = raw if isinstance(raw, list) else []
    text = (
        f"{d.get('phase', '?')} #{d.get('index', '?')} trial {d.get('trial', '?')} (level {d.get('level', '?')}, "
        f"{d.get('outcome', '?')}): profile {_profile_text(d)}, action weight "
        f"{_two(d.get('action_weight_mean'))} ± {_two(d.get('action_weight_sd'))}, "
        f"p = {' '.join(_two(p) for p in probs)} after {d.get('observations', '?')} outcomes"
    )
    plan = d.get("plan")
    if isinstance(plan, list) and plan:
        text += " ; re-planned ⟨" + ",".join(str(level) for level in plan) + "⟩"
    return text
