"""`nao-session fit` and `report`: from logged (or simulated) sessions to numbers.

* `fit LOG...` — the child-response model of eq. 3.14 per task by maximum likelihood on the
  logged trials (thesis §3.5.2, table 3.3); writes a parameter file `plan --params` and
  scenarios (`[main] params`) accept.
* `report LOG...` — the four metrics of §2.4.3 per mode and task (table 2.2), and the trainee
  confusion matrices of receiver-training logs.
(`simulate` and `sweep`, which produce such numbers from simulated sessions, are in sim_commands.)

The work is done in `runtime.analysis` (metrics, fit_logs, fitting), `runtime.log.inspection`
(reading the logs) and `runtime.receiver.training` (trainee codings); this
module parses the options and prints. numpy, scipy and the session code are imported only when a
command runs.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.analysis.fit_logs import ALL_MODES, DEFAULT_FIT_MODES
from runtime.analysis.metrics import MetricsTable, format_table, write_csv
from runtime.cli.options import add_output_options
from runtime.core.errors import UserError
from runtime.core.events import PROFILE, TASK_INSTANCE, TRAINING
from runtime.core.facts import SessionFacts, imitation_text

if TYPE_CHECKING:
    from runtime.analysis.agreement import Agreement
    from runtime.log.reader import LogContents


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    _add_fit(sub)
    _add_report(sub)


def _add_fit(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "fit",
        help="fit the child-response model (eq. 3.14) to logged trials",
        description="Fit p = 1/(1+exp(-β·φ)), φ = [1, profile, level, history…], per task by maximum "
        "likelihood on the logged trials (thesis §3.5.2, table 3.3), and write a parameter file for "
        "`plan --params` and scenarios' [main] params.",
    )
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    p.add_argument(
        "--model",
        default="basic",
        metavar="MODEL[,MODEL]",
        help="basic|trial|cost|repetition, or several separated by commas (default basic)",
    )
    p.add_argument(
        "--modes",
        default=",".join(DEFAULT_FIT_MODES),
        metavar="MODE[,MODE]",
        help="modes whose trials are used: assess, therapy, explore, optimal (default explore, as the thesis)",
    )
    p.add_argument(
        "--profile",
        choices=("assessed", "simulated"),
        default="assessed",
        help="the child profile predictor: the log's assessed /profile (default), or the simulated "
        "child's true profile from the log's metadata (checks on simulated logs)",
    )
    p.add_argument("--out", type=Path, metavar="FILE", help="write the parameter file here (format of study.json)")
    p.set_defaults(handler=_fit_command)


def _add_report(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "report",
        help="the study's metrics per mode and task (table 2.2) over session logs",
        description="Within-T and within-2 success rates, average number of trials and average "
        "successful level per mode and task (thesis §2.4.3), with counts; plus the trainees' "
        "confusion matrices when the logs hold receiver-training codings.",
    )
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    add_output_options(p)
    p.set_defaults(handler=_report_command)


# --- options ----------------------------------------------------------------------------------


def _mode_list(text: str, option: str) -> tuple[str, ...]:
    modes = tuple(m.strip().lower() for m in text.split(",") if m.strip())
    bad = [m for m in modes if m not in ALL_MODES]
    if not modes or bad:
        raise UserError(f"expected a comma-separated list of {', '.join(ALL_MODES)}, got {text!r}", where=option)
    return modes


# --- fit --------------------------------------------------------------------------------------


def simulated_profile(contents: LogContents) -> dict[str, int]:
    """`--profile simulated`: the simulated child's true profile, from the log's metadata `sim_child`
    (read with the session command's own parser, hence here and not in runtime.analysis)."""
    from runtime.cli.session_commands import parse_sim_child

    text = contents.session.get("sim_child", "")
    if not text:
        raise UserError("has no simulated child in its metadata (use --profile assessed)", file=contents.path)
    try:
        return parse_sim_child(text)
    except UserError as exc:
        raise UserError(f"metadata sim_child: {exc.problem}", file=contents.path) from None


def _models(text: str) -> tuple[str, ...]:
    from runtime.analysis.fitting import MODEL_HISTORY

    models = tuple(m.strip().lower() for m in text.split(",") if m.strip())
    bad = [m for m in models if m not in MODEL_HISTORY]
    if not models or bad:
        raise UserError(
            f"expected {', '.join(MODEL_HISTORY)} (or several, separated by commas), got {text!r}", where="--model"
        )
    return models


def _fit_command(args: argparse.Namespace) -> int:
    from runtime.analysis.fit_logs import assessed_profile, fit_logs, fit_table, params_document, write_params
    from runtime.log.inspection import read_logs

    models = _models(args.model)
    modes = _mode_list(args.modes, "--modes")
    logs = read_logs(args.logs)
    profile = simulated_profile if args.profile == "simulated" else assessed_profile
    fits = fit_logs(logs, models=models, modes=modes, profile=profile)
    print(f"fitted on {len(logs)} log(s), modes {', '.join(modes)}, {args.profile} profiles")
    print("\n".join(fit_table(fits)))
    if args.out is not None:
        document = params_document(fits, logs=len(logs), modes=modes, profile_source=args.profile)
        write_params(args.out, document)
        print(f"wrote {args.out} (use it with `nao-session plan --params {args.out}` or [main] params)")
    return 0


# --- report -----------------------------------------------------------------------------------


def _training_reports(logs: Sequence[LogContents]) -> dict[str, dict[str, Any]]:
    """The receiver-training part (runtime.receiver.training), per log that holds trainee codings."""
    from runtime.receiver.training import training_report

    reports: dict[str, dict[str, Any]] = {}
    for contents in logs:
        if any(e.topic == TRAINING for e in contents.events):
            report = training_report(contents.events, as_json=True)
            if report:
                reports[str(contents.path)] = report
    return reports


def _training_lines(logs: Sequence[LogContents]) -> list[str]:
    from runtime.receiver.training import training_report

    lines: list[str] = []
    for contents in logs:
        if any(e.topic == TRAINING for e in contents.events):
            text = training_report(contents.events)
            if text:  # line by line: each is escaped for the terminal on its own
                lines += ["", f"{contents.path}:", *str(text).splitlines()]
    return lines


def _write_training_csv(metrics_csv: Path, logs: Sequence[LogContents]) -> None:
    """Receiver-training logs: the trainee's codings and confusion matrices, in two files next to
    the metrics (`<stem>.codings.csv`, `<stem>.confusion.csv`), for SPSS, Excel or pandas."""
    import csv

    from runtime.receiver.training import CODING_COLUMNS, CONFUSION_COLUMNS, coding_rows

    codings: list[dict[str, Any]] = []
    cells: list[dict[str, Any]] = []
    for contents in logs:
        rows, matrix = coding_rows(contents.session.get("session_id", contents.path.stem), contents.events)
        codings += rows
        cells += matrix
    if not codings:
        return
    for suffix, columns, table in (
        (".codings.csv", CODING_COLUMNS, codings),
        (".confusion.csv", CONFUSION_COLUMNS, cells),
    ):
        path = metrics_csv.with_name(metrics_csv.stem + suffix)
        with path.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns)
            writer.writeheader()
            writer.writerows(table)
        print(
            f"wrote {len(table)} rows ({'trainee codings' if suffix == '.codings.csv' else 'confusion cells'}) "
            f"to {path}"
        )


def _profiles(logs: Sequence[LogContents]) -> dict[str, dict[str, Any]]:
    """Per log (by path), its last /profile: the assessed RJA and RNA and, once coded, IMIT (§2.4.2)."""
    return {str(c.path): dict(c.topic(PROFILE)[-1]) for c in logs if c.topic(PROFILE)}


def _profile_lines(logs: Sequence[LogContents]) -> list[str]:
    """A line per log, named by its session id and participant (what a study's tables key on)."""
    lines: list[str] = []
    for contents in logs:
        if not contents.topic(PROFILE):
            continue
        record = contents.topic(PROFILE)[-1]
        imitation = imitation_text(record) or "imitation: not logged"
        assessed = "" if record.get("assessed", True) else " (assessment incomplete)"
        session = contents.session
        lines.append(
            f"session {session.get('session_id', contents.path.stem)} (participant {session.get('participant', '?')}): "
            f"RJA={record.get('RJA')} RNA={record.get('RNA')}{assessed}; {imitation}"
        )
    return ["", "profiles per log:", *lines] if lines else []


def _agreements(logs: Sequence[LogContents]) -> dict[str, dict[str, Agreement]]:
    """Wizard–coder agreement (§2.4.1) per log that has coder taps, and over all of them ("all")."""
    from runtime.analysis.agreement import agreement_report, combined, has_coder

    per_log = {str(c.path): agreement_report(c.events) for c in logs if has_coder(c.events)}
    if len(per_log) > 1:
        per_log["all"] = {k: combined(r[k] for r in list(per_log.values())) for k in ("success", "imitation")}
    return per_log


def _agreement_lines(agreements: dict[str, dict[str, Agreement]]) -> list[str]:
    lines: list[str] = []
    for where, report in agreements.items():
        lines += ["", f"wizard–coder agreement (§2.4.1), {'all logs' if where == 'all' else where}:"]
        lines += report["success"].lines("success trial")
        lines += report["imitation"].lines("imitation codes")
    return lines


def _report_command(args: argparse.Namespace) -> int:
    from runtime.log.inspection import read_logs
    from runtime.log.reader import printable

    logs = read_logs(args.logs)
    table = MetricsTable()
    for contents in logs:
        table.add_all(contents.topic(TASK_INSTANCE))
    rows = table.rows()
    if args.json:
        document: dict[str, Any] = {"logs": [str(c.path) for c in logs], "metrics": [r.as_dict() for r in rows]}
        problems = {str(c.path): [p.as_json() for p in c.problems] for c in logs if c.problems}
        if problems:
            document["problems"] = problems
        training = _training_reports(logs)
        if training:
            document["training"] = training
        profiles = _profiles(logs)
        if profiles:
            document["profiles"] = profiles
        beliefs = {str(c.path): b for c, b in _beliefs(logs)}
        if beliefs:
            document["beliefs"] = beliefs
        agreements = _agreements(logs)
        if agreements:
            document["agreement"] = {w: {k: a.as_dict() for k, a in r.items()} for w, r in agreements.items()}
        print(json.dumps(document, indent=2))
        return 0
    if args.csv is not None:
        write_csv(args.csv, rows)
        print(f"wrote {len(rows)} rows (mode × task) to {args.csv}")
        _write_training_csv(args.csv, logs)
        return 0
    print(f"{len(logs)} log(s), {table.instances} task instances")
    print("\n".join(format_table(rows)))
    profile_lines = _profile_lines(logs)
    if profile_lines:
        print("\n".join(printable(line) for line in profile_lines))
    training_lines = _training_lines(logs) + _agreement_lines(_agreements(logs))
    if training_lines:
        print("\n".join(printable(line) for line in training_lines))
    belief_lines = _belief_lines(logs)
    if belief_lines:
        print("\n".join(printable(line) for line in belief_lines))
    return 0


def _beliefs(logs: Sequence[LogContents]) -> list[tuple[LogContents, dict[str, dict[str, Any]]]]:
    """Per log with mode adaptive: task → the belief about the child at the end of the session."""
    out = []
    for contents in logs:
        facts = SessionFacts.from_events(contents.events)
        if facts.beliefs:
            out.append((contents, facts.final_beliefs()))
    return out


def _belief_lines(logs: Sequence[LogContents]) -> list[str]:
    found = _beliefs(logs)
    if not found:
        return []
    lines = ["", "what mode adaptive learned about each child (profile at the end: posterior mean ± sd):"]
    for contents, beliefs in found:
        true = contents.session.get("sim_child")
        cells = ", ".join(
            f"{task} {b.get('profile_mean', 0):.2f} ± {b.get('profile_sd', 0):.2f}" for task, b in beliefs.items()
        )
        suffix = f" (simulated child's true profile {true})" if true else ""
        lines.append(f"  {contents.path.name}: participant {contents.session.get('participant', '?')}: {cells}{suffix}")
    return lines
