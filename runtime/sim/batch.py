"""Many whole sessions in virtual time with simulated children (`nao-session simulate`).

Every simulated session is a real session: `runtime.cli.session_commands.execute` with
`SessionOptions(wizard="simulated", clock="virtual", robot="fake")` — the same runner, bus,
fake robot and screens as `nao-session run`, only with no log unless asked (`record`). What
differs between children is drawn from the seed:

* child i's true profile (the simulated child's response model, `runtime.provider.simulated_child`)
  from the profile distribution, and its session seed, both from
  `SeedSequence(seed, spawn_key=(i,))` alone — so the results do not depend on `jobs` or on
  how the children are split between processes;
* its participant number i + 1, which drives the study's counterbalancing (first screen,
  first mode).

Profile distributions (`--profiles`), per task, tasks separated by `,` or `;`:

* `uniform` — levels 1-4 equally likely (the default for a task that is not named);
* `JATT=2` — always level 2;
* `JATT=1:0.5,2:0.3,3:0.2` — level:probability pairs (they must add up to 1; levels left out
  have probability 0).

e.g. `uniform`, `JATT=2,NAME=3`, `JATT=1:0.5,2:0.5;NAME=uniform`.
"""

from __future__ import annotations

import functools
import math
import re
import secrets
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from runtime.analysis.metrics import MetricsTable, Objective
from runtime.core.errors import UserError
from runtime.core.events import FEATURE_OF_TASK, TASKS
from runtime.core.paths import is_file
from runtime.sim.workers import signals_held

if TYPE_CHECKING:
    import numpy as np

    from runtime.provider.program import StorytellingProgram
    from runtime.provider.scenario import Scenario

LEVELS = (1, 2, 3, 4)
MAIN_MODES = ("therapy", "explore", "optimal", "adaptive")
PLANNED_MODES = frozenset({"optimal", "adaptive"})  # the modes that plan with --params
_INSTANCE_KEYS = ("task", "phase", "mode", "plan", "executed", "success_trial", "success_level", "skipped")
CHUNK_MAX = 25  # sessions per chunk: Ctrl-C reports more, a killed worker loses less, the overhead is small
_TASK_SPLIT = re.compile(r"[,;]\s*(?=[A-Za-z_]+\s*=)")


# --- profile distributions ---------------------------------------------------------------------


@dataclass(frozen=True)
class ProfileDistribution:
    """Per task, the probability of each true profile level 1-4."""

    weights: dict[str, tuple[float, ...]]  # task -> probabilities of LEVELS
    text: str = "uniform"

    def draw(self, rng: np.random.Generator) -> dict[str, int]:
        return {task: int(rng.choice(LEVELS, p=self.weights[task])) for task in TASKS}


_UNIFORM = tuple(1.0 / len(LEVELS) for _ in LEVELS)
_WHERE = "--profiles"
PROBABILITY_TOLERANCE = 1e-6


def parse_profiles(text: str | None) -> ProfileDistribution:
    """`uniform`, `JATT=2,NAME=3`, `JATT=1:0.5,2:0.5;NAME=uniform` (see the module docstring)."""
    spec = "uniform" if text is None else text.strip()
    if not spec:
        raise UserError("is empty: give uniform, or TASK=SPEC items such as JATT=2,NAME=3", where=_WHERE)
    weights = dict.fromkeys(TASKS, _UNIFORM)
    if spec.lower() == "uniform":
        return ProfileDistribution(weights, "uniform")
    seen: set[str] = set()
    for item in filter(None, (part.strip() for part in _TASK_SPLIT.split(spec))):
        task, sep, value = item.partition("=")
        task = task.strip().upper()
        if not sep or task not in TASKS:
            raise UserError(
                f"expected TASK=SPEC items with TASK in {', '.join(TASKS)} (or 'uniform'), got {item!r}", where=_WHERE
            )
        if task in seen:
            raise UserError(f"{task} is given twice", where=_WHERE)
        seen.add(task)
        weights[task] = _task_weights(task, value.strip())
    return ProfileDistribution(weights, spec)


def _task_weights(task: str, value: str) -> tuple[float, ...]:
    if value.lower() == "uniform":
        return _UNIFORM
    if ":" not in value:
        return tuple(1.0 if level == _level(task, value) else 0.0 for level in LEVELS)
    raw = dict.fromkeys(LEVELS, 0.0)
    given: set[int] = set()
    for pair in (p.strip() for p in value.split(",")):
        level_text, sep, weight_text = pair.partition(":")
        if not sep:
            raise UserError(f"{task}: expected LEVEL:PROBABILITY pairs, got {pair!r}", where=_WHERE)
        level = _level(task, level_text)
        if level in given:
            raise UserError(f"{task}: level {level} is given twice (in {value!r})", where=_WHERE)
        given.add(level)
        try:
            weight = float(weight_text)
        except ValueError:
            raise UserError(
                f"{task}: the probability of level {level} is not a number: {weight_text.strip()!r}", where=_WHERE
            ) from None
        if not math.isfinite(weight) or weight < 0:
            raise UserError(f"{task}: probabilities must be numbers ≥ 0, got {weight_text.strip()!r}", where=_WHERE)
        raw[level] = weight
    total = sum(raw.values())
    if abs(total - 1.0) > PROBABILITY_TOLERANCE:
        raise UserError(
            f"{task}: the probabilities of the levels must add up to 1, but they add up to {total:.6g} (in {value!r})",
            where=_WHERE,
        )
    return tuple(raw[level] / total for level in LEVELS)


def _level(task: str, text: str) -> int:
    text = text.strip()
    if not text.isdigit() or int(text) not in LEVELS:
        raise UserError(f"{task}: a profile level is 1, 2, 3 or 4, got {text!r}", where=_WHERE)
    return int(text)


# --- the scenario with the command line's overrides ----------------------------------------


@dataclass(frozen=True)
class SimulationSpec:
    """Everything a worker process needs to rebuild the scenario (it is small and picklable)."""

    scenario: Path
    modes: tuple[str, ...] | None = None
    params: Path | None = None
    record: Path | None = None
    child_model: Path | None = None  # the simulated child's response model (a `fit` parameter file)


def parse_modes(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    modes = tuple(m.strip().lower() for m in text.split(",") if m.strip())
    bad = [m for m in modes if m not in MAIN_MODES]
    if not modes or bad:
        raise UserError(f"expected a comma-separated list of {', '.join(MAIN_MODES)}, got {text!r}", where="--modes")
    return modes  # a mode given twice runs twice, as in a scenario's [main] modes


@functools.lru_cache(maxsize=4)
def load_spec(spec: SimulationSpec) -> StorytellingProgram:
    """The scenario with `--modes` and `--params` applied (loaded once per process), its `[main]
    params` checked (and planned with, warming the planner) as `load_scenario` checks the file's."""
    from runtime.provider.program import StorytellingProgram
    from runtime.scenarios import load_scenario

    loaded = load_scenario(spec.scenario)
    if not isinstance(loaded, StorytellingProgram):
        raise UserError("simulate runs storytelling scenarios (this one is a receiver scenario)", file=spec.scenario)
    if spec.modes is None and spec.params is None:
        return loaded
    return loaded.with_scenario(_with_main(loaded, spec))


def _with_main(loaded: StorytellingProgram, spec: SimulationSpec) -> Scenario:
    from pydantic import ValidationError

    from runtime.core.validation import describe_errors
    from runtime.provider.scenario import Main

    main = loaded.scenario.main.model_dump()
    if spec.modes is not None:
        main["modes"] = list(spec.modes)
        if main["first_mode"] not in spec.modes:
            main["first_mode"] = "counterbalanced"
    if spec.params is not None:
        if not is_file(spec.params):
            raise UserError("parameter file not found", file=spec.params, where="--params")
        if not PLANNED_MODES & set(main["modes"]):  # an option without effect is refused, not ignored
            raise UserError(
                f"no mode of this simulation plans with it (modes {', '.join(main['modes'])}): "
                "add optimal or adaptive to --modes, or leave --params out",
                where="--params",
            )
        main["params"] = str(spec.params.resolve())
    try:
        new_main = Main.model_validate(main)
    except ValidationError as exc:  # what the options made of the scenario's [main]
        problems = [(f"main.{place}", text) for place, text in describe_errors(Main, exc)]
        (where, problem), *others = problems
        raise UserError(f"{where}: {problem}", where="--modes", also=others) from None
    return loaded.scenario.model_copy(update={"main": new_main})


@functools.lru_cache(maxsize=4)
def objective_of(spec: SimulationSpec) -> Objective:
    """The costs and R the simulation's robot plans with (`[main] params` or `--params`, default
    table 3.2 and R = 950; `[main] reward` overrides R): the expected cost is measured with them,
    in every mode (therapy and explore do not plan, but their actions cost the same)."""
    from runtime.planning import oassistme as planning

    program = load_spec(spec)
    main = program.scenario.main
    params = planning.load_params(program.resolve(main.params) if main.params else None)
    reward = main.reward if main.reward is not None else params.reward
    return Objective({task: tuple(params.task(task).costs) for task in TASKS}, reward)


def check_child_model(path: Path) -> Path:
    """`--child-model FILE`: a parameter file with a model for every task (checked before any
    session); the file, resolved."""
    from runtime.provider.simulated_child import load_child_model

    path = path.resolve()
    if not is_file(path):
        raise UserError("file not found", file=path, where="--child-model")
    try:
        load_child_model(path)
    except UserError as exc:
        raise UserError(exc.problem, file=exc.file or path, where=exc.where or "--child-model") from None
    return path


# --- one child, a chunk of children -------------------------------------------------------


def child_seeds(seed: int, index: int) -> tuple[np.random.Generator, int]:
    """Child `index`'s profile generator and session seed, from (seed, index) alone."""
    import numpy as np

    profile_seq, session_seq = np.random.SeedSequence(seed, spawn_key=(index,)).spawn(2)
    return np.random.default_rng(profile_seq), int(session_seq.generate_state(1)[0])


@dataclass
class ChildResult:
    index: int
    profile: dict[str, int]
    assessed: dict[str, int] | None
    outcome: str
    session_s: float
    instances: list[dict[str, Any]]
    log_path: str | None = None


def simulate_child(spec: SimulationSpec, profiles: ProfileDistribution, seed: int, index: int) -> ChildResult:
    from runtime.session.contracts import SessionOptions
    from runtime.session.run import execute

    rng, session_seed = child_seeds(seed, index)
    profile = profiles.draw(rng)
    options = SessionOptions(
        program=load_spec(spec),
        wizard="simulated",
        sim_child=profile,
        participant=index + 1,
        seed=session_seed,
        clock="virtual",
        child_model=spec.child_model,
        console=False,
        record=spec.record is not None,
        log_dir=spec.record if spec.record is not None else Path("logs"),
    )
    result = execute(options)
    if result.outcome == "interrupted":  # Ctrl-C/SIGTERM reached the session (--jobs 1): the batch stops too
        raise KeyboardInterrupt
    facts = result.facts
    assessed: dict[str, int] | None = None
    if facts.profile and facts.profile.get("assessed", True):
        assessed = {k: int(facts.profile[k]) for k in ("RJA", "RNA") if k in facts.profile}
    instances = [{k: inst[k] for k in _INSTANCE_KEYS if k in inst} for inst in facts.instances]
    return ChildResult(
        index,
        profile,
        assessed,
        result.outcome,
        result.session_s,
        instances,
        str(result.log_path) if result.log_path else None,
    )


# --- chunks of children, reduced as they come in --------------------------------------------


@dataclass(frozen=True)
class Chunk:
    """Children `indices` of one simulation: what a worker (a process, a Dask worker) is sent."""

    spec: SimulationSpec
    profiles: ProfileDistribution
    seed: int
    indices: range
    keep: bool = False  # send every ChildResult back too (the library's callers, tests); else only counts
    per_child: bool = False  # keep each child's metric counts (for paired differences between simulations)
    simulation: int = 0  # which of several simulations run together (a sweep's cell) the chunk is of


@dataclass
class Tally:
    """What a simulation reports, reduced from its sessions: integer counts only, so merging
    chunks in any order gives exactly the same numbers (and the client's memory does not grow
    with the number of children unless `keep` asks for every child)."""

    sessions: int = 0
    metrics: MetricsTable = field(default_factory=MetricsTable)
    outcomes: Counter[str] = field(default_factory=Counter)
    profiles: dict[str, Counter[int]] = field(default_factory=lambda: {task: Counter() for task in TASKS})
    agreement: dict[str, list[int]] = field(default_factory=lambda: {f: [0, 0] for f in FEATURE_OF_TASK.values()})
    logs: list[str] = field(default_factory=list)
    children: list[ChildResult] = field(default_factory=list)
    # a chunk's own tally says which chunk it is (its simulation and first child): not merged
    simulation: int = 0
    first_child: int = 0

    def add(self, child: ChildResult, *, keep: bool) -> None:
        self.sessions += 1
        self.metrics.add_all(child.instances, child=child.index)
        self.outcomes[child.outcome] += 1
        for task, feature in FEATURE_OF_TASK.items():
            self.profiles[task][child.profile[task]] += 1
            if child.assessed and feature in child.assessed:
                self.agreement[feature][0] += child.assessed[feature] == child.profile[task]
                self.agreement[feature][1] += 1
        if child.log_path:
            self.logs.append(child.log_path)
        if keep:
            self.children.append(child)

    def merge(self, other: Tally) -> None:
        self.sessions += other.sessions
        self.metrics.merge(other.metrics)
        self.outcomes.update(other.outcomes)
        for task, counts in other.profiles.items():
            self.profiles[task].update(counts)
        for feature, (same, total) in other.agreement.items():
            self.agreement[feature][0] += same
            self.agreement[feature][1] += total
        self.logs.extend(other.logs)
        self.children.extend(other.children)


def run_chunk(chunk: Chunk) -> Tally:
    """A worker's job: the chunk's sessions, reduced to a Tally."""
    tally = Tally(
        metrics=MetricsTable(per_child=chunk.per_child), simulation=chunk.simulation, first_child=chunk.indices.start
    )
    for i in chunk.indices:
        tally.add(simulate_child(chunk.spec, chunk.profiles, chunk.seed, i), keep=chunk.keep)
    return tally


def chunks(
    spec: SimulationSpec,
    profiles: ProfileDistribution,
    seed: int,
    n: int,
    workers: int,
    *,
    keep: bool,
    per_child: bool = False,
) -> Iterator[Chunk]:
    """Children 0..n-1 in chunks of at most `CHUNK_MAX` children (so Ctrl-C and a killed worker
    lose little), each about a quarter of a worker's share of the children still left, down to one
    child at the end: with equal chunks a worker was still in its last one, up to half a second,
    while the others had nothing left to do."""
    for children in child_ranges(n, workers):
        yield Chunk(spec, profiles, seed, children, keep, per_child)


def child_ranges(n: int, workers: int, simulations: int = 1) -> Iterator[range]:
    """Children 0..n-1 in consecutive ranges of at most `CHUNK_MAX`, each about a quarter of a
    worker's share of the sessions still left (`simulations` sessions per child: a sweep's cells)."""
    start = 0
    while start < n:
        size = max(1, min(CHUNK_MAX, math.ceil((n - start) * simulations / (workers * 4))))
        yield range(start, min(n, start + size))
        start += size


class ChunkRunner(Protocol):
    """Where chunks run: this process, local worker processes (`runtime.sim.workers`), a Dask
    cluster (`runtime.sim.cluster`)."""

    @property
    def workers(self) -> int: ...

    def map_unordered(self, work: Callable[[Chunk], Tally], items: Iterable[Chunk]) -> Iterator[Tally]:
        """`work(item)` for each item, each result as it completes (in any order)."""
        ...


class InProcess:
    """`--jobs 1`: every session in this process, one after the other.

    Ctrl-C and SIGTERM are held while a chunk runs and act between chunks (a chunk is under a
    second): a KeyboardInterrupt raised at any bytecode of a virtual session's event loop could
    kill one of its tasks mid-step, and the session would then wait for a part that is gone."""

    workers = 1

    def map_unordered(self, work: Callable[[Chunk], Tally], items: Iterable[Chunk]) -> Iterator[Tally]:
        for item in items:
            with signals_held() as received:
                tally = work(item)
            yield tally
            if received:
                raise KeyboardInterrupt


# --- the whole simulation ---------------------------------------------------------------------


@dataclass
class SimulationResult:
    tally: Tally
    requested: int
    seed: int
    jobs: int
    wall_s: float
    profiles: ProfileDistribution
    interrupted: bool = False

    @property
    def metrics(self) -> MetricsTable:
        return self.tally.metrics

    @property
    def children(self) -> list[ChildResult]:
        """Every child (when run with `keep`), in child order."""
        return sorted(self.tally.children, key=lambda c: c.index)

    @property
    def sessions(self) -> int:
        return self.tally.sessions

    @property
    def logs(self) -> list[str]:
        return sorted(self.tally.logs)

    @property
    def sessions_per_s(self) -> float:
        return self.tally.sessions / self.wall_s if self.wall_s > 0 else math.inf

    def outcomes(self) -> dict[str, int]:
        return dict(self.tally.outcomes)

    def profile_counts(self) -> dict[str, dict[int, int]]:
        return {task: dict(sorted(counts.items())) for task, counts in self.tally.profiles.items()}

    def assessment_agreement(self) -> dict[str, float | None]:
        """Share of sessions whose assessed feature equals the child's true profile, per feature."""
        return {f: same / total if total else None for f, (same, total) in self.tally.agreement.items()}


Progress = Callable[[int], None]  # called with the number of sessions a chunk just completed


def prepare(spec: SimulationSpec, n: int, seed: int | None) -> int:
    """Check the options and the scenario before any worker starts; the seed to use."""
    if n < 1:
        raise UserError("must be at least 1", where="--children")
    load_spec(spec).prepare_sessions()  # check the scenario and its params before any worker starts
    objective_of(spec)  # the report's (cached); before forking, so the workers inherit the planner's code
    _import_session_code()
    return secrets.randbits(32) if seed is None else seed


def _import_session_code() -> None:
    """Import what a simulated session imports on its first use, before the workers are forked:
    each of them would otherwise import it again at its first session (50-60 ms each)."""
    import numpy.random  # noqa: F401 - numpy imports it at its first use (the children's seeds)

    import runtime.provider.simulated_child
    import runtime.robots.fake
    import runtime.session.run  # noqa: F401


def local_runner(jobs: int, n: int) -> ChunkRunner:
    """This process for one job (or one child), else `jobs` local worker processes."""
    if jobs < 1:
        raise UserError("must be at least 1", where="--jobs")
    from runtime.sim.workers import LocalProcesses

    return InProcess() if jobs == 1 or n == 1 else LocalProcesses(jobs)


def run_simulation(
    spec: SimulationSpec,
    n: int,
    *,
    profiles: ProfileDistribution,
    seed: int | None = None,
    jobs: int = 1,
    runner: ChunkRunner | None = None,
    keep: bool = True,
    per_child: bool = False,
    progress: Progress | None = None,
) -> SimulationResult:
    """N whole sessions; `jobs` > 1 runs them in that many local worker processes, `runner` on
    any ChunkRunner (a Dask cluster). Ctrl-C/SIGTERM stop the workers; the result then holds the
    chunks completed so far (`interrupted`). `per_child`: the metrics keep each child's counts
    (`MetricsTable.per_child`, for paired differences between simulations of the same children)."""
    runner = runner or local_runner(jobs, n)
    seed = prepare(spec, n, seed)
    tally = Tally()
    started = time.perf_counter()
    interrupted = False
    try:
        work = chunks(spec, profiles, seed, n, runner.workers, keep=keep, per_child=per_child)
        for part in runner.map_unordered(run_chunk, work):
            tally.merge(part)
            if progress is not None:
                progress(part.sessions)
    except KeyboardInterrupt:
        interrupted = True
    wall = time.perf_counter() - started
    return SimulationResult(tally, n, seed, runner.workers, wall, profiles, interrupted)
