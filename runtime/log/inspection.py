"""Logs read back for people: a session's phases, instances and trials as `nao-session inspect` shows
them (table, JSON, CSV), and the tolerant reading of one log (`load`) or several (`read_logs`, for
`fit` and `report`) that says on stderr what was damaged or left out. The commands are in
`runtime.cli.log_commands` and `runtime.cli.report_commands`.
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from runtime.core.errors import UserError
from runtime.core.events import RECEIVER, TRAINING
from runtime.core.facts import TRIAL_COLUMNS, SessionFacts, belief_text
from runtime.log.reader import LogContents, read_log


def receiver_note(path: Path) -> str:
    return (
        "a receiver-training session: the robot played the child, so there are no provider task instances "
        f"or trials here; `nao-session report {path}` shows the trainee's codings and confusion matrices"
    )


def load(path: Path) -> tuple[LogContents, SessionFacts]:
    contents = read_with_warnings(path, hint="give one log file (e.g. DIR/NAME.mcap)")
    return contents, SessionFacts.from_events(contents.events)


def read_with_warnings(path: Path, *, hint: str) -> LogContents:
    """Read one log tolerantly; say on stderr when it is damaged or has bad messages (the valid
    rest is used). A folder is refused with `hint`."""
    if path.is_dir():
        raise UserError(f"is a directory; {hint}", file=path)
    contents = read_log(path)
    if contents.damaged:
        print(
            f"nao-session: warning: {path} is damaged: {contents.damage.strip('; ')}; "
            f"read {len(contents.events)} intact events anyway (`nao-session recover` rewrites it)",
            file=sys.stderr,
        )
    print_warnings(contents)
    return contents


def read_logs(paths: Sequence[Path]) -> list[LogContents]:
    """Read each log (tolerantly); say on stderr when one is damaged or has bad messages, use the
    valid rest. Each session counts once: copies of one session (the same file given twice, a log
    and its `recover`ed copy) are told apart by their `session_id`; the complete copy with the
    most events is kept, and the others are named on stderr as skipped."""
    logs = [read_with_warnings(path, hint="give the log files (e.g. DIR/*.mcap)") for path in paths]
    return _one_copy_per_session(logs)


def _one_copy_per_session(logs: list[LogContents]) -> list[LogContents]:
    copies: dict[str, list[LogContents]] = {}
    for contents in logs:
        session_id = contents.metadata.get("session", {}).get("session_id")
        copies.setdefault(session_id or f"file:{contents.path}", []).append(contents)
    kept: list[LogContents] = []
    for session_id, group in copies.items():
        best = min(group, key=lambda c: (c.damaged, -len(c.events)))  # first given among equals
        kept.append(best)
        for other in group:
            if other is not best:
                print(
                    f"nao-session: warning: {other.path} is another copy of session {session_id} "
                    f"(counted once, from {best.path}); skipped",
                    file=sys.stderr,
                )
    order = {id(contents): i for i, contents in enumerate(logs)}
    return sorted(kept, key=lambda contents: order[id(contents)])


def print_warnings(contents: LogContents) -> None:
    """One stderr line per kind of bad message (runtime.log.reader.LogContents.warning_lines)."""
    for line in contents.warning_lines():
        print(f"nao-session: warning: {line}", file=sys.stderr)


def is_receiver_session(contents: LogContents, facts: SessionFacts) -> bool:
    """A receiver-training log: receiver or training events and no provider task instances."""
    return not facts.instances and any(e.topic in (RECEIVER, TRAINING) for e in contents.events)


def as_json(contents: LogContents, facts: SessionFacts) -> dict[str, Any]:
    kind = "receiver" if is_receiver_session(contents, facts) else "storytelling"
    return {
        "session": contents.session,
        "kind": kind,
        "damaged": contents.damaged,
        "outcome": facts.outcome,
        "phases": [{"phase": p, "t": t} for p, t in facts.phases],
        "counterbalancing": facts.counterbalancing,
        "profile": facts.profile,
        "instances": facts.instances,
        "trials": facts.trials,
        "beliefs": facts.beliefs,
        "problems": [p.as_json() for p in contents.problems],
    }


def write_csv(path: Path, contents: LogContents, facts: SessionFacts) -> int:
    rows = facts.trial_rows(contents.session)
    try:
        with path.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(TRIAL_COLUMNS), extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
    except OSError as exc:
        raise UserError(f"cannot write: {exc.strerror}", file=path) from None
    return len(rows)


def table(contents: LogContents, facts: SessionFacts) -> list[str]:
    session = contents.session
    lines = [
        f"session {session.get('session_id', '?')}  participant {session.get('participant', '?')}  "
        f"seed {session.get('seed', '?')}  clock {session.get('clock', '?')}  "
        f"robot {session.get('robot_backend', '?')}",
        *facts.summary_lines(),
        "",
    ]
    if is_receiver_session(contents, facts):
        return [*lines, f"{receiver_note(contents.path)}."]
    lines.append(f"{'phase':<11}{'task':<6}{'#':>3}  {'mode':<8}{'screen':<7}{'plan':<14}{'executed':<14}success")
    for inst in facts.instances:
        success = f"trial {inst['success_trial']} (level {inst['success_level']})" if inst["success_trial"] else "—"
        if inst.get("skipped"):
            success += " (skipped)"
        lines.append(
            f"{inst['phase']:<11}{inst['task']:<6}{inst['index']:>3}  {inst['mode']:<8}{inst['screen']:<7}"
            f"{_levels(inst['plan']):<14}{_levels(inst['executed']):<14}{success}"
        )
    if facts.beliefs:
        lines += ["", "belief about the child after each trial outcome (mode adaptive in this session):"]
        lines += [f"  {b.get('task', '?'):<5} {belief_text(b)}" for b in facts.beliefs]
    return lines


def _levels(levels: list[int]) -> str:
    return "⟨" + ",".join(str(x) for x in levels) + "⟩"
