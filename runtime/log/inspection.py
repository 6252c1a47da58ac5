"""`nao-session inspect LOG.mcap [--json | --csv FILE]`: a session's phases, instances and trials."""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

from runtime.core.facts import TRIAL_COLUMNS, SessionFacts
from runtime.core.errors import UserError
from runtime.core.events import RECEIVER, TRAINING
from runtime.log.recorder import LogContents, printable, read_log


def receiver_note(path: Path) -> str:
    return ("a receiver-training session: the robot played the child, so there are no provider task instances "
            f"or trials here; `nao-session report {path}` shows the trainee's codings and confusion matrices")


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("inspect", help="show a session log's phases, task instances and trials")
    p.add_argument("log", type=Path)
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print everything as one JSON object")
    out.add_argument("--csv", type=Path, metavar="FILE", help="write one row per trial (SPSS/Excel/pandas)")
    p.set_defaults(handler=_inspect_command)


def load(path: Path) -> tuple[LogContents, SessionFacts]:
    if path.is_dir():
        raise UserError("is a directory; give one log file (e.g. DIR/NAME.mcap)", file=path)
    contents = read_log(path)
    if contents.damaged:
        print(f"nao-session: warning: {path} is damaged: {contents.damage.strip('; ')}; "
              f"read {len(contents.events)} intact events anyway (`nao-session recover` rewrites it)",
              file=sys.stderr)
    print_warnings(contents)
    return contents, SessionFacts.from_events(contents.events)


def print_warnings(contents: LogContents) -> None:
    """One stderr line per kind of bad message (runtime.log.recorder.LogContents.warning_lines)."""
    for line in contents.warning_lines():
        print(f"nao-session: warning: {line}", file=sys.stderr)


def is_receiver_session(contents: LogContents, facts: SessionFacts) -> bool:
    """A receiver-training log: receiver or training events and no provider task instances."""
    return not facts.instances and any(e.topic in (RECEIVER, TRAINING) for e in contents.events)


def as_json(contents: LogContents, facts: SessionFacts) -> dict[str, Any]:
    kind = "receiver" if is_receiver_session(contents, facts) else "storytelling"
    return {"session": contents.session, "kind": kind, "damaged": contents.damaged, "outcome": facts.outcome,
            "phases": [{"phase": p, "t": t} for p, t in facts.phases], "profile": facts.profile,
            "instances": facts.instances, "trials": facts.trials,
            "problems": [p.as_json() for p in contents.problems]}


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
    lines = [f"session {session.get('session_id', '?')}  participant {session.get('participant', '?')}  "
             f"seed {session.get('seed', '?')}  clock {session.get('clock', '?')}  "
             f"robot {session.get('robot_backend', '?')}", *facts.summary_lines(), ""]
    if is_receiver_session(contents, facts):
        return [*lines, f"{receiver_note(contents.path)}."]
    lines.append(f"{'phase':<11}{'task':<6}{'#':>3}  {'mode':<8}{'screen':<7}{'plan':<14}{'executed':<14}success")
    for inst in facts.instances:
        success = f"trial {inst['success_trial']} (level {inst['success_level']})" if inst["success_trial"] else "—"
        if inst.get("skipped"):
            success += " (skipped)"
        lines.append(f"{inst['phase']:<11}{inst['task']:<6}{inst['index']:>3}  {inst['mode']:<8}{inst['screen']:<7}"
                     f"{_levels(inst['plan']):<14}{_levels(inst['executed']):<14}{success}")
    return lines


def _levels(levels: list[int]) -> str:
    return "⟨" + ",".join(str(x) for x in levels) + "⟩"


def _inspect_command(args: argparse.Namespace) -> int:
    contents, facts = load(args.log)
    if args.json:
        print(json.dumps(as_json(contents, facts), indent=2))
    elif args.csv:
        n = write_csv(args.csv, contents, facts)
        why = f" (only the header: {receiver_note(args.log)})" if is_receiver_session(contents, facts) else ""
        print(f"wrote {n} trials to {args.csv}{why}")
    else:
        print("\n".join(printable(line) for line in table(contents, facts)))
    return 0
