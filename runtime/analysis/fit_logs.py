"""The child-response model (eq. 3.14) fitted to logged trials (thesis §3.5.2, table 3.3).

`fit_rows` turns one log's answered trials into the rows `runtime.analysis.fitting.fit_logistic`
takes (with the history predictors of SPEC §4), `fit_logs` fits every task and model over many
logs, `fit_table` is table 3.3's text and `params_document` / `write_params` the parameter file
`plan --params` and scenarios' `[main] params` accept. The command, `nao-session fit`, is in
`runtime.cli.report_commands`.

Which profile a log's trials are fitted against is a reader of the log: `assessed_profile` (the
log's assessed `/profile`, the default) or another one given by the caller (the command's
`--profile simulated` reads the simulated child's true profile from the log's metadata).

numpy and scipy are imported only when a fit runs.
"""

from __future__ import annotations

import datetime as dt
import json
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.core.errors import UserError
from runtime.core.events import FEATURE_OF_TASK, PROFILE, TASK_INSTANCE, TASK_TRIAL, model_profile

if TYPE_CHECKING:
    from runtime.analysis.fitting import FitResult
    from runtime.log.reader import LogContents

FIT_OUTCOMES = ("success", "timeout")  # aborted trials were interrupted, not answered
DEFAULT_FIT_MODES = ("explore",)  # the thesis fitted on Explore-mode trials (§3.5.2)
ALL_MODES = ("assess", "therapy", "explore", "optimal", "adaptive")

#: A log's profile per task (JATT → its RJA, NAME → its RNA), or None when the log has none to use.
ProfileReader = Callable[["LogContents"], "Mapping[str, int] | None"]


def assessed_profile(contents: LogContents) -> dict[str, int] | None:
    """The log's last `/profile` when it was assessed, per task (JATT → RJA, NAME → RNA), else None."""
    records = contents.topic(PROFILE)
    if not records or not records[-1].get("assessed", True):
        return None
    profile = records[-1]
    values = {task: profile.get(feature) for task, feature in FEATURE_OF_TASK.items()}
    # An assessed 5 (no success at all) is fitted as 4, the rule the planner uses (model_profile).
    levels = {task: model_profile(v) for task, v in values.items() if isinstance(v, int) and v >= 1}
    return levels if len(levels) == len(values) else None


def fit_rows(
    contents: LogContents,
    *,
    modes: Iterable[str],
    costs: Mapping[str, Sequence[float]],
    profile: ProfileReader = assessed_profile,
) -> list[dict[str, Any]]:
    """One row per answered trial of the chosen modes, with the history predictors of SPEC §4.

    trial = trials already executed in the instance (0 for the first); cost_before = the sum
    of the table-3.2 costs of its earlier actions; repetitions_before = how often this same
    level was already executed in it. Aborted trials are left out (the trial was re-run).
    """
    levels = profile(contents)
    if levels is None:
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
            raise UserError(
                f"{task} trial {trial.get('trial')} of instance {trial.get('index')} has level {level!r}, "
                f"outside the {len(task_costs)} levels of the cost table",
                file=contents.path,
            )
        earlier = history.setdefault(key, [])
        rows.append(
            {
                "task": task,
                "profile": levels[task],
                "level": level,
                "trial": len(earlier),
                "cost_before": float(sum(task_costs[a - 1] for a in earlier)),
                "repetitions_before": earlier.count(level),
                "success": trial["outcome"] == "success",
            }
        )
        earlier.append(level)
    return rows


def _answered_trials(contents: LogContents) -> Iterable[tuple[tuple[Any, ...], Any, Mapping[str, Any]]]:
    """(instance key, mode, trial) of every answered JATT/NAME trial (the trial's mode, else its instance's)."""
    instance_mode = {
        (i.get("task"), i.get("phase"), i.get("index")): i.get("mode") for i in contents.topic(TASK_INSTANCE)
    }
    for trial in contents.topic(TASK_TRIAL):
        if trial.get("outcome") not in FIT_OUTCOMES or trial.get("task") not in FEATURE_OF_TASK:
            continue
        key = (trial.get("task"), trial.get("phase"), trial.get("index"))
        yield key, trial.get("mode", instance_mode.get(key)), trial


def _answered_by_mode(logs: Sequence[LogContents], task: str | None = None) -> dict[str, int]:
    """How many answered trials (of `task`, or of both tasks) each mode has in the logs."""
    counts: dict[str, int] = {}
    for contents in logs:
        for key, mode, _ in _answered_trials(contents):
            if task is None or key[0] == task:
                name = str(mode) if mode else "no mode"
                counts[name] = counts.get(name, 0) + 1
    return counts


def _mode_filter_note(logs: Sequence[LogContents], modes: Sequence[str], kept: int, task: str | None = None) -> str:
    """'--modes explore kept 4 of 17 answered JATT trials (assess 6, explore 4, therapy 7); try --modes …'."""
    counts = _answered_by_mode(logs, task)
    what = f"answered {task} trials" if task else "answered trials"
    found = f" ({', '.join(f'{m} {n}' for m, n in sorted(counts.items()))})" if counts else ""
    others = [m for m in ALL_MODES if m in counts and m not in modes]
    hint = f"try --modes {','.join([*modes, *others])}" if others else "try other --modes or more logs"
    return f"--modes {','.join(modes)} kept {kept} of {sum(counts.values())} {what}{found}; {hint}"


def fit_logs(
    logs: Sequence[LogContents],
    *,
    models: Sequence[str],
    modes: Sequence[str],
    profile: ProfileReader = assessed_profile,
) -> dict[str, dict[str, FitResult]]:
    """task → model → fit, over every usable trial of the logs."""
    from runtime.analysis.fitting import fit_logistic
    from runtime.planning import oassistme as planning

    study = planning.load_params(None)
    costs = {task: study.task(task).costs for task in FEATURE_OF_TASK}
    rows: list[dict[str, Any]] = []
    for contents in logs:
        mine = fit_rows(contents, modes=modes, costs=costs, profile=profile)
        if not mine and profile is assessed_profile and assessed_profile(contents) is None:
            print(
                f"nao-session: warning: {contents.path} has no assessed profile: its trials are not used",
                file=sys.stderr,
            )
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


def fit_table(fits: Mapping[str, Mapping[str, FitResult]]) -> list[str]:
    """Table 3.3's content: weights β with standard errors, Wald p-values, deviance d, n."""
    lines = []
    for task, by_model in fits.items():
        for model, fit in by_model.items():
            note = "" if fit.converged else "  (did not converge: the data separate the outcomes)"
            lines.append(f"{task}  {model}: n = {fit.n} trials, residual deviance d = {fit.deviance:.2f}{note}")
            lines.append(f"  {'predictor':<12}{'β':>9}{'s.e.':>9}{'p':>9}")
            for name, w, se, p in zip(fit.predictors, fit.weights, fit.standard_errors, fit.p_values, strict=True):
                lines.append(f"  {name:<12}{w:>9.3f}{se:>9.3f}{_p_text(p):>9} {_stars(p)}".rstrip())
            lines.append("")
    lines.append("* p < 0.05, ** p < 0.01 (two-sided Wald tests)")
    return lines


def params_document(
    fits: Mapping[str, Mapping[str, FitResult]], *, logs: int, modes: Sequence[str], profile_source: str
) -> dict[str, Any]:
    """A parameter file in the format of runtime/planning/study.json (costs stay table 3.2's)."""
    from importlib import resources

    study = json.loads(resources.files("runtime.planning").joinpath("study.json").read_text("utf-8"))
    tasks = {}
    for task, by_model in fits.items():
        spec = study["tasks"][task]
        tasks[task] = {
            "costs": spec["costs"],
            "cost_se": spec.get("cost_se"),
            "models": {model: fit.to_model_json() for model, fit in by_model.items()},
        }
    today = dt.date.today().isoformat()
    return {
        "source": f"nao-session fit on {today}: {logs} log(s), modes {', '.join(modes)}, "
        f"{profile_source} profiles; costs from table 3.2",
        "reward": study["reward"],
        "horizon": study["horizon"],
        "predictor_order": study["predictor_order"],
        "tasks": tasks,
    }


def write_params(path: Path, document: Mapping[str, Any]) -> None:
    """Write a parameter file (`params_document`) as indented JSON."""
    try:
        path.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise UserError(f"cannot write: {exc.strerror or exc}", file=path) from None
