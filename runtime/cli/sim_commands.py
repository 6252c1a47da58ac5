"""`nao-session simulate` and `sweep`: many whole sessions in virtual time, on this machine's
cores (`--jobs`) or on a Dask cluster (`--cluster`), and their metrics.

* `simulate SCENARIO --children N` — N sessions with simulated children, then the report of
  `report` over all of them (runtime.sim.batch).
* `sweep SWEEP.toml` — one such simulation per cell of a grid of modes, profiles and planning
  parameters (runtime.sim.sweep).

While they run, a progress bar on stderr when it is a terminal (silent otherwise). Ctrl-C or
SIGTERM stops every worker within seconds and prints what was completed (exit 130).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import json
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from runtime.analysis.metrics import COLUMNS, Metrics, format_table, write_rows
from runtime.cli.options import add_output_options, int_option
from runtime.core.errors import UserError

if TYPE_CHECKING:
    from runtime.sim.batch import ChunkRunner, Progress, SimulationResult, SimulationSpec
    from runtime.sim.sweep import SweptCell

INTERRUPTED = 130
_CLUSTER_HELP = (
    "run on Dask: local[:N] (a LocalCluster of N worker processes, default one per CPU; capped as "
    "--jobs is) or tcp://HOST:PORT (an existing `dask scheduler`; workers need nao-session installed "
    "and the paths of {shared} shared, which is checked before the start)"
)


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    _add_simulate(sub)
    _add_sweep(sub)


def _add_where(p: argparse.ArgumentParser, shared: str) -> None:
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--jobs",
        default="1",
        metavar="J",
        help="worker processes on this machine (default 1; capped at the sessions and 2 × the CPUs)",
    )
    where.add_argument("--cluster", metavar="local[:N]|tcp://HOST:PORT", help=_CLUSTER_HELP.format(shared=shared))
    p.add_argument(
        "--child-model",
        type=Path,
        metavar="FILE",
        help="the simulated children's response model: a parameter file written by `fit` (its first "
        "model per task: basic, trial, cost or repetition); default the study's basic weights",
    )


def _add_simulate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "simulate",
        help="many whole sessions in virtual time with simulated children, then the report",
        description="Run N whole sessions of a storytelling scenario in virtual time (the same session "
        "code as `run`, fake robot, simulated children drawn from --profiles) and report the metrics "
        "over all of them.",
    )
    p.add_argument("scenario", type=Path)
    p.add_argument("--children", required=True, metavar="N", help="number of sessions (one simulated child each)")
    p.add_argument(
        "--profiles",
        default="uniform",
        metavar="DIST",
        help="true profiles: uniform (default), JATT=2,NAME=3, or JATT=1:0.5,2:0.5;NAME=uniform",
    )
    p.add_argument(
        "--modes", metavar="MODE[,MODE]", help="replace the main phase's modes (therapy, explore, optimal, adaptive)"
    )
    p.add_argument(
        "--params", type=Path, metavar="FILE", help="planning parameters for modes optimal and adaptive (e.g. from fit)"
    )
    p.add_argument("--seed", metavar="S", help="seed: the same seed gives the same sessions (default: random, printed)")
    _add_where(p, "the scenario, its story, --params, --child-model and --record")
    p.add_argument(
        "--record",
        metavar="DIR",
        help="write every session's MCAP log into DIR (default: none); with --cluster, DIR must be a "
        "folder every worker shares (checked before the start)",
    )
    add_output_options(p)
    p.set_defaults(handler=_simulate_command)


def _add_sweep(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sweep",
        help="a grid of simulations: modes × profiles × params (see docs/metrics.md)",
        description="Run `simulate` once per cell of the grid in SWEEP.toml ([sweep] scenario, children, "
        "seed, child_model; [grid] modes, profiles, params), every cell with the same children.",
    )
    p.add_argument("sweep", type=Path, metavar="SWEEP.toml")
    _add_where(p, "the scenario, its story, the params files and the child model")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help='print {"cells": [{axes…, "metrics": […]}]}')
    out.add_argument("--csv", type=Path, metavar="FILE", help="write one row per cell, mode and task")
    p.set_defaults(handler=_sweep_command)


# --- where the sessions run ---------------------------------------------------------------------


@contextlib.contextmanager
def _runner(
    args: argparse.Namespace, sessions: int, specs: list[SimulationSpec]
) -> Iterator[tuple[ChunkRunner | None, int]]:
    """The Dask cluster (`--cluster`), or None and the capped `--jobs` for local processes."""
    from runtime.sim.workers import cap_jobs

    if args.cluster is None:
        jobs, why = cap_jobs(int_option(args.jobs, "--jobs", 1), sessions)
        _say(why)
        yield None, jobs
        return
    from runtime.sim.cluster import ClusterAddress, DaskCluster, parse_cluster

    where = parse_cluster(args.cluster)
    if where.local_workers is not None:  # this machine's processes: capped as --jobs is
        workers, why = cap_jobs(where.local_workers, sessions, asked=f"--cluster {args.cluster.strip()}")
        _say(why)
        where = ClusterAddress(workers)
    with DaskCluster(where) as cluster:
        cluster.check_paths(_shared_files(specs), sorted({s.record for s in specs if s.record is not None}))
        yield cluster, 1


def _say(note: str | None) -> None:
    if note:
        print(f"nao-session: {note}", file=sys.stderr)


def _shared_files(specs: list[SimulationSpec]) -> list[Path]:
    """What every worker reads: the scenarios, their stories and media, the parameter files."""
    from runtime.sim.batch import load_spec

    files = {s.scenario for s in specs} | {s.child_model for s in specs if s.child_model is not None}
    for spec in specs:
        program = load_spec(spec)  # its [main] params: the scenario's own, or --params
        if program.scenario.main.params is not None:
            files.add(program.resolve(program.scenario.main.params))
        files |= {program.story.path, *program.story.screen_media().files.values()}
    return sorted(files)


@contextlib.contextmanager
def _progress_bar(total: int) -> Iterator[Progress | None]:
    """A bar on stderr (sessions done, rate, time left) when stderr is a terminal; else nothing."""
    if not sys.stderr.isatty():
        yield None
        return
    from tqdm import tqdm

    with tqdm(total=total, unit="session", file=sys.stderr, dynamic_ncols=True, leave=False) as bar:

        def advance(sessions: int) -> None:
            bar.update(sessions)

        yield advance


# --- simulate -------------------------------------------------------------------------------------


def _simulate_command(args: argparse.Namespace) -> int:
    from runtime.sim.batch import SimulationSpec, objective_of, parse_modes, parse_profiles, prepare, run_simulation

    n = int_option(args.children, "--children", 1)
    seed = int_option(args.seed, "--seed", 0) if args.seed is not None else None
    profiles = parse_profiles(args.profiles)
    spec = SimulationSpec(
        scenario=args.scenario.resolve(),
        modes=parse_modes(args.modes),
        params=args.params.resolve() if args.params is not None else None,
        record=_record_dir(args.record) if args.record is not None else None,
        child_model=_child_model(args.child_model),
    )
    seed = prepare(spec, n, seed)  # the scenario and the options checked before anything is made
    _check_output(args.csv, [spec])
    if spec.record is not None:
        _prepare_dir(spec.record)
    with _runner(args, n, [spec]) as (runner, jobs), _progress_bar(n) as progress:
        result = run_simulation(
            spec, n, profiles=profiles, seed=seed, jobs=jobs, runner=runner, keep=False, progress=progress
        )
    if result.interrupted and not result.sessions:
        print("nao-session: interrupted before any session was completed", file=sys.stderr)
        return INTERRUPTED
    rows = result.metrics.rows(objective_of(spec))
    if args.json:
        print(json.dumps(_simulation_json(result, spec, rows), indent=2))
    elif args.csv is not None:
        _write_or_print(args.csv, functools.partial(write_rows, rows=rows))
        print(
            f"simulated {result.sessions} sessions (seed {result.seed}); wrote {len(rows)} rows (mode × task) to {args.csv}"
        )
    else:
        print("\n".join(_simulation_lines(result, spec, rows)))
    if result.interrupted:
        print(
            f"nao-session: interrupted after {result.sessions} of {n} sessions (the report above is theirs)",
            file=sys.stderr,
        )
        return INTERRUPTED
    return 0 if set(result.outcomes()) <= {"finished"} else 1


def _child_model(path: Path | None) -> Path | None:
    from runtime.sim.batch import check_child_model

    return None if path is None else check_child_model(path)


def _record_dir(text: str) -> Path:
    """`--record DIR` as given (not made yet: nothing is made before every check has passed)."""
    if not text.strip():
        raise UserError("is empty: give the folder to write the logs into", where="--record")
    return Path(text).resolve()


def _prepare_dir(path: Path) -> None:
    """`--record DIR` made if missing, and checked writable."""
    from runtime.core.paths import unwritable_folder

    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create the directory: {exc.strerror or exc}", file=path, where="--record") from None
    problem = unwritable_folder(path)
    if problem:
        raise UserError(problem, file=path, where="--record")


def _check_output(path: Path | None, specs: list[SimulationSpec], *inputs: Path) -> None:
    """`--csv FILE` checked before any session runs: a run of hours must not end unwritable, nor
    write over one of its own inputs (the scenario, the sweep file, a parameter file…)."""
    from runtime.core.paths import unwritable_file

    if path is None:
        return
    if path.resolve() in {p.resolve() for p in (*inputs, *_shared_files(specs))}:
        raise UserError(
            "is one of this run's own input files: give another file for the rows", file=path, where="--csv"
        )
    problem = unwritable_file(path)
    if problem:
        raise UserError(problem, file=path, where="--csv")


def _write_or_print(path: Path, write: Callable[[TextIO], None]) -> None:
    """`write` into `path`; if that fails after all (the disk filled meanwhile), into stdout
    instead, so that what the sessions found is not lost, then the error."""
    try:
        with path.open("w", newline="", encoding="utf-8") as handle:
            write(handle)
    except OSError as exc:
        write(sys.stdout)
        raise UserError(
            f"cannot write: {exc.strerror or exc} (the rows are on stdout above)", file=path, where="--csv"
        ) from None


def _simulation_summary(result: SimulationResult, spec: SimulationSpec) -> dict[str, Any]:
    return {
        "sessions": result.sessions,
        "scenario": str(spec.scenario),
        "seed": result.seed,
        "jobs": result.jobs,
        "profiles": result.profiles.text,
        "wall_s": round(result.wall_s, 3),
        "sessions_per_s": round(result.sessions_per_s, 1),
        "outcomes": result.outcomes(),
        "true_profiles": result.profile_counts(),
        "assessed_equals_true": result.assessment_agreement(),
        **({"interrupted_after": result.sessions, "requested": result.requested} if result.interrupted else {}),
    }


def _simulation_json(result: SimulationResult, spec: SimulationSpec, rows: list[Metrics]) -> dict[str, Any]:
    return {**_simulation_summary(result, spec), "metrics": [r.as_dict() for r in rows], "logs": result.logs}


def _simulation_lines(result: SimulationResult, spec: SimulationSpec, rows: list[Metrics]) -> list[str]:
    s = _simulation_summary(result, spec)
    counts = "; ".join(
        f"{task} " + " ".join(f"{lvl}:{k}" for lvl, k in by.items()) for task, by in s["true_profiles"].items()
    )
    agree = ", ".join(f"{f} {'—' if v is None else f'{100 * v:.0f}%'}" for f, v in s["assessed_equals_true"].items())
    lines = [
        f"simulated {s['sessions']} sessions of {spec.scenario.name} in {s['wall_s']:.2f} s wall time "
        f"({s['sessions_per_s']:.1f} sessions/s, {s['jobs']} job(s)), seed {s['seed']}",
        "outcomes: " + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items()),
        f"true profiles ({s['profiles']}): {counts}",
        f"assessed feature = true profile: {agree}",
        "",
    ]
    lines += format_table(rows)
    if spec.record is not None:
        lines += ["", f"logs: {spec.record}"]
    return lines


# --- sweep -----------------------------------------------------------------------------------------


def _sweep_command(args: argparse.Namespace) -> int:
    from runtime.sim.sweep import REFERENCE_MODE, load_sweep, run_sweep, swept_cells

    sweep = load_sweep(args.sweep, _child_model(args.child_model))
    _check_output(args.csv, [c.spec for c in sweep.cells], args.sweep)
    total = sweep.children * len(sweep.cells)
    with (
        _runner(args, total, [c.spec for c in sweep.cells]) as (runner, jobs),
        _progress_bar(total) as progress,
    ):
        result = run_sweep(sweep, jobs=jobs, runner=runner, progress=progress)
    if result.interrupted and not result.children:
        print("nao-session: interrupted before every cell had a child completed", file=sys.stderr)
        return INTERRUPTED
    swept = swept_cells(result.cells)
    timing = {"wall_s": round(result.wall_s, 3), "sessions_per_s": round(result.sessions_per_s, 1)}
    if result.interrupted:  # as simulate's: the children each cell has, of those asked for
        timing |= {"interrupted_after": result.children, "requested": sweep.children}
    if args.json:
        cells = [_swept_json(c, REFERENCE_MODE) for c in swept]
        children = result.children if result.interrupted else sweep.children
        print(json.dumps({"seed": sweep.seed, "children": children, **timing, "cells": cells}, indent=2))
    elif args.csv is not None:
        _write_or_print(
            args.csv, functools.partial(_sweep_rows, axes=sweep.axes, swept=swept, reference=REFERENCE_MODE)
        )
        print(f"swept {len(swept)} cell(s) of {result.children} children (seed {sweep.seed}); wrote {args.csv}")
    else:
        print(
            f"sweep of {len(sweep.cells)} cell(s) × {sweep.children} children of {sweep.path}, seed {sweep.seed}: "
            f"{result.sessions} sessions in {result.wall_s:.0f} s, {result.sessions_per_s:.1f} sessions/s"
        )
        for c in swept:
            print("\n".join(_swept_lines(c, REFERENCE_MODE)), end="\n\n")
    if result.interrupted:
        print(
            f"nao-session: interrupted; every cell has the same {result.children} of {sweep.children} children "
            "(the report above is theirs)",
            file=sys.stderr,
        )
        return INTERRUPTED
    failed = {outcome for _, r in result.cells for outcome in r.outcomes()} - {"finished"}
    return 1 if failed else 0  # as simulate: a session that did not finish is not a result


def _delta_columns(reference: str) -> tuple[str, str]:
    return f"delta_cost_vs_{reference}", f"delta_cost_vs_{reference}_ci"


def _swept_row(c: SweptCell, row: Metrics, reference: str) -> dict[str, Any]:
    """A row of a cell: simulate's columns, then the paired Δ cost vs the reference mode."""
    paired = c.paired.get((row.mode, row.task))
    delta, ci = _delta_columns(reference)
    return {
        **row.as_dict(),
        delta: paired.difference if paired else None,
        ci: paired.ci if paired else None,
    }


def _swept_json(c: SweptCell, reference: str) -> dict[str, Any]:
    r = c.result
    return {
        **c.cell.values,
        "sessions": r.sessions,
        "outcomes": r.outcomes(),
        "assessed_equals_true": r.assessment_agreement(),
        "assessment_differs": c.assessment_differs,
        "metrics": [_swept_row(c, row, reference) for row in c.rows],
    }


def _swept_lines(c: SweptCell, reference: str) -> list[str]:
    r = c.result
    label = ", ".join(f"{axis} {value}" for axis, value in c.cell.values.items())
    agree = ", ".join(f"{f} {'—' if v is None else f'{100 * v:.1f}%'}" for f, v in r.assessment_agreement().items())
    lines = [
        f"cell {label}: {r.sessions} sessions",
        f"assessed feature = true profile: {agree}",
    ]
    if c.assessment_differs is not None:
        same = "yes" if c.assessment_differs == 0 else f"NO, {c.assessment_differs} children differ"
        lines.append(f"every child's assessment as in the first cell (common random numbers): {same}")
    deltas = []
    for row in c.rows:
        paired = c.paired.get((row.mode, row.task))
        if paired is None or paired.difference is None:
            deltas.append("—")
        else:
            ci = "" if paired.ci is None else f" ± {paired.ci:.1f}"
            deltas.append(f"{paired.difference:+.1f}{ci}")
    extra = [(f"Δ cost vs {reference} (paired)", deltas)] if c.paired else []
    return lines + format_table(c.rows, extra)


def _sweep_rows(handle: TextIO, axes: tuple[str, ...], swept: list[SweptCell], reference: str) -> None:
    writer = csv.DictWriter(handle, fieldnames=[*axes, *COLUMNS, *_delta_columns(reference)])
    writer.writeheader()
    for c in swept:
        writer.writerows({**c.cell.values, **_swept_row(c, row, reference)} for row in c.rows)
