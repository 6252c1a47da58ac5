"""The study's four metrics of success (thesis §2.4.3, table 2.2), per mode and task.

Computed from `/task/instance` records (one per finished task instance; skipped instances are
left out, and an instance cut short by an abort never produced a record):

* **within-T success %** — instances with a success anywhere in the full action sequence of
  horizon T (the study's "within-4", T = 4);
* **within-2 success %** — instances with a success at trial 1 or 2;
* **average number of trials** — actions the robot executed per instance;
* **average successful level** — the mean level of the actions that caused a success.

Each cell carries its counts: `n` instances, `successes`, and the horizon(s) T of the planned
sequences. `MetricsTable` is an accumulator: `add()` instances, `merge()` tables from other
processes (`simulate --jobs`), `rows()` for output; only sums are kept, so it stays small
however many sessions go in.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
)


@dataclass
class _Cell:
    n: int = 0
    successes: int = 0
    within_early: int = 0
    trials: int = 0
    success_levels: int = 0
    horizons: set[int] = field(default_factory=set)

    def add(self, instance: Mapping[str, Any]) -> None:
        executed = list(instance.get("executed") or [])
        trial = instance.get("success_trial")
        self.n += 1
        self.trials += len(executed)
        plan = instance.get("plan")
        if plan:
            self.horizons.add(len(plan))
        if trial is not None:
            self.successes += 1
            self.within_early += int(trial) <= WITHIN_EARLY
            level = instance.get("success_level")
            self.success_levels += int(level if level is not None else executed[int(trial) - 1])

    def merge(self, other: _Cell) -> None:
        self.n += other.n
        self.successes += other.successes
        self.within_early += other.within_early
        self.trials += other.trials
        self.success_levels += other.success_levels
        self.horizons |= other.horizons


@dataclass(frozen=True)
class Metrics:
    """One mode and task: the four metrics (None when undefined) with their counts."""

    mode: str
    task: str
    n: int
    successes: int
    within_T_pct: float | None
    within_2_pct: float | None
    mean_trials: float | None
    mean_success_level: float | None
    horizon: str  # "4", or "3-5" when instances had different horizons

    def as_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in COLUMNS}


def _ratio(part: int, whole: int, scale: float = 1.0) -> float | None:
    return scale * part / whole if whole else None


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


class MetricsTable:
    """Accumulates task instances per (mode, task); picklable, mergeable."""

    def __init__(self) -> None:
        self._cells: dict[tuple[str, str], _Cell] = {}

    def add(self, instance: Mapping[str, Any]) -> None:
        """Count one `/task/instance` record (skipped instances are ignored)."""
        if instance.get("skipped"):
            return
        key = (str(instance.get("mode", "?")), str(instance.get("task", "?")))
        self._cells.setdefault(key, _Cell()).add(instance)

    def add_all(self, instances: Iterable[Mapping[str, Any]]) -> MetricsTable:
        for instance in instances:
            self.add(instance)
        return self

    def merge(self, other: MetricsTable) -> MetricsTable:
        for key, cell in other._cells.items():
            self._cells.setdefault(key, _Cell()).merge(cell)
        return self

    @property
    def instances(self) -> int:
        return sum(cell.n for cell in self._cells.values())

    def rows(self) -> list[Metrics]:
        """One row per mode and task, in the study's order (assess, therapy, explore, optimal, then adaptive)."""
        return [
            _metrics(mode, task, cell)
            for (mode, task), cell in sorted(self._cells.items(), key=lambda kv: _order(kv[0]))
        ]


def _metrics(mode: str, task: str, cell: _Cell) -> Metrics:
    return Metrics(
        mode=mode,
        task=task,
        n=cell.n,
        successes=cell.successes,
        within_T_pct=_ratio(cell.successes, cell.n, 100.0),
        within_2_pct=_ratio(cell.within_early, cell.n, 100.0),
        mean_trials=_ratio(cell.trials, cell.n),
        mean_success_level=_ratio(cell.success_levels, cell.successes),
        horizon=_horizon_text(cell.horizons),
    )


def compute_metrics(instances: Iterable[Mapping[str, Any]]) -> list[Metrics]:
    """The metrics of table 2.2 for a list of `/task/instance` records."""
    return MetricsTable().add_all(instances).rows()


# --- output ----------------------------------------------------------------------------------


def write_csv(path: Path, rows: list[Metrics]) -> None:
    """One row per mode and task, the columns of `COLUMNS` (`report --csv`, `simulate --csv`)."""
    try:
        with path.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(COLUMNS))
            writer.writeheader()
            writer.writerows(r.as_dict() for r in rows)
    except OSError as exc:
        raise UserError(f"cannot write: {exc.strerror or exc}", file=path) from None


_ROW_LABELS = (
    ("within_T_pct", "within-T success %", "{:.1f}"),
    ("within_2_pct", "within-2 success %", "{:.1f}"),
    ("mean_trials", "average number of trials", "{:.2f}"),
    ("mean_success_level", "average successful level", "{:.2f}"),
    ("n", "n (task instances)", "{:d}"),
    ("successes", "successes", "{:d}"),
)


def format_table(rows: list[Metrics]) -> list[str]:
    """Table 2.2's layout: one column per mode and task, one line per metric."""
    if not rows:
        return ["no task instances"]
    label_width = max(len(label) for _, label, _ in _ROW_LABELS) + 2
    width = max(9, *(len(r.mode) + 1 for r in rows))
    modes_line = " " * label_width + "".join(f"{r.mode:>{width}}" for r in rows)
    tasks_line = " " * label_width + "".join(f"{r.task:>{width}}" for r in rows)
    lines = [modes_line, tasks_line]
    for key, label, fmt in _ROW_LABELS:
        cells = "".join(f"{_cell_text(getattr(r, key), fmt):>{width}}" for r in rows)
        lines.append(f"{label:<{label_width}}{cells}")
    horizons = sorted({r.horizon for r in rows if r.horizon})
    if horizons:
        lines.append(
            f"T (horizon of the planned sequences): {', '.join(horizons)}; "
            "within-T = within the full sequence (the study's within-4)"
        )
    return lines


def _cell_text(value: Any, fmt: str) -> str:
    return "—" if value is None else fmt.format(value)
