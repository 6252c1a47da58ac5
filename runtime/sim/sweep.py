"""`nao-session sweep SWEEP.toml`: one simulation per cell of a grid of options.

```toml
[sweep]
scenario = "scenarios/storytelling.toml"   # relative to this file
children = 200                             # per cell
seed = 3                                   # every cell sees the same children (common random numbers)
child_model = "fitted.json"                # optional: simulate --child-model, for every cell

[grid]                                     # any subset of these; the grid is their product
modes = ["therapy,explore", "optimal,explore"]
profiles = ["uniform", "JATT=4,NAME=4"]
params = ["../runtime/planning/study.json", "fitted.json"]
```

A cell is exactly `simulate SCENARIO --children N --seed S` with the cell's `--modes`,
`--profiles` and `--params` (the same sessions of the same children). The cells run together on
one set of workers, interleaved a range of children at a time, so a sweep cut short still has
the same children in every cell (`run_sweep`).
Every cell is checked — the file's keys, each axis value, each combination (`--params` needs
mode optimal) — before any session runs. Paths are relative to the sweep file, as a scenario's
story is relative to the scenario.

Each cell's rows carry the metrics with their 95 % confidence intervals and the expected cost
(`runtime.analysis.metrics`), and, because every cell sees the same children, the **paired**
difference of each mode's expected cost from mode optimal's (`REFERENCE_MODE`) on the same
children: against the optimal row of the same task in the first cell (grid order) that has one
and the same `profiles` value. For it every cell keeps each child's counts (20 bytes and an
8-byte index per child, mode and task: ~1.1 MB for a 10,000-children cell of one mode, its two
tasks and their assessment); the cells' own intervals come from sums that do not grow with the
children. The same per-child counts check the common
random numbers: `assessment_differs` counts the children whose assessment phase (the same in
every mode) is not the one they had in the first cell with the same `profiles` — 0 when child i
really is the same child in every cell.
"""

from __future__ import annotations

import itertools
import math
import secrets
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pydantic import Field

from runtime.analysis.metrics import Metrics, PairedDifference, paired_cost_difference
from runtime.core.errors import UserError
from runtime.core.validation import Strict, file_at, read_toml, validate
from runtime.sim.batch import (
    PLANNED_MODES,
    Chunk,
    ChunkRunner,
    ProfileDistribution,
    Progress,
    SimulationResult,
    SimulationSpec,
    Tally,
    check_child_model,
    child_ranges,
    load_spec,
    local_runner,
    objective_of,
    parse_modes,
    parse_profiles,
    prepare,
    run_chunk,
)

AXES = ("modes", "profiles", "params")  # in this order in the output
REFERENCE_MODE = "optimal"  # the paired Δ cost is against this mode
ASSESS_MODE = "assess"  # the assessment phase's rows (the same in every mode)


class SweepSection(Strict):
    scenario: str
    children: int = Field(ge=1)
    seed: int | None = Field(default=None, ge=0)
    child_model: str | None = None


class GridSection(Strict):
    modes: list[str] | None = None
    profiles: list[str] | None = None
    params: list[str] | None = None


class SweepFile(Strict):
    sweep: SweepSection
    grid: GridSection


@dataclass(frozen=True)
class Cell:
    """One point of the grid: the axis values as written, and what simulate makes of them."""

    values: dict[str, str | None]  # axis -> value as written (only the grid's axes); params None: no optimal/adaptive
    spec: SimulationSpec
    profiles: ProfileDistribution


@dataclass(frozen=True)
class Sweep:
    path: Path
    children: int
    seed: int
    cells: tuple[Cell, ...]

    @property
    def axes(self) -> tuple[str, ...]:
        return tuple(axis for axis in AXES if axis in self.cells[0].values)


def load_sweep(path: Path, child_model: Path | None = None) -> Sweep:
    """The sweep file with every cell checked as `simulate` would check its options
    (`child_model`: `--child-model`, which replaces the file's)."""
    parsed = validate(SweepFile, read_toml(path), path)
    base = path.resolve().parent
    scenario = _file(base, parsed.sweep.scenario, path, "sweep.scenario")
    if child_model is None and parsed.sweep.child_model is not None:
        child_model = _file(base, parsed.sweep.child_model, path, "sweep.child_model")
        try:
            check_child_model(child_model)
        except UserError as exc:
            raise UserError(exc.format(), file=path, where="sweep.child_model") from None
    axes = {axis: values for axis in AXES if (values := getattr(parsed.grid, axis)) is not None}
    if not axes:
        raise UserError(f"the grid is empty: give at least one of {', '.join(AXES)}", file=path, where="grid")
    for axis, values in axes.items():
        if not values:
            raise UserError(
                "is an empty list: give at least one value, or leave the axis out", file=path, where=f"grid.{axis}"
            )
        meanings = [_meaning(axis, value, base) for value in values]
        for i, meaning in enumerate(meanings):
            if meaning in meanings[:i]:
                first = meanings.index(meaning)
                raise UserError(
                    f"{values[i]!r} is {values[first]!r} again (grid.{axis}[{first}]): the same cell twice",
                    file=path,
                    where=f"grid.{axis}[{i}]",
                )
    every = (
        _cell(path, base, scenario, child_model, dict(zip(axes, combo, strict=True)))
        for combo in itertools.product(*(list(enumerate(values)) for values in axes.values()))
    )
    cells = tuple({tuple(cell.values.items()): cell for cell in every}.values())  # the cells params do not change, once
    if "params" in axes and all(cell.values["params"] is None for cell in cells):
        raise UserError(
            "no cell plans with them (no cell has mode optimal or adaptive): add one to grid.modes, "
            "or leave params out",
            file=path,
            where="grid.params",
        )
    seed = secrets.randbits(32) if parsed.sweep.seed is None else parsed.sweep.seed  # one seed for every cell
    return Sweep(path, parsed.sweep.children, seed, cells)


def _meaning(axis: str, value: str, base: Path) -> object:
    """What simulate makes of an axis value (so "Therapy" and "therapy", or two spellings of one
    distribution, are one value); the text itself when simulate would refuse it (`_cell` says why)."""
    try:
        if axis == "modes":
            return parse_modes(value)
        if axis == "profiles":
            return sorted(parse_profiles(value).weights.items())
    except UserError:
        return value
    return file_at(base, value) or value  # params: the file (a missing one: `_cell` says so)


def _file(base: Path, relative: str, path: Path, where: str) -> Path:
    found = file_at(base, relative)
    if found is None:
        raise UserError(f"file not found: {base / relative}", file=path, where=where)
    return found


def _cell(path: Path, base: Path, scenario: Path, child_model: Path | None, picked: dict[str, tuple[int, str]]) -> Cell:
    values: dict[str, str | None] = {axis: value for axis, (_, value) in picked.items()}

    def place(axis: str) -> str:
        return f"grid.{axis}[{picked[axis][0]}]"

    def refused(axis: str, exc: UserError) -> UserError:
        return UserError(f"{values[axis]!r}: {exc.problem}", file=path, where=place(axis))

    try:
        modes = parse_modes(picked["modes"][1]) if "modes" in picked else None
    except UserError as exc:
        raise refused("modes", exc) from None
    try:
        profiles = parse_profiles(picked["profiles"][1] if "profiles" in picked else None)
    except UserError as exc:
        raise refused("profiles", exc) from None
    params = _file(base, picked["params"][1], path, place("params")) if "params" in picked else None
    spec = SimulationSpec(scenario=scenario, modes=modes, params=params, child_model=child_model)
    if params is not None and not PLANNED_MODES & set(_modes_of(SimulationSpec(scenario=scenario, modes=modes))):
        # --params plans modes optimal and adaptive only: this cell has no use for them (it runs once, "params" null)
        spec = SimulationSpec(scenario=scenario, modes=modes, child_model=child_model)
        values["params"] = None
    try:
        load_spec(spec)  # what simulate checks before a session runs: the scenario, --modes with --params
    except UserError as exc:
        cell = ", ".join(f"{axis} {value!r}" for axis, value in values.items())
        raise UserError(f"the cell {cell}: {exc.format()}", file=path, where="grid") from None
    return Cell(values, spec, profiles)


def _modes_of(spec: SimulationSpec) -> list[str]:
    return list(load_spec(spec).scenario.main.modes)


@dataclass
class SweepResult:
    cells: list[tuple[Cell, SimulationResult]]  # in the grid's order
    wall_s: float
    interrupted: bool  # then every cell holds the same children: those completed in every cell

    @property
    def sessions(self) -> int:
        return sum(result.sessions for _, result in self.cells)

    @property
    def children(self) -> int:
        """Children per cell (the same in every cell)."""
        return self.cells[0][1].sessions if self.cells else 0

    @property
    def sessions_per_s(self) -> float:
        return self.sessions / self.wall_s if self.wall_s > 0 else math.inf


def run_sweep(
    sweep: Sweep, *, jobs: int = 1, runner: ChunkRunner | None = None, progress: Progress | None = None
) -> SweepResult:
    """Every cell's simulation, on one set of workers, the cells interleaved children range by
    children range (`child_ranges`): cells 1..K of children 0-24, then of 25-49, and so on. A cell
    is still exactly `simulate` with its options (the same children; merging is exact in any
    order). Cut short (Ctrl-C, SIGTERM), every cell keeps only the ranges completed in every
    cell, so the cells stay comparable child for child."""
    n = sweep.children
    runner = runner or local_runner(jobs, n * len(sweep.cells))
    for cell in sweep.cells:  # every cell checked (and its planner warmed) before any worker starts
        prepare(cell.spec, n, sweep.seed)
    cells = sweep.cells
    work = (
        Chunk(cell.spec, cell.profiles, sweep.seed, children, keep=False, per_child=True, simulation=k)
        for children in child_ranges(n, runner.workers, len(cells))
        for k, cell in enumerate(cells)
    )
    tallies = [Tally() for _ in cells]  # as run_simulation's
    waiting: dict[int, dict[int, Tally]] = {}  # first child of a range -> cell -> its tally, until every cell has it
    started = time.perf_counter()
    interrupted = False
    try:
        for part in runner.map_unordered(run_chunk, work):
            parts = waiting.setdefault(part.first_child, {})
            parts[part.simulation] = part
            if len(parts) == len(cells):
                for k, cell_part in waiting.pop(part.first_child).items():
                    tallies[k].merge(cell_part)
            if progress is not None:
                progress(part.sessions)
    except KeyboardInterrupt:
        interrupted = True
    wall = time.perf_counter() - started
    results = [
        (cell, SimulationResult(tally, n, sweep.seed, runner.workers, wall, cell.profiles, interrupted))
        for cell, tally in zip(cells, tallies, strict=True)
    ]
    return SweepResult(results, wall, interrupted)


@dataclass(frozen=True)
class SweptCell:
    """A cell's rows with the sweep's cross-cell figures."""

    cell: Cell
    result: SimulationResult
    rows: list[Metrics]
    paired: dict[tuple[str, str], PairedDifference]  # (mode, task) -> Δ cost vs REFERENCE_MODE
    assessment_differs: int | None  # None: the first cell of its profiles (nothing to compare)


def swept_cells(done: Sequence[tuple[Cell, SimulationResult]]) -> list[SweptCell]:
    """Every completed cell's rows, paired differences and common-random-numbers check."""
    out = []
    for cell, result in done:
        objective = objective_of(cell.spec)
        same_children = [r for c, r in done if c.profiles.text == cell.profiles.text]
        paired: dict[tuple[str, str], PairedDifference] = {}
        for mode, task in result.metrics.cells():
            if mode in (REFERENCE_MODE, ASSESS_MODE):
                continue
            reference = next((r for r in same_children if (REFERENCE_MODE, task) in r.metrics.cells()), None)
            if reference is not None:
                paired[(mode, task)] = paired_cost_difference(
                    result.metrics.per_child((mode, task)),
                    reference.metrics.per_child((REFERENCE_MODE, task)),
                    task,
                    objective,
                )
        first = same_children[0]
        differs = None if first is result else _assessment_differs(result, first)
        out.append(SweptCell(cell, result, result.metrics.rows(objective), paired, differs))
    return out


def _assessment_differs(a: SimulationResult, b: SimulationResult) -> int:
    """Children in both whose assessment-phase counts differ between the two simulations (in
    either task: a child is counted once)."""
    differ: set[int] = set()
    for key in {k for k in a.metrics.cells() + b.metrics.cells() if k[0] == ASSESS_MODE}:
        left, right = a.metrics.per_child(key), b.metrics.per_child(key)
        differ |= {i for i in set(left) & set(right) if left[i] != right[i]}
    return len(differ)
