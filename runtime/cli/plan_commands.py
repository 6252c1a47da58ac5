"""`nao-session plan`: optimal action sequences (thesis chapter 3) from the command line.

numpy and the planner are imported only when the command runs, so `nao-session --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from runtime.core.errors import UserError
from runtime.core.events import MAX_HORIZON

if TYPE_CHECKING:
    from runtime.planning.oassistme import PlanResult, Problem, StudyParams, TaskParams

_MODELS_HELP = "basic|trial|cost|repetition, or another model of the parameter file (default basic)"


def add_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "plan",
        help="optimal action sequence for a task and child profile (OAssistMe)",
        description=(
            "Plan the action sequence with minimum expected overall cost (thesis eq. 3.5) for a "
            "task and a child profile, with the study's parameters (tables 3.2, 3.3, R = 950, T = 4) "
            "or your own. Prints the sequence, its expected cost O*, its total failure probability "
            "and R_min = min_a c(a)/p(a)."
        ),
    )
    p.add_argument("--task", metavar="JATT|NAME", help="task of the parameter file")
    p.add_argument("--profile", metavar="1..4", help="child profile for the task (RJA for JATT, RNA for NAME)")
    p.add_argument("--horizon", metavar="T", help="number of trials (default: the parameter file's, 4)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--reward", metavar="R", help="reward of a success (default: the parameter file's, 950)")
    group.add_argument(
        "--max-failure", metavar="X", help="choose the smallest R whose optimal sequence fails with probability ≤ X"
    )
    p.add_argument("--model", default="basic", metavar="MODEL", help=_MODELS_HELP)
    p.add_argument("--params", metavar="FILE", help="parameter file (format of runtime/planning/study.json)")
    p.add_argument("--costs", metavar="C1,C2,..", help="action costs, replacing the task's (any number N)")
    p.add_argument("--probs", metavar="P1,P2,..", help="success probabilities (basic model), replacing the weights")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run_plan)


def _float(text: str, option: str, expect: str = "a number", ok: Callable[[float], bool] | None = None) -> float:
    """``text`` as a finite float for which ``ok(value)`` holds, else a UserError naming ``option``."""
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"not a number: {text!r}", where=option) from None
    if not math.isfinite(value) or (ok is not None and not ok(value)):
        raise UserError(f"must be {expect}, got {text!r}", where=option)
    return value


def _int(text: str, option: str, low: int, high: int | None = None) -> int:
    try:
        value = int(text)
    except ValueError:
        raise UserError(f"not an integer: {text!r}", where=option) from None
    if value < low or (high is not None and value > high):
        expect = f"{low}..{high}" if high is not None else f"≥ {low}"
        raise UserError(f"must be an integer {expect}, got {text!r}", where=option)
    return value


def _floats(text: str, option: str, expect: str, ok: Callable[[float], bool]) -> list[float]:
    items = [x.strip() for x in text.split(",")]
    if any(not x for x in items):
        raise UserError(f"expected a comma-separated list of numbers, got {text!r}", where=option)
    return [_float(x, f"{option} item {i + 1}", expect, ok) for i, x in enumerate(items)]


def _problem(args: argparse.Namespace, study: StudyParams, horizon: int) -> tuple[Problem, dict[str, Any]]:
    """The planning problem the options describe, and the labels that go with it."""
    from runtime.planning import oassistme as planning

    costs = _floats(args.costs, "--costs", "a number > 0", lambda v: v > 0) if args.costs is not None else None
    probs = (
        _floats(args.probs, "--probs", "a probability in (0, 1)", lambda v: 0 < v < 1)
        if args.probs is not None
        else None
    )
    if costs is not None and probs is not None and args.task:
        raise UserError("has no effect when both --costs and --probs are given: leave it out", where="--task")
    if probs is not None and args.profile is not None:
        raise UserError("has no effect with --probs (the probabilities are given): leave it out", where="--profile")
    if probs is not None and args.model != "basic":
        raise UserError(
            f"--probs gives fixed probabilities, so the model must be basic, not {args.model!r}", where="--model"
        )
    task: TaskParams | None = None
    if costs is None or probs is None:
        if not args.task:
            raise UserError("required (or give both --costs and --probs)", where="--task")
        try:
            task = study.task(args.task)
        except UserError as exc:
            raise UserError(exc.problem, file=args.params, where="--task") from None
    labels: dict[str, Any] = {"task": task.name if task else None}
    if probs is not None:
        if costs is None:
            assert task is not None  # without --costs the task was required above
            costs, what = list(task.costs), f"task {task.name}"
        else:
            what = "--costs"
        if len(costs) != len(probs):
            raise UserError(f"{len(probs)} probabilities for {len(costs)} actions ({what})", where="--probs")
        labels["profile"] = None
        return planning.fixed_problem(costs, probs, horizon), labels
    if args.profile is None:
        raise UserError("required (1..4) unless --probs is given", where="--profile")
    profile = _int(args.profile, "--profile", 1, 4)
    assert task is not None  # without --probs the task was required above
    if args.model not in task.models:
        known = ", ".join(task.models)
        raise UserError(f"task {task.name} has no model {args.model!r} (it has: {known})", where="--model")
    if costs is not None:
        task = planning.TaskParams(task.name, tuple(costs), task.models)
    labels["profile"] = profile
    try:
        return planning.problem(task, profile, horizon, args.model), labels
    except UserError as exc:
        raise UserError(exc.problem, file=args.params, where="--model") from None


def run_plan(args: argparse.Namespace) -> int:
    from runtime.planning import oassistme as planning

    study = planning.load_params(args.params)
    horizon = _int(args.horizon, "--horizon", 1, MAX_HORIZON) if args.horizon is not None else study.horizon
    reward = (
        _float(args.reward, "--reward", "a number ≥ 0", lambda v: v >= 0) if args.reward is not None else study.reward
    )
    problem, labels = _problem(args, study, horizon)
    max_failure = None
    if args.max_failure is not None:
        max_failure = _float(args.max_failure, "--max-failure", "a probability in [0, 1]", lambda v: 0 <= v <= 1)
    try:
        result = problem.plan(reward) if max_failure is None else problem.smallest_reward_for_failure(max_failure)
    except planning.UnreachableFailure as exc:
        raise UserError(exc.problem, where="--max-failure") from None
    except planning.PlanTooLarge as exc:
        raise UserError(exc.problem, where="--horizon") from None
    out = {**labels, "horizon": horizon, **result.to_dict()}
    if max_failure is not None:
        out["max_failure"] = max_failure
    if args.json:
        print(json.dumps(out))
    else:
        print(_text(out, result))
    return 0


def _text(out: dict[str, Any], result: PlanResult) -> str:
    from runtime.planning import oassistme as planning

    head = []
    if out["task"]:
        head.append(out["task"])
    if out["profile"] is not None:
        head.append(f"profile {out['profile']}")
    head.append(f"model {out['model']}")
    lines = [", ".join(head) + f": T = {out['horizon']}, R = {out['reward']:g}"]
    if "max_failure" in out:
        lines.append(
            f"R chosen by bisection: the smallest R whose optimal sequence fails with "
            f"probability ≤ {out['max_failure']:g}"
        )
    lines += [
        f"optimal sequence:            {planning.format_sequence(result.sequence)}",
        f"expected overall cost O*:    {result.expected_cost:.6g}",
        f"total failure probability:   {result.failure_probability:.6g}",
        f"R_min = min_a c(a)/p(a):     {result.r_min:.6g}",
    ]
    if result.reward <= result.r_min:
        lines.append("note: R ≤ R_min, so optimal sequences need not be nondecreasing (thesis theorem 4)")
    return "\n".join(lines)
