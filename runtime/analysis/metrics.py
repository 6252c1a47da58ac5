"""The study's four metrics of success (thesis §2.4.3, table 2.2), per mode and task.

Computed from `/task/instance` records (one per finished task instance; skipped instances are
left out, and an instance cut short by an abort never produced a record):

* **within-T success %** — instances with a success anywhere in the full action sequence of
  horizon T (the study's "within-4", T = 4);
* **within-2 success %** — instances with a success at trial 1 or 2;
* **average number of trials** — actions the robot executed per instance;
* **average successful level** — the mean level of the actions that caused a success.

Each cell carries its counts: `n` instances, `successes`, and the horizon(s) T of the planned
sequences. `MetricsTable` is an accumulator: `add_all()` the instances of one session (one
child), `merge()` tables from other processes (`simulate --jobs`), `rows()` for output.

With the metrics, their 95 % confidence intervals and, given the planning parameters
(`Objective`), the **expected cost** of eq. 3.5: the mean over instances of Σ c(a_t) − R·[success].
The unit of the intervals is the child (one session), not the instance: a child's instances are
not independent (its profile is in all of them). Every metric is a ratio of per-child sums,
Σy / Σn (successes per instance, levels per success, …), so its standard error is the ratio
estimator's (delta method): se² = Σ(y_i − r·n_i)² / (m(m−1)·n̄²) over the m children. Each
child's counts are a small integer vector (`UNIT_COUNTS`); the cost is linear in it (the
executed levels' counts times their costs, minus R per success). So a cell keeps only the sum
of the vectors and the sum of their outer products — integers, exact in any merge order, and
the same size however many children go in — and every metric's Σy, Σn, Σy², Σn², Σny follows.

The paired difference of two modes' costs on the same children (common random numbers, `sweep`)
needs each child's values in both: `MetricsTable(per_child=True)` also keeps each child's
vector, 10 small integers (`array("h")`, 20 bytes per child, mode and task) with its index;
`paired_cost_difference` aligns two of them by child.
"""

from __future__ import annotations

import csv
import math
from array import array
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from runtime.core.errors import UserError
from runtime.core.events import TASKS

MODE_ORDER = ("assess", "therapy", "explore", "optimal", "adaptive")
TASK_ORDER = TASKS
WITHIN_EARLY = 2  # "within-2"

#: Columns of `--csv` and keys of `--json`, in order.
COLUMNS = (
    "mode",
    "task",
    "n",
    "successes",
    "within_T_pct",
    "within_2_pct",
    "mean_trials",
    "mean_success_level",
    "horizon",
    "children",
    "within_T_ci",
    "within_2_ci",
    "mean_trials_ci",
    "mean_success_level_ci",
    "expected_cost",
    "expected_cost_ci",
)
#: `*_ci`: the half-width of the 95 % confidence interval (value ± ci), the child as the unit;
#: `expected_cost`: eq. 3.5's Σ c(a_t) − R·[success] per instance, with the planning parameters.


#: What a cell counts per child (its "unit"): instances, successes, successes within 2, trials,
#: the sum of the successful levels, and how many actions of each level 1-4 were executed
#: (`level_other`: actions outside 1-4, which have no cost: the expected cost is then undefined).
UNIT_COUNTS = (
    "n",
    "successes",
    "within_2",
    "trials",
    "level_sum",
    "level_1",
    "level_2",
    "level_3",
    "level_4",
    "level_other",
)
ACTION_LEVELS = (1, 2, 3, 4)
_K = len(UNIT_COUNTS)
_N, _SUCC, _W2, _TRIALS, _LEVELS = 0, 1, 2, 3, 4
_FIRST_LEVEL = 5
_OTHER = 9
Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def _counts(instance: Mapping[str, Any]) -> list[int]:
    """One instance as a UNIT_COUNTS vector."""
    executed = list(instance.get("executed") or [])
    trial = instance.get("success_trial")
    v = [0] * _K
    v[_N] = 1
    v[_TRIALS] = len(executed)
    for level in executed:
        v[_FIRST_LEVEL + level - 1 if level in ACTION_LEVELS else _OTHER] += 1
    if trial is not None:
        v[_SUCC] = 1
        v[_W2] = int(int(trial) <= WITHIN_EARLY)
        level = instance.get("success_level")
        v[_LEVELS] = int(level if level is not None else executed[int(trial) - 1])
    return v


@dataclass
class _Cell:
    """One mode and task: Σv and Σvvᵀ over children (v: a child's UNIT_COUNTS), exact integers."""

    children: int = 0
    sums: list[int] = field(default_factory=lambda: [0] * _K)
    products: list[int] = field(default_factory=lambda: [0] * (_K * _K))  # row-major Σ v_j v_k
    horizons: set[int] = field(default_factory=set)

    def add_child(self, v: list[int]) -> None:
        self.children += 1
        for j, vj in enumerate(v):
            self.sums[j] += vj
            if vj:
                row = j * _K
                for k, vk in enumerate(v):
                    self.products[row + k] += vj * vk

    def merge(self, other: _Cell) -> None:
        self.children += other.children
        self.sums = [a + b for a, b in zip(self.sums, other.sums, strict=True)]
        self.products = [a + b for a, b in zip(self.products, other.products, strict=True)]
        self.horizons |= other.horizons

    def ratio(self, y: Sequence[float], n: Sequence[float]) -> tuple[float | None, float | None]:
        """Σ(y·v) / Σ(n·v) and the half-width of its 95 % CI (None when undefined: no denominator,
        or fewer than two children)."""
        total_n = _dot(n, self.sums)
        if total_n == 0:
            return None, None
        r = _dot(y, self.sums) / total_n
        m = self.children
        if m < 2:
            return r, None
        w = [a - r * b for a, b in zip(y, n, strict=True)]  # Σ(y_i − r n_i)² = wᵀ(Σvvᵀ)w
        q = math.fsum(w[j] * w[k] * self.products[j * _K + k] for j in range(_K) for k in range(_K) if w[j] and w[k])
        mean_n = total_n / m
        return r, Z95 * math.sqrt(max(q, 0.0) / (m * (m - 1))) / mean_n


def _dot(a: Sequence[float], b: Sequence[float]) -> float:
    return math.fsum(x * y for x, y in zip(a, b, strict=True))


def _unit(j: int) -> list[float]:
    return [1.0 if k == j else 0.0 for k in range(_K)]


@dataclass(frozen=True)
class Objective:
    """The thesis's objective (eq. 3.5) per task: each action level's cost c(a) and the reward R
    of a success; an instance's cost is Σ_t c(a_t) − R·[success]."""

    costs: Mapping[str, Sequence[float]]  # task -> the costs of ACTION_LEVELS
    reward: float

    def weights(self, task: str) -> list[float] | None:
        """An instance's cost as weights on UNIT_COUNTS (None: no costs for this task)."""
        costs = self.costs.get(task)
        if costs is None or len(costs) != len(ACTION_LEVELS):
            return None
        w = [0.0] * _K
        w[_SUCC] = -self.reward
        for i, cost in enumerate(costs):
            w[_FIRST_LEVEL + i] = float(cost)
        return w


@dataclass(frozen=True)
class Metrics:
    """One mode and task: the four metrics (None when undefined) with their counts, their 95 %
    CIs (half-widths, child as the unit) and the expected cost (with an `Objective`)."""

    mode: str
    task: str
    n: int
    successes: int
    within_T_pct: float | None
    within_2_pct: float | None
    mean_trials: float | None
    mean_success_level: float | None
    horizon: str  # "4", or "3-5" when instances had different horizons
    children: int = 0
    within_T_ci: float | None = None
    within_2_ci: float | None = None
    mean_trials_ci: float | None = None
    mean_success_level_ci: float | None = None
    expected_cost: float | None = None
    expected_cost_ci: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in COLUMNS}


def _horizon_text(horizons: set[int]) -> str:
    if not horizons:
        return ""
    low, high = min(horizons), max(horizons)
    return str(low) if low == high else f"{low}-{high}"


def _order(key: tuple[str, str]) -> tuple[int, str, int, str]:
    mode, task = key
    m = MODE_ORDER.index(mode) if mode in MODE_ORDER else len(MODE_ORDER)
    t = TASK_ORDER.index(task) if task in TASK_ORDER else len(TASK_ORDER)
    return m, mode, t, task


Key = tuple[str, str]  # (mode, task)


@dataclass
class _PerChild:
    """Each child's UNIT_COUNTS vector for one mode and task, with the child's index."""

    index: array[int] = field(default_factory=lambda: array("q"))
    counts: array[int] = field(default_factory=lambda: array("h"))  # _K per child, in index's order

    def extend(self, other: _PerChild) -> None:
        self.index.extend(other.index)
        self.counts.extend(other.counts)

    def by_child(self) -> dict[int, list[int]]:
        return {i: list(self.counts[k * _K : (k + 1) * _K]) for k, i in enumerate(self.index)}


class MetricsTable:
    """Accumulates task instances per (mode, task), child by child; picklable, mergeable."""

    def __init__(self, *, per_child: bool = False) -> None:
        self._cells: dict[Key, _Cell] = {}
        self._per_child = per_child
        self._children: dict[Key, _PerChild] = {}

    def add(self, instance: Mapping[str, Any]) -> None:
        """One `/task/instance` record as a child of its own (skipped instances are ignored)."""
        self.add_all([instance])

    def add_all(self, instances: Iterable[Mapping[str, Any]], *, child: int | None = None) -> MetricsTable:
        """The `/task/instance` records of one session — one child, the unit of the CIs — (skipped
        instances are ignored); `child`: its index, kept with its counts when `per_child`."""
        units: dict[Key, list[int]] = {}
        horizons: dict[Key, set[int]] = {}
        for instance in instances:
            if instance.get("skipped"):
                continue
            key = (str(instance.get("mode", "?")), str(instance.get("task", "?")))
            v = units.setdefault(key, [0] * _K)
            for j, count in enumerate(_counts(instance)):
                v[j] += count
            plan = instance.get("plan")
            if plan:
                horizons.setdefault(key, set()).add(len(plan))
        for key, v in units.items():
            cell = self._cells.setdefault(key, _Cell())
            cell.add_child(v)
            cell.horizons |= horizons.get(key, set())
            if self._per_child and child is not None:
                kept = self._children.setdefault(key, _PerChild())
                kept.index.append(child)
                kept.counts.extend(v)
        return self

    def merge(self, other: MetricsTable) -> MetricsTable:
        for key, cell in other._cells.items():
            self._cells.setdefault(key, _Cell()).merge(cell)
        for key, kept in other._children.items():
            self._children.setdefault(key, _PerChild()).extend(kept)
        return self

    @property
    def instances(self) -> int:
        return sum(cell.sums[_N] for cell in self._cells.values())

    def cells(self) -> list[Key]:
        return sorted(self._cells, key=_order)

    def per_child(self, key: Key) -> dict[int, list[int]]:
        """Child index -> its UNIT_COUNTS for this mode and task (kept with `per_child` only)."""
        kept = self._children.get(key)
        return kept.by_child() if kept is not None else {}

    def rows(self, objective: Objective | None = None) -> list[Metrics]:
        """One row per mode and task, in the study's order (assess, therapy, explore, optimal, then adaptive);
        the expected cost with `objective`."""
        return [_metrics(mode, task, self._cells[(mode, task)], objective) for mode, task in self.cells()]


def _metrics(mode: str, task: str, cell: _Cell, objective: Objective | None) -> Metrics:
    n, succ = _unit(_N), _unit(_SUCC)
    within_t, within_t_ci = cell.ratio([100.0 * x for x in succ], n)
    within_2, within_2_ci = cell.ratio([100.0 * x for x in _unit(_W2)], n)
    trials, trials_ci = cell.ratio(_unit(_TRIALS), n)
    level, level_ci = cell.ratio(_unit(_LEVELS), succ)
    weights = objective.weights(task) if objective is not None and not cell.sums[_OTHER] else None
    cost, cost_ci = cell.ratio(weights, n) if weights is not None else (None, None)
    return Metrics(
        mode=mode,
        task=task,
        n=cell.sums[_N],
        successes=cell.sums[_SUCC],
        within_T_pct=within_t,
        within_2_pct=within_2,
        mean_trials=trials,
        mean_success_level=level,
        horizon=_horizon_text(cell.horizons),
        children=cell.children,
        within_T_ci=within_t_ci,
        within_2_ci=within_2_ci,
        mean_trials_ci=trials_ci,
        mean_success_level_ci=level_ci,
        expected_cost=cost,
        expected_cost_ci=cost_ci,
    )


@dataclass(frozen=True)
class PairedDifference:
    """Expected cost of A minus that of B on the same children, with its 95 % CI half-width."""

    difference: float | None
    ci: float | None
    children: int  # children in both


def paired_cost_difference(
    a: Mapping[int, Sequence[int]], b: Mapping[int, Sequence[int]], task: str, objective: Objective
) -> PairedDifference:
    """The paired difference of two ratio estimates on the children both have (child index ->
    UNIT_COUNTS, from `MetricsTable.per_child`): each child's influence on A's cost minus its
    influence on B's, whose variance is far smaller than the two cells' apart when the children
    are the same (common random numbers)."""
    weights = objective.weights(task)
    common = sorted(set(a) & set(b))
    if weights is None or not common or any(side[i][_OTHER] for side in (a, b) for i in common):
        return PairedDifference(None, None, len(common))
    influences = []
    estimates = []
    for side in (a, b):
        y = [_dot(weights, side[i]) for i in common]
        n = [float(side[i][_N]) for i in common]
        total = math.fsum(n)
        if total == 0:
            return PairedDifference(None, None, len(common))
        r = math.fsum(y) / total
        mean_n = total / len(common)
        estimates.append(r)
        influences.append([(yi - r * ni) / mean_n for yi, ni in zip(y, n, strict=True)])
    m = len(common)
    difference = estimates[0] - estimates[1]
    if m < 2:
        return PairedDifference(difference, None, m)
    d2 = math.fsum((x - z) ** 2 for x, z in zip(influences[0], influences[1], strict=True))
    return PairedDifference(difference, Z95 * math.sqrt(d2 / (m * (m - 1))), m)


def compute_metrics(instances: Iterable[Mapping[str, Any]]) -> list[Metrics]:
    """The metrics of table 2.2 for a list of `/task/instance` records."""
    return MetricsTable().add_all(instances).rows()


# --- output ----------------------------------------------------------------------------------


def write_csv(path: Path, rows: list[Metrics]) -> None:
    """One row per mode and task, the columns of `COLUMNS` (`report --csv`, `simulate --csv`)."""
    try:
        with path.open("w", newline="", encoding="utf-8") as handle:
            write_rows(handle, rows)
    except OSError as exc:
        raise UserError(f"cannot write: {exc.strerror or exc}", file=path) from None


def write_rows(handle: TextIO, rows: list[Metrics]) -> None:
    """`write_csv`'s table into an open text stream."""
    writer = csv.DictWriter(handle, fieldnames=list(COLUMNS))
    writer.writeheader()
    writer.writerows(r.as_dict() for r in rows)


_ROW_LABELS = (
    ("expected_cost", "expected cost (eq. 3.5)", "{:.1f}"),
    ("within_T_pct", "within-T success %", "{:.1f}"),
    ("within_2_pct", "within-2 success %", "{:.1f}"),
    ("mean_trials", "average number of trials", "{:.2f}"),
    ("mean_success_level", "average successful level", "{:.2f}"),
    ("n", "n (task instances)", "{:d}"),
    ("successes", "successes", "{:d}"),
    ("children", "children (sessions)", "{:d}"),
)
_CI_OF = {
    "expected_cost": "expected_cost_ci",
    "within_T_pct": "within_T_ci",
    "within_2_pct": "within_2_ci",
    "mean_trials": "mean_trials_ci",
    "mean_success_level": "mean_success_level_ci",
}


def format_table(rows: list[Metrics], extra: Sequence[tuple[str, Sequence[str]]] = ()) -> list[str]:
    """Table 2.2's layout: one column per mode and task, one line per metric (value ± the 95 % CI's
    half-width where there is one); `extra`: more lines, a label and one text per row."""
    if not rows:
        return ["no task instances"]
    lines_of = [(label, [_cell_text(r, key, fmt) for r in rows]) for key, label, fmt in _ROW_LABELS]
    if all(r.expected_cost is None for r in rows):  # no planning parameters (report): no such line
        lines_of = lines_of[1:]
    lines_of += [(label, list(texts)) for label, texts in extra]
    label_width = max(len(label) for label, _ in lines_of) + 2
    width = max(9, *(len(r.mode) + 1 for r in rows), *(len(t) + 2 for _, texts in lines_of for t in texts))
    modes_line = " " * label_width + "".join(f"{r.mode:>{width}}" for r in rows)
    tasks_line = " " * label_width + "".join(f"{r.task:>{width}}" for r in rows)
    lines = [modes_line, tasks_line]
    lines += [f"{label:<{label_width}}" + "".join(f"{t:>{width}}" for t in texts) for label, texts in lines_of]
    horizons = sorted({r.horizon for r in rows if r.horizon})
    if horizons:
        lines.append(
            f"T (horizon of the planned sequences): {', '.join(horizons)}; "
            "within-T = within the full sequence (the study's within-4)"
        )
    if any(getattr(r, ci) is not None for r in rows for ci in _CI_OF.values()):
        lines.append("± : 95 % confidence interval, the child (session) as the unit (ratio estimator)")
    return lines


def _cell_text(row: Metrics, key: str, fmt: str) -> str:
    value = getattr(row, key)
    if value is None:
        return "—"
    text = fmt.format(value)
    ci = getattr(row, _CI_OF[key]) if key in _CI_OF else None
    return text if ci is None else f"{text} ± {fmt.format(ci)}"
