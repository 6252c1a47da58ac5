"""ADOS-Sim itself (thesis §4.4, fig. 4.8): from a child's descriptors to the behaviours observed
in each of the ten ADOS tasks.

    descriptors (age 2–14, severity 1–10, language none|some)
      → the total-score range of the severity conversion table (`ados_items.SeverityTable`)
      → one total drawn uniformly in that range
      → DB-MMS (`dbmms.db_mms`): a feature vector whose algorithm total (table 4.2) equals it
      → per task of table 4.1: GBS (`gbs.gbs`) over the behaviour database restricted to the
        task's relevant features (table 4.3) → one behaviour per relevant feature, pairwise compatible

The data: `ados_tasks.toml` (tables 4.1 and 4.3) and `behaviour_database.toml` (our own
sentences, see its header); a clinic may pass its own behaviour file, checked on load by
`load_behaviour_database` (coverage, channel vectors, and an exhaustive check that every task has
a compatible choice for every feature vector). `Simulator` holds everything a run needs,
computed once (the mean mapping parameters take ~0.1 s), so one simulation costs milliseconds.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from runtime.adossim import ados_items as ados
from runtime.adossim import dbmms
from runtime.adossim.gbs import WORLDS, check_channels, covers, gbs, worlds_of
from runtime.core.errors import UserError

AGE_RANGE = (2, 14)  # years, ADOS Module 1 (§4.1.1 "Descriptors")
SEVERITY_RANGE = (1, 10)
VALUES = (0, 1, 2)  # the 0–2 scale the algorithm sums (§4.1.3)
MAX_PER_VALUE = 8  # §4.3.1: one to eight behaviours per (feature, value)
SPEECH_NAMES = {"none": "No words", "some": "Some words"}
DEFAULT_MODEL_NAME = "default_model_SYNTHETIC.json"
BEHAVIOURS_NAME = "behaviour_database.toml"
TASKS_NAME = "ados_tasks.toml"
FIRST_BATCH = 2048  # DB-MMS draws for one vector: every single total is ≥ 0.4 % likely (docs/profiles.md)


def _packaged(name: str) -> Path:
    return Path(str(files("runtime.adossim") / name))


def default_model_path() -> Path:
    """The shipped model: fitted on examples/synthetic_clinic.csv — SYNTHETIC data, no real child."""
    return _packaged(DEFAULT_MODEL_NAME)


def default_behaviours_path() -> Path:
    return _packaged(BEHAVIOURS_NAME)


# =========================================================================== tables 4.1 and 4.3


@dataclass(frozen=True)
class Task:
    """One ADOS Module 1 task: table 4.1's name, label and description, table 4.3's relevant features."""

    name: str
    label: str
    description: str
    relevant: tuple[str, ...]


def load_tasks() -> tuple[Task, ...]:
    """The ten tasks, in table 4.1's order (shipped data; `tests/test_adossim.py` checks it)."""
    data = tomllib.loads(_packaged(TASKS_NAME).read_text(encoding="utf-8"))
    return tuple(Task(t["name"], t["label"], t["description"], tuple(t["relevant"])) for t in data["task"])


# =========================================================================== the behaviour database


@dataclass(frozen=True)
class Behaviour:
    """b(feature, value)_i of §4.3.1: an English sentence and its behavioural-channel vector."""

    id: str
    feature: str
    value: int
    text: str
    channels: str


@dataclass(frozen=True)
class BehaviourDatabase:
    source: str
    behaviours: tuple[Behaviour, ...]

    @cached_property
    def _by_value(self) -> dict[tuple[str, int], list[Behaviour]]:
        out: dict[tuple[str, int], list[Behaviour]] = {}
        for b in self.behaviours:
            out.setdefault((b.feature, b.value), []).append(b)
        return out

    def candidates(self, feature: str, value: int) -> list[Behaviour]:
        return list(self._by_value.get((feature, value), []))


def _read_behaviours(data: Mapping[str, Any]) -> tuple[list[Behaviour], list[tuple[str, str]]]:
    """Every well-formed behaviour of the file, and (where, problem) for everything else."""
    problems: list[tuple[str, str]] = []
    behaviours: list[Behaviour] = []
    scoring = ados.algorithm_items(ados.UNION)
    for label, table in data.items():
        if label not in scoring:
            problems.append((label, f"not a feature of table 4.2 (the features are {', '.join(scoring)})"))
            continue
        if not isinstance(table, dict):
            problems.append((label, "must be a table of values 0, 1, 2"))
            continue
        for key, entries in table.items():
            if key not in {str(v) for v in VALUES}:
                problems.append((f"{label}.{key}", "values are 0, 1 and 2 (the algorithm's scale)"))
                continue
            behaviours.extend(_read_value(label, int(key), entries, problems))
    for label in scoring:
        for value in VALUES:
            n = sum(1 for b in behaviours if b.feature == label and b.value == value)
            if label in data and isinstance(data[label], dict) and str(value) in data[label]:
                if not 1 <= n <= MAX_PER_VALUE and not any(w.startswith(f"{label}.{value}") for w, _ in problems):
                    problems.append((f"{label}.{value}", f"needs 1 to {MAX_PER_VALUE} behaviours, not {n}"))
            else:
                problems.append((f"{label}.{value}", "missing: every task that has this feature can need it"))
    return behaviours, problems


def _read_value(label: str, value: int, entries: Any, problems: list[tuple[str, str]]) -> Iterator[Behaviour]:
    where = f"{label}.{value}"
    if not isinstance(entries, list):
        problems.append((where, 'must be a list of { text = "...", channels = "xxpx" }'))
        return
    for i, entry in enumerate(entries, start=1):
        at = f"{where}[{i}]"
        if not isinstance(entry, dict) or set(entry) != {"text", "channels"}:
            problems.append((at, "needs exactly the keys text and channels"))
            continue
        text, channels = entry["text"], entry["channels"]
        if not isinstance(text, str) or not text.strip():
            problems.append((f"{at}.text", "must be a sentence"))
            continue
        try:
            check_channels(channels if isinstance(channels, str) else repr(channels))
        except ValueError as exc:
            problems.append((f"{at}.channels", str(exc)))
            continue
        yield Behaviour(f"{label}{value}-{i}", label, value, " ".join(text.split()), channels)


def uncovered_vectors(db: BehaviourDatabase, tasks: Sequence[Task]) -> list[tuple[Task, dict[str, int]]]:
    """Every task with a feature assignment for which no pairwise compatible choice exists.

    Exhaustive over the 3^k assignments of each task, pruned: a choice exists exactly when some
    world (a letter a, p or n per channel, see `gbs.worlds_of`) fits one behaviour of every
    (feature, value), so the assignment's world sets must intersect. A depth-first walk carries
    that intersection and stops a branch as soon as it is known to be fine for every completion.
    The assignments reported are reduced to the features that conflict (for the error message).
    """
    everything = (1 << len(WORLDS)) - 1
    worlds = {
        (f, v): _union(worlds_of(b.channels) for b in db.candidates(f, v))
        for f in ados.algorithm_items(ados.UNION)
        for v in VALUES
    }
    failures: list[tuple[Task, dict[str, int]]] = []
    for task in tasks:
        fine: set[tuple[int, int]] = set()
        found = _first_uncovered(task.relevant, 0, everything, {}, worlds, fine)
        if found is not None:
            failures.append((task, _reduced(found, worlds)))
    return failures


def _union(masks: Iterator[int]) -> int:
    out = 0
    for m in masks:
        out |= m
    return out


def _first_uncovered(
    features: Sequence[str],
    depth: int,
    allowed: int,
    chosen: dict[str, int],
    worlds: Mapping[tuple[str, int], int],
    fine: set[tuple[int, int]],
) -> dict[str, int] | None:
    if depth == len(features) or (depth, allowed) in fine:
        return None
    feature = features[depth]
    for value in VALUES:
        rest = allowed & worlds[feature, value]
        assignment = {**chosen, feature: value}
        if rest == 0:
            return assignment
        found = _first_uncovered(features, depth + 1, rest, assignment, worlds, fine)
        if found is not None:
            return found
    fine.add((depth, allowed))  # the outcome depends only on (depth, allowed), not on the values chosen
    return None


def _reduced(assignment: dict[str, int], worlds: Mapping[tuple[str, int], int]) -> dict[str, int]:
    """Drop features from a failing assignment while what is left still has no compatible choice."""
    kept = dict(assignment)
    for feature in list(assignment):
        trial = {f: v for f, v in kept.items() if f != feature}
        mask = (1 << len(WORLDS)) - 1
        for f, v in trial.items():
            mask &= worlds[f, v]
        if trial and mask == 0:
            kept = trial
    return kept


def load_behaviour_database(path: str | Path | None = None, tasks: Sequence[Task] | None = None) -> BehaviourDatabase:
    """Read and check a behaviour file (the shipped one by default); every problem is named."""
    path = Path(path) if path is not None else default_behaviours_path()
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"cannot read the behaviour file: {exc.strerror or exc}", file=path) from None
    except UnicodeDecodeError:
        raise UserError("not a UTF-8 text file", file=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"not valid TOML ({exc})", file=path) from None
    behaviours, problems = _read_behaviours(data)
    if problems:
        (where, problem), *also = problems
        raise UserError(problem, file=path, where=where, also=also)
    db = BehaviourDatabase(str(path), tuple(behaviours))
    failures = uncovered_vectors(db, tasks if tasks is not None else load_tasks())
    if failures:
        (task, vector), *rest = failures
        raise UserError(
            _uncovered_problem(task, vector),
            file=path,
            where=f"task {task.label}",
            also=[(f"task {t.label}", _uncovered_problem(t, v)) for t, v in rest],
        )
    return db


def _uncovered_problem(task: Task, vector: Mapping[str, int]) -> str:
    values = ", ".join(f"{f}={v}" for f, v in vector.items())
    return (
        f"no pairwise compatible choice of behaviours for {task.name} when {values} "
        f"(give one of these (feature, value) pairs a behaviour that leaves the clashing channel x)"
    )


# =========================================================================== the model and the pipeline


def scoring_model(path: str | Path | None = None) -> tuple[dbmms.ProfileModel, str]:
    """The model restricted to the 16 features of table 4.2, and the file it came from.

    Mean mapping is pairwise (thresholds per feature, one latent correlation per pair), so the
    16-feature model gives those 16 features the same joint law as the full one — and costs a
    third of the time to prepare.
    """
    source = Path(path) if path is not None else default_model_path()
    model = dbmms.load_model(source)
    needed = ados.algorithm_items(ados.UNION)
    missing = [f for f in needed if f not in model.labels]
    if missing:
        raise UserError(
            f"the model lacks {', '.join(missing)}, which the scoring algorithm (table 4.2) needs", file=source
        )
    keep = [model.index(f) for f in model.labels if f in needed]
    sub = dbmms.ProfileModel(
        tuple(model.labels[j] for j in keep),
        tuple(model.marginals[j] for j in keep),
        model.correlation[np.ix_(keep, keep)],
        model.spearman[np.ix_(keep, keep)],
        model.n_children,
        tuple(f for f in model.constant if f in needed),
        model.preprocessing,
        model.source,
        model.synthetic,
    )
    return sub, str(source)


@dataclass(frozen=True)
class ObservedBehaviour:
    feature: str
    value: int
    text: str
    channels: str
    id: str

    def as_json(self) -> dict[str, Any]:
        return {"feature": self.feature, "value": self.value, "text": self.text, "channels": self.channels}


@dataclass(frozen=True)
class TaskObservation:
    task: Task
    behaviours: tuple[ObservedBehaviour, ...]

    def as_json(self) -> dict[str, Any]:
        return {
            "task": self.task.name,
            "label": self.task.label,
            "behaviours": [b.as_json() for b in self.behaviours],
        }


@dataclass(frozen=True)
class Simulation:
    age: float
    severity: int
    language: str
    total: int
    total_range: tuple[int, int]
    features: dict[str, int]  # the 16 of table 4.2, 0–2
    tasks: tuple[TaskObservation, ...]
    model: dict[str, Any]
    conversion: dict[str, Any]

    def as_json(self) -> dict[str, Any]:
        return {
            "total": self.total,
            "total_range": list(self.total_range),
            "language": self.language,
            "features": dict(self.features),
            "tasks": [t.as_json() for t in self.tasks],
            "model": self.model,
            "conversion": self.conversion,
        }


def check_descriptors(age: float, severity: int, language: str) -> None:
    """The descriptors of §4.1.1: age 2–14 years, severity 1–10, language ability none or some."""
    lo, hi = AGE_RANGE
    if not (isinstance(age, (int, float)) and math.isfinite(age) and lo <= age <= hi):
        raise UserError(f"age must be {lo}–{hi} years (ADOS Module 1), not {age:g}", where="age")
    s_lo, s_hi = SEVERITY_RANGE
    if isinstance(severity, bool) or not isinstance(severity, int) or not s_lo <= severity <= s_hi:
        raise UserError(f"severity must be a whole number {s_lo}–{s_hi}, not {severity}", where="severity")
    if language not in ados.LANGUAGES:
        raise UserError(f"speech must be none or some, not {language!r}", where="speech")


class Simulator:
    """Everything one ADOS-Sim run needs, prepared once: model and its mean mapping parameters,
    conversion table, behaviour database, tasks."""

    def __init__(
        self,
        model_path: str | Path | None = None,
        conversion_path: str | Path | None = None,
        behaviours_path: str | Path | None = None,
    ) -> None:
        self.tasks = load_tasks()
        self.database = load_behaviour_database(behaviours_path, self.tasks)
        conversion = Path(conversion_path) if conversion_path is not None else ados.illustrative_severity_table_path()
        self.table = ados.load_severity_table(conversion)
        self.model, model_source = scoring_model(model_path)
        self.params = dbmms.mean_mapping_params(
            self.model.correlation, self.model.marginals_for("uniform"), self.model.labels
        )
        self.model_note: dict[str, Any] = {
            "file": model_source if model_path is not None else "default",
            "fitted_on": self.model.source,
            "synthetic": self.model.synthetic,
            **({"label": dbmms.SYNTHETIC_LABEL} if self.model.synthetic else {}),
        }
        illustrative = conversion_path is None or "illustrative" in conversion.name.lower()
        self.conversion_note: dict[str, Any] = {
            "file": str(conversion) if conversion_path is not None else "default",
            "illustrative": illustrative,
            **({"label": "ILLUSTRATIVE numbers, not the published calibrated table"} if illustrative else {}),
        }

    def simulate(self, age: float, severity: int, language: str, rng: np.random.Generator) -> Simulation:
        check_descriptors(age, severity, language)
        lo, hi = self.table.total_range(severity, age, language)
        total = int(rng.integers(lo, hi + 1))
        psi = dbmms.TotalRange(language, total, total)
        result = dbmms.db_mms(
            self.model, 1, psi, marginals="uniform", seed=rng, params=self.params, first_batch=FIRST_BATCH
        )
        codes = result.rows()[0]
        features = {f: ados.algorithm_score(codes[f]) for f in ados.algorithm_items(ados.UNION)}
        return Simulation(
            age,
            severity,
            language,
            total,
            (lo, hi),
            features,
            tuple(self._observe(task, features, rng) for task in self.tasks),
            self.model_note,
            self.conversion_note,
        )

    def _observe(self, task: Task, features: Mapping[str, int], rng: np.random.Generator) -> TaskObservation:
        candidates = [b for f in task.relevant for b in self.database.candidates(f, features[f])]
        chosen = gbs(candidates, rng)
        if not covers(chosen, candidates):  # the database was checked on load: cannot happen
            raise AssertionError(f"GBS found no full choice for {task.label}")
        order = {f: i for i, f in enumerate(task.relevant)}
        observed = sorted(chosen, key=lambda b: order[b.feature])
        return TaskObservation(
            task, tuple(ObservedBehaviour(b.feature, b.value, b.text, b.channels, b.id) for b in observed)
        )


def format_simulation(sim: Simulation, *, show_features: bool = False) -> str:
    """Text laid out like fig. 4.9: the descriptors, the ADOS total score, then each task's behaviours."""
    model = sim.model
    fitted = f"fitted on {model['fitted_on']}" if model.get("fitted_on") else "model"
    synthetic = f" - {model['label']}" if model.get("synthetic") else ""
    conversion = sim.conversion
    illustrative = f" - {conversion['label']}" if conversion.get("illustrative") else ""
    lines = [
        f"ADOS-Sim: age {sim.age:g}, severity {sim.severity}, speech: {SPEECH_NAMES[sim.language]}",
        f"model: {model['file']} ({fitted}{synthetic})",
        f"conversion table: {conversion['file']}{illustrative}",
        f"total-score range for these descriptors: {sim.total_range[0]}–{sim.total_range[1]}",
        "",
        f"ADOS total score: {sim.total}",
    ]
    for observation in sim.tasks:
        lines.append("")
        lines.append(f"{observation.task.name} ({observation.task.label})")
        for b in observation.behaviours:
            tag = f"  [{b.feature}={b.value} {b.channels}]" if show_features else ""
            lines.append(f"  - {b.text}{tag}")
    if show_features:
        lines.append("")
        lines.append("features (0–2): " + " ".join(f"{f}={v}" for f, v in sim.features.items()))
    return "\n".join(lines)
