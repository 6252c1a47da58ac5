"""`nao-session fit`, `report` and `simulate`: from logged (or simulated) sessions to numbers.

* `fit LOG...` — the child-response model of eq. 3.14 per task by maximum likelihood on the
  logged trials (thesis §3.5.2, table 3.3); writes a parameter file `plan --params` and
  scenarios (`[main] params`) accept.
* `report LOG...` — the four metrics of §2.4.3 per mode and task (table 2.2), and the trainee
  confusion matrices of receiver-training logs.
* `simulate SCENARIO --children N` — N whole sessions in virtual time with simulated children,
  then the same report over all of them (runtime.sim.batch).

numpy, scipy and the session code are imported only when a command runs.
"""
from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.core.errors import UserError
from runtime.core.events import FEATURE_OF_TASK, PROFILE, TASK_INSTANCE, TASK_TRIAL, TRAINING
from runtime.analysis.metrics import COLUMNS, Metrics, MetricsTable, format_table

if TYPE_CHECKING:
    from runtime.analysis.fitting import FitResult
    from runtime.log.recorder import LogContents

FIT_OUTCOMES = ("success", "timeout")  # aborted trials were interrupted, not answered
DEFAULT_FIT_MODES = ("explore",)       # the thesis fitted on Explore-mode trials (§3.5.2)
ALL_MODES = ("assess", "therapy", "explore", "optimal")


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    _add_fit(sub)
    _add_report(sub)
    _add_simulate(sub)


def _add_output_options(p: argparse.ArgumentParser) -> None:
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print one JSON object")
    out.add_argument("--csv", type=Path, metavar="FILE", help="write one row per mode and task")


def _add_fit(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("fit", help="fit the child-response model (eq. 3.14) to logged trials",
                       description="Fit p = 1/(1+exp(-β·φ)), φ = [1, profile, level, history…], per task by maximum "
                       "likelihood on the logged trials (thesis §3.5.2, table 3.3), and write a parameter file for "
                       "`plan --params` and scenarios' [main] params.")
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    p.add_argument("--model", default="basic", metavar="MODEL[,MODEL]",
                   help="basic|trial|cost|repetition, or several separated by commas (default basic)")
    p.add_argument("--modes", default=",".join(DEFAULT_FIT_MODES), metavar="MODE[,MODE]",
                   help="modes whose trials are used: assess, therapy, explore, optimal (default explore, as the thesis)")
    p.add_argument("--profile", choices=("assessed", "simulated"), default="assessed",
                   help="the child profile predictor: the log's assessed /profile (default), or the simulated "
                   "child's true profile from the log's metadata (checks on simulated logs)")
    p.add_argument("--out", type=Path, metavar="FILE", help="write the parameter file here (format of study.json)")
    p.set_defaults(handler=_fit_command)


def _add_report(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("report", help="the study's metrics per mode and task (table 2.2) over session logs",
                       description="Within-T and within-2 success rates, average number of trials and average "
                       "successful level per mode and task (thesis §2.4.3), with counts; plus the trainees' "
                       "confusion matrices when the logs hold receiver-training codings.")
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    _add_output_options(p)
    p.set_defaults(handler=_report_command)


def _add_simulate(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("simulate", help="many whole sessions in virtual time with simulated children, then the report",
                       description="Run N whole sessions of a storytelling scenario in virtual time (the same session "
                       "code as `run`, fake robot, simulated children drawn from --profiles) and report the metrics "
                       "over all of them.")
    p.add_argument("scenario", type=Path)
    p.add_argument("--children", required=True, metavar="N", help="number of sessions (one simulated child each)")
    p.add_argument("--profiles", default="uniform", metavar="DIST",
                   help="true profiles: uniform (default), JATT=2,NAME=3, or JATT=1:0.5,2:0.5;NAME=uniform")
    p.add_argument("--modes", metavar="MODE[,MODE]", help="replace the main phase's modes (therapy, explore, optimal)")
    p.add_argument("--params", type=Path, metavar="FILE", help="planning parameters for mode optimal (e.g. from fit)")
    p.add_argument("--seed", metavar="S", help="seed: the same seed gives the same sessions (default: random, printed)")
    p.add_argument("--jobs", default="1", metavar="J", help="worker processes (default 1)")
    p.add_argument("--record", type=Path, metavar="DIR", help="write every session's MCAP log into DIR (default: none)")
    _add_output_options(p)
    p.set_defaults(handler=_simulate_command)


# --- reading logs -----------------------------------------------------------------------------

def read_logs(paths: Sequence[Path]) -> list["LogContents"]:
    """Read each log (tolerantly); say on stderr when one is damaged or has bad messages, use the valid rest."""
    from runtime.log.inspection import print_warnings
    from runtime.log.recorder import read_log

    logs = []
    for path in paths:
        if path.is_dir():
            raise UserError("is a directory; give the log files (e.g. DIR/*.mcap)", file=path)
        contents = read_log(path)
        if contents.damaged:
            print(f"nao-session: warning: {path} is damaged: {contents.damage.strip('; ')}; "
                  f"reading its {len(contents.events)} intact events anyway", file=sys.stderr)
        print_warnings(contents)
        logs.append(contents)
    return logs


def _int_option(text: str, option: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise UserError(f"not an integer: {text!r}", where=option) from None
    if value < low:
        raise UserError(f"must be at least {low}, got {value}", where=option)
    return value


def _mode_list(text: str, option: str) -> tuple[str, ...]:
    modes = tuple(m.strip().lower() for m in text.split(",") if m.strip())
    bad = [m for m in modes if m not in ALL_MODES]
    if not modes or bad:
        raise UserError(f"expected a comma-separated list of {', '.join(ALL_MODES)}, got {text!r}", where=option)
    return modes


# --- fit --------------------------------------------------------------------------------------

def _log_profile(contents: "LogContents", source: str) -> dict[str, int] | None:
    """Profile per task (JATT → RJA, NAME → RNA), or None when the log has none to use."""
    if source == "simulated":
        from runtime.cli.session_commands import parse_sim_child

        text = contents.session.get("sim_child", "")
        if not text:
            raise UserError("has no simulated child in its metadata (use --profile assessed)", file=contents.path)
        try:
            return parse_sim_child(text)
        except UserError as exc:
            raise UserError(f"metadata sim_child: {exc.problem}", file=contents.path) from None
    records = contents.topic(PROFILE)
    if not records or not records[-1].get("assessed", True):
        return None
    profile = records[-1]
    values = {task: profile.get(feature) for task, feature in FEATURE_OF_TASK.items()}
    if not all(isinstance(v, int) and v >= 1 for v in values.values()):
        return None
    return values  # type: ignore[return-value]


def fit_rows(contents: "LogContents", *, modes: Iterable[str], costs: Mapping[str, Sequence[float]],
             profile_source: str = "assessed") -> list[dict[str, Any]]:
    """One row per answered trial of the chosen modes, with the history predictors of SPEC §4.

    trial = trials already executed in the instance (0 for the first); cost_before = the sum
    of the table-3.2 costs of its earlier actions; repetitions_before = how often this same
    level was already executed in it. Aborted trials are left out (the trial was re-run).
    """
    profile = _log_profile(contents, profile_source)
    if profile is None:
        return []
    wanted = set(modes)
    history: dict[tuple[Any, ...], list[int]] = {}
    rows = []
    for key, mode, trial in _answered_trials(contents):
        if mode not in wanted:
            continue
        task, level = str(trial["task"]), trial.get("level")
        task_costs = costs[task]
        if not isinstance(level, int) or not 1 <= level <= len(task_costs):
            raise UserError(f"{task} trial {trial.get('trial')} of instance {trial.get('index')} has level {level!r}, "
                            f"outside the {len(task_costs)} levels of the cost table", file=contents.path)
        earlier = history.setdefault(key, [])
        rows.append({"task": task, "profile": profile[task], "level": level, "trial": len(earlier),
                     "cost_before": float(sum(task_costs[a - 1] for a in earlier)),
                     "repetitions_before": earlier.count(level), "success": trial["outcome"] == "success"})
        earlier.append(level)
    return rows


def _answered_trials(contents: "LogContents") -> Iterable[tuple[tuple[Any, ...], Any, Mapping[str, Any]]]:
    """(instance key, mode, trial) of every answered JATT/NAME trial (the trial's mode, else its instance's)."""
    instance_mode = {(i.get("task"), i.get("phase"), i.get("index")): i.get("mode")
                     for i in contents.topic(TASK_INSTANCE)}
    for trial in contents.topic(TASK_TRIAL):
        if trial.get("outcome") not in FIT_OUTCOMES or trial.get("task") not in FEATURE_OF_TASK:
            continue
        key = (trial.get("task"), trial.get("phase"), trial.get("index"))
        yield key, trial.get("mode", instance_mode.get(key)), trial


def _answered_by_mode(logs: Sequence["LogContents"], task: str | None = None) -> dict[str, int]:
    """How many answered trials (of `task`, or of both tasks) each mode has in the logs."""
    counts: dict[str, int] = {}
    for contents in logs:
        for key, mode, _ in _answered_trials(contents):
            if task is None or key[0] == task:
                name = str(mode) if mode else "no mode"
                counts[name] = counts.get(name, 0) + 1
    return counts


def _mode_filter_note(logs: Sequence["LogContents"], modes: Sequence[str], kept: int, task: str | None = None) -> str:
    """'--modes explore kept 4 of 17 answered JATT trials (assess 6, explore 4, therapy 7); try --modes …'."""
    counts = _answered_by_mode(logs, task)
    what = f"answered {task} trials" if task else "answered trials"
    found = f" ({', '.join(f'{m} {n}' for m, n in sorted(counts.items()))})" if counts else ""
    others = [m for m in ALL_MODES if m in counts and m not in modes]
    hint = f"try --modes {','.join([*modes, *others])}" if others else "try other --modes or more logs"
    return f"--modes {','.join(modes)} kept {kept} of {sum(counts.values())} {what}{found}; {hint}"


def _models(text: str) -> tuple[str, ...]:
    from runtime.analysis.fitting import MODEL_HISTORY

    models = tuple(m.strip().lower() for m in text.split(",") if m.strip())
    bad = [m for m in models if m not in MODEL_HISTORY]
    if not models or bad:
        raise UserError(f"expected {', '.join(MODEL_HISTORY)} (or several, separated by commas), got {text!r}",
                        where="--model")
    return models


def fit_logs(logs: Sequence["LogContents"], *, models: Sequence[str], modes: Sequence[str],
             profile_source: str = "assessed") -> dict[str, dict[str, "FitResult"]]:
    """task → model → fit, over every usable trial of the logs."""
    from runtime.planning import oassistme as planning
    from runtime.analysis.fitting import fit_logistic

    study = planning.load_params(None)
    costs = {task: study.task(task).costs for task in FEATURE_OF_TASK}
    rows: list[dict[str, Any]] = []
    for contents in logs:
        mine = fit_rows(contents, modes=modes, costs=costs, profile_source=profile_source)
        if not mine and profile_source == "assessed" and _log_profile(contents, "assessed") is None:
            print(f"nao-session: warning: {contents.path} has no assessed profile: its trials are not used",
                  file=sys.stderr)
        rows += mine
    fits: dict[str, dict[str, FitResult]] = {}
    for task in FEATURE_OF_TASK:
        task_rows = [r for r in rows if r["task"] == task]
        if not task_rows:
            print(f"nao-session: warning: no {'/'.join(modes)} trials of {task} in these logs", file=sys.stderr)
            continue
        fits[task] = {}
        for model in models:
            try:
                fits[task][model] = fit_logistic(task_rows, model)
            except UserError as exc:
                note = _mode_filter_note(logs, modes, len(task_rows), task)
                raise UserError(f"{task}, model {model}: {exc.problem}; {note}", where="fit") from None
    if not fits:
        note = _mode_filter_note(logs, modes, len(rows))
        raise UserError(f"no usable trials of modes {', '.join(modes)} in these logs; {note}", where="fit")
    return fits


def _stars(p: float) -> str:
    return "**" if p < 0.01 else "*" if p < 0.05 else ""


def _p_text(p: float) -> str:
    return "<0.001" if p < 1e-3 else f"{p:.3f}"


def fit_table(fits: Mapping[str, Mapping[str, "FitResult"]]) -> list[str]:
    """Table 3.3's content: weights β with standard errors, Wald p-values, deviance d, n."""
    lines = []
    for task, by_model in fits.items():
        for model, fit in by_model.items():
            note = "" if fit.converged else "  (did not converge: the data separate the outcomes)"
            lines.append(f"{task}  {model}: n = {fit.n} trials, residual deviance d = {fit.deviance:.2f}{note}")
            lines.append(f"  {'predictor':<12}{'β':>9}{'s.e.':>9}{'p':>9}")
            for name, w, se, p in zip(fit.predictors, fit.weights, fit.standard_errors, fit.p_values):
                lines.append(f"  {name:<12}{w:>9.3f}{se:>9.3f}{_p_text(p):>9} {_stars(p)}".rstrip())
            lines.append("")
    lines.append("* p < 0.05, ** p < 0.01 (two-sided Wald tests)")
    return lines


def params_document(fits: Mapping[str, Mapping[str, "FitResult"]], *, logs: int, modes: Sequence[str],
                    profile_source: str) -> dict[str, Any]:
    """A parameter file in the format of runtime/planning/study.json (costs stay table 3.2's)."""
    from importlib import resources

    study = json.loads(resources.files("runtime.planning").joinpath("study.json").read_text("utf-8"))
    tasks = {}
    for task, by_model in fits.items():
        spec = study["tasks"][task]
        tasks[task] = {"costs": spec["costs"], "cost_se": spec.get("cost_se"),
                       "models": {model: fit.to_model_json() for model, fit in by_model.items()}}
    today = dt.date.today().isoformat()
    return {"source": f"nao-session fit on {today}: {logs} log(s), modes {', '.join(modes)}, "
                      f"{profile_source} profiles; costs from table 3.2",
            "reward": study["reward"], "horizon": study["horizon"], "predictor_order": study["predictor_order"],
            "tasks": tasks}


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UserError(f"cannot write: {exc.strerror or exc}", file=path) from None


def _fit_command(args: argparse.Namespace) -> int:
    models = _models(args.model)
    modes = _mode_list(args.modes, "--modes")
    logs = read_logs(args.logs)
    fits = fit_logs(logs, models=models, modes=modes, profile_source=args.profile)
    print(f"fitted on {len(logs)} log(s), modes {', '.join(modes)}, {args.profile} profiles")
    print("\n".join(fit_table(fits)))
    if args.out is not None:
        document = params_document(fits, logs=len(logs), modes=modes, profile_source=args.profile)
        _write_text(args.out, json.dumps(document, indent=2) + "\n")
        print(f"wrote {args.out} (use it with `nao-session plan --params {args.out}` or [main] params)")
    return 0


# --- report -----------------------------------------------------------------------------------

def _write_csv(path: Path, rows: list[Metrics]) -> None:
    try:
        with path.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(COLUMNS))
            writer.writeheader()
            writer.writerows(r.as_dict() for r in rows)
    except OSError as exc:
        raise UserError(f"cannot write: {exc.strerror or exc}", file=path) from None


def _training_reports(logs: Sequence["LogContents"]) -> dict[str, dict[str, Any]]:
    """The receiver-training part (runtime.receiver.training), per log that holds trainee codings."""
    from runtime.receiver.training import training_report

    reports = {}
    for contents in logs:
        if any(e.topic == TRAINING for e in contents.events):
            report = training_report(contents.events, as_json=True)
            if report:
                reports[str(contents.path)] = report
    return reports  # type: ignore[return-value]


def _training_lines(logs: Sequence["LogContents"]) -> list[str]:
    from runtime.receiver.training import training_report

    lines: list[str] = []
    for contents in logs:
        if any(e.topic == TRAINING for e in contents.events):
            text = training_report(contents.events)
            if text:
                lines += ["", f"{contents.path}:", str(text)]
    return lines


def _report_command(args: argparse.Namespace) -> int:
    from runtime.log.recorder import printable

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
        print(json.dumps(document, indent=2))
        return 0
    if args.csv is not None:
        _write_csv(args.csv, rows)
        print(f"wrote {len(rows)} rows (mode × task) to {args.csv}")
        return 0
    print(f"{len(logs)} log(s), {table.instances} task instances")
    print("\n".join(format_table(rows)))
    training_lines = _training_lines(logs)
    if training_lines:
        print("\n".join(printable(line) for line in training_lines))
    return 0


# --- simulate ---------------------------------------------------------------------------------

def _simulate_command(args: argparse.Namespace) -> int:
    from runtime.sim.batch import SimulationSpec, parse_modes, parse_profiles, run_simulation

    n = _int_option(args.children, "--children", 1)
    jobs = _int_option(args.jobs, "--jobs", 1)
    seed = _int_option(args.seed, "--seed", 0) if args.seed is not None else None
    profiles = parse_profiles(args.profiles)
    if args.record is not None:
        _prepare_dir(args.record)
    spec = SimulationSpec(scenario=args.scenario.resolve(), modes=parse_modes(args.modes),
                          params=args.params.resolve() if args.params is not None else None,
                          record=args.record.resolve() if args.record is not None else None)
    result = run_simulation(spec, n, profiles=profiles, seed=seed, jobs=jobs)
    rows = result.metrics.rows()
    if args.json:
        print(json.dumps(_simulation_json(result, spec, rows), indent=2))
    elif args.csv is not None:
        _write_csv(args.csv, rows)
        print(f"simulated {n} sessions (seed {result.seed}); wrote {len(rows)} rows (mode × task) to {args.csv}")
    else:
        print("\n".join(_simulation_lines(result, spec, rows)))
    return 0 if all(c.outcome == "finished" for c in result.children) else 1


def _prepare_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create the directory: {exc.strerror or exc}", file=path, where="--record") from None
    if not path.is_dir():
        raise UserError("is not a directory", file=path, where="--record")


def _simulation_summary(result: Any, spec: Any) -> dict[str, Any]:
    return {"sessions": len(result.children), "scenario": str(spec.scenario), "seed": result.seed,
            "jobs": result.jobs, "profiles": result.profiles.text, "wall_s": round(result.wall_s, 3),
            "sessions_per_s": round(result.sessions_per_s, 1), "outcomes": result.outcomes(),
            "true_profiles": result.profile_counts(), "assessed_equals_true": result.assessment_agreement()}


def _simulation_json(result: Any, spec: Any, rows: list[Metrics]) -> dict[str, Any]:
    return {**_simulation_summary(result, spec), "metrics": [r.as_dict() for r in rows],
            "logs": [c.log_path for c in result.children if c.log_path]}


def _simulation_lines(result: Any, spec: Any, rows: list[Metrics]) -> list[str]:
    s = _simulation_summary(result, spec)
    counts = "; ".join(f"{task} " + " ".join(f"{lvl}:{k}" for lvl, k in by.items())
                       for task, by in s["true_profiles"].items())
    agree = ", ".join(f"{f} {'—' if v is None else f'{100 * v:.0f}%'}" for f, v in s["assessed_equals_true"].items())
    lines = [f"simulated {s['sessions']} sessions of {spec.scenario.name} in {s['wall_s']:.2f} s wall time "
             f"({s['sessions_per_s']:.1f} sessions/s, {s['jobs']} job(s)), seed {s['seed']}",
             "outcomes: " + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items()),
             f"true profiles ({s['profiles']}): {counts}",
             f"assessed feature = true profile: {agree}", ""]
    lines += format_table(rows)
    if spec.record is not None:
        lines += ["", f"logs: {spec.record}"]
    return lines
