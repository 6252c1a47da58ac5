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
import os
import re
import secrets
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.analysis.metrics import MetricsTable
from runtime.core.errors import UserError
from runtime.core.events import FEATURE_OF_TASK, TASKS

if TYPE_CHECKING:
    import numpy as np

    from runtime.provider.program import StorytellingProgram
    from runtime.provider.scenario import Scenario

LEVELS = (1, 2, 3, 4)
MAIN_MODES = ("therapy", "explore", "optimal", "adaptive")
_INSTANCE_KEYS = ("task", "phase", "mode", "plan", "executed", "success_trial", "success_level", "skipped")
_CHUNK_MAX = 50  # sessions a worker runs per task: small enough that Ctrl-C waits ~2 s at most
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
    spec = (text or "uniform").strip()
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
    for pair in (p.strip() for p in value.split(",")):
        level_text, sep, weight_text = pair.partition(":")
        if not sep:
            raise UserError(f"{task}: expected LEVEL:PROBABILITY pairs, got {pair!r}", where=_WHERE)
        level = _level(task, level_text)
        try:
            weight = float(weight_text)
        except ValueError:
            raise UserError(
                f"{task}: the probability of level {level} is not a number: {weight_text.strip()!r}", where=_WHERE
            ) from None
        if not math.isfinite(weight) or weight < 0:
            raise UserError(f"{task}: probabilities must be numbers ≥ 0, got {weight_text.strip()!r}", where=_WHERE)
        raw[level] += weight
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


def parse_modes(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    modes = tuple(m.strip().lower() for m in text.split(",") if m.strip())
    bad = [m for m in modes if m not in MAIN_MODES]
    if not modes or bad:
        raise UserError(f"expected a comma-separated list of {', '.join(MAIN_MODES)}, got {text!r}", where="--modes")
    return modes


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
        if not spec.params.is_file():
            raise UserError("parameter file not found", file=spec.params, where="--params")
        if not {"optimal", "adaptive"} & set(main["modes"]):  # an option without effect is refused, not ignored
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
        console=False,
        record=spec.record is not None,
        log_dir=spec.record if spec.record is not None else Path("logs"),
    )
    result = execute(options)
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


def simulate_chunk(
    spec: SimulationSpec, profiles: ProfileDistribution, seed: int, indices: Sequence[int]
) -> list[ChildResult]:
    return [simulate_child(spec, profiles, seed, i) for i in indices]


def _worker_init() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the pool ends a worker with SIGTERM: no KeyboardInterrupt


def _chunks(n: int, jobs: int) -> Iterator[range]:
    size = max(1, min(_CHUNK_MAX, math.ceil(n / (jobs * 4))))
    for start in range(0, n, size):
        yield range(start, min(n, start + size))


# --- the whole simulation ---------------------------------------------------------------------


@dataclass
class SimulationResult:
    children: list[ChildResult]
    seed: int
    jobs: int
    wall_s: float
    profiles: ProfileDistribution
    metrics: MetricsTable = field(default_factory=MetricsTable)

    @property
    def sessions_per_s(self) -> float:
        return len(self.children) / self.wall_s if self.wall_s > 0 else math.inf

    def outcomes(self) -> dict[str, int]:
        return dict(Counter(c.outcome for c in self.children))

    def profile_counts(self) -> dict[str, dict[int, int]]:
        return {task: dict(sorted(Counter(c.profile[task] for c in self.children).items())) for task in TASKS}

    def assessment_agreement(self) -> dict[str, float | None]:
        """Share of sessions whose assessed feature equals the child's true profile, per feature."""
        out: dict[str, float | None] = {}
        for task, feature in FEATURE_OF_TASK.items():
            assessed = [
                (c.assessed[feature], c.profile[task]) for c in self.children if c.assessed and feature in c.assessed
            ]
            same = sum(found == true for found, true in assessed)
            out[feature] = same / len(assessed) if assessed else None
        return out


def run_simulation(
    spec: SimulationSpec, n: int, *, profiles: ProfileDistribution, seed: int | None = None, jobs: int = 1
) -> SimulationResult:
    """N whole sessions; `jobs` > 1 runs them in that many worker processes."""
    if n < 1:
        raise UserError("must be at least 1", where="--children")
    if jobs < 1:
        raise UserError("must be at least 1", where="--jobs")
    seed = secrets.randbits(32) if seed is None else seed
    load_spec(spec)  # check the scenario and its params (and warm this process) before any worker starts
    import runtime.session.run  # noqa: F401 - imported before forking, so workers start warm

    started = time.perf_counter()
    if jobs == 1 or n == 1:
        children = simulate_chunk(spec, profiles, seed, range(n))
    else:
        children = _in_processes(spec, profiles, seed, n, jobs)
    wall = time.perf_counter() - started
    children.sort(key=lambda c: c.index)
    result = SimulationResult(children, seed, jobs, wall, profiles)
    for child in children:
        result.metrics.add_all(child.instances)
    return result


def _in_processes(
    spec: SimulationSpec, profiles: ProfileDistribution, seed: int, n: int, jobs: int
) -> list[ChildResult]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    method = "fork" if "fork" in multiprocessing.get_all_start_methods() and os.name == "posix" else "spawn"
    children: list[ChildResult] = []
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context(method), initializer=_worker_init) as pool:
        futures = [pool.submit(simulate_chunk, spec, profiles, seed, chunk) for chunk in _chunks(n, jobs)]
        try:
            for future in futures:
                children.extend(future.result())
        except BaseException:
            for future in futures:
                future.cancel()
            raise
    return children
