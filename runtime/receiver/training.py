"""Training feedback for the receiver tasks (beyond the thesis; its §5.4.1 asks for it).

After each robot customisation the trainee codes the four features they observed. The runtime
compares the codings with the configured profile and logs on `/training`:

  {"kind": "coding",   "customisation": i, "feature": f, "coded": c, "expected": e, "correct": bool}
  {"kind": "accuracy", "customisation": i, "correct": n, "total": 4, "accuracy": n/4, "features": {...}}
  {"kind": "summary",  ...summarise(codings)}        at the end of the session

`summarise()` keeps a confusion matrix per feature across customisations, rows = configured
value, columns = coded value (like the thesis' fig. 5.5: expected on the y-axis, responses on
the x-axis). `training_report(events)` rebuilds all of it from a log's events (the `coding`
events are the source of truth, so an aborted session still reports what was coded).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, Any, Literal, overload

from runtime.core.bus import EventBus
from runtime.core.events import TRAINING, WIZARD_PROMPT, Event
from runtime.session.wizard_control import Press

if TYPE_CHECKING:
    import numpy as np

FEATURES = ("RNA", "RJA", "LANG", "PNT")
FEATURE_NAMES = {
    "RNA": "response to name",
    "RJA": "response to joint attention",
    "LANG": "non-echoed language",
    "PNT": "pointing",
}
VALUES = range(4)


class TrainingLog:
    """Records the trainee's codings on the bus and keeps them for the summary."""

    def __init__(self, bus: EventBus) -> None:
        self.bus = bus
        self.codings: list[dict[str, Any]] = []

    def record(self, customisation: int, expected: Mapping[str, int], coded: Mapping[str, int]) -> dict[str, Any]:
        features: dict[str, dict[str, Any]] = {}
        for feature in FEATURES:
            coding = {
                "kind": "coding",
                "customisation": customisation,
                "feature": feature,
                "coded": int(coded[feature]),
                "expected": int(expected[feature]),
                "correct": int(coded[feature]) == int(expected[feature]),
            }
            self.codings.append(coding)
            self.bus.publish(TRAINING, coding)
            features[feature] = {k: coding[k] for k in ("coded", "expected", "correct")}
        correct = sum(f["correct"] for f in features.values())
        result = {
            "kind": "accuracy",
            "customisation": customisation,
            "correct": correct,
            "total": len(FEATURES),
            "accuracy": correct / len(FEATURES),
            "features": features,
        }
        self.bus.publish(TRAINING, result)
        return result

    def publish_summary(self) -> dict[str, Any] | None:
        if not self.codings:
            return None
        summary = {"kind": "summary", **summarise(self.codings)}
        self.bus.publish(TRAINING, summary)
        return summary


def summarise(codings: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Accuracy overall and per feature, and a 4×4 confusion matrix per feature."""
    rows = list(codings)
    confusion = {f: [[0] * len(VALUES) for _ in VALUES] for f in FEATURES}
    for row in rows:
        confusion[row["feature"]][int(row["expected"])][int(row["coded"])] += 1
    per_feature: dict[str, dict[str, Any]] = {}
    for feature in FEATURES:
        mine = [r for r in rows if r["feature"] == feature]
        correct = sum(bool(r["correct"]) for r in mine)
        per_feature[feature] = {
            "correct": correct,
            "total": len(mine),
            "accuracy": correct / len(mine) if mine else None,
        }
    correct = sum(bool(r["correct"]) for r in rows)
    return {
        "customisations": len({r["customisation"] for r in rows}),
        "codings": len(rows),
        "correct": correct,
        "accuracy": correct / len(rows) if rows else None,
        "per_feature": per_feature,
        "confusion": confusion,
        "confusion_axes": "rows: configured value 0-3, columns: coded value 0-3",
    }


def coding_cell(feature: str, coded: Any, played: Any, *, coder: str = "you coded") -> str:
    """One feature's coding against what the robot played: 'RNA 1 ✓' or 'RJA: you coded 2, the robot played 3'.

    Both values are named: a bare 'RJA 2 (was 3)' read as if the value had changed during the session.
    """
    if int(coded) == int(played):
        return f"{feature} {coded} ✓"
    return f"{feature}: {coder} {coded}, the robot played {played}"


def feedback_text(result: Mapping[str, Any]) -> str:
    """'robot 2: 3 of 4 right — RNA 1 ✓; RJA: you coded 2, the robot played 3; LANG 0 ✓; PNT 3 ✓'."""
    cells = [coding_cell(feature, f["coded"], f["expected"]) for feature, f in result["features"].items()]
    return f"robot {result['customisation']}: {result['correct']} of {result['total']} right — " + "; ".join(cells)


@overload
def training_report(events: Iterable[Event], *, as_json: Literal[False] = False) -> str: ...


@overload
def training_report(events: Iterable[Event], *, as_json: Literal[True]) -> dict[str, Any]: ...


def training_report(events: Iterable[Event], *, as_json: bool = False) -> str | dict[str, Any]:
    """The training part of `nao-session report`: text lines, or a JSON-able dict.

    Returns "" (or {}) when the log holds no trainee codings.
    """
    codings = [e.data for e in events if e.topic == TRAINING and e.data.get("kind") == "coding"]
    if not codings:
        return {} if as_json else ""
    summary = summarise(codings)
    by_robot: dict[int, list[Mapping[str, Any]]] = {}
    for coding in codings:
        by_robot.setdefault(int(coding["customisation"]), []).append(coding)
    robots = [
        {
            "customisation": i,
            "profile": {c["feature"]: c["expected"] for c in rows},
            "coded": {c["feature"]: c["coded"] for c in rows},
            "correct": sum(bool(c["correct"]) for c in rows),
            "total": len(rows),
        }
        for i, rows in sorted(by_robot.items())
    ]
    if as_json:
        return {**summary, "robots": robots}
    return "\n".join(_report_lines(summary, robots))


def _percent(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.0f}%"


def _report_lines(summary: Mapping[str, Any], robots: list[dict[str, Any]]) -> list[str]:
    lines = [
        f"training: {summary['customisations']} robot(s), {summary['codings']} codings, accuracy "
        f"{_percent(summary['accuracy'])} ({summary['correct']}/{summary['codings']})"
    ]
    for robot in robots:
        cells = "; ".join(
            coding_cell(f, robot["coded"][f], robot["profile"][f], coder="coded")
            for f in FEATURES
            if f in robot["coded"]
        )
        lines.append(f"  robot {robot['customisation']}: {robot['correct']}/{robot['total']} right: {cells}")
    lines.append(
        "  per feature: " + ", ".join(f"{f} {_percent(summary['per_feature'][f]['accuracy'])}" for f in FEATURES)
    )
    lines.append("  confusion matrices (rows: configured value, columns: coded value)")
    lines.append("         " + "   ".join(f"{f:<11}" for f in FEATURES))
    lines.append("         " + "   ".join(" ".join(str(v) for v in VALUES) + " " * 4 for _ in FEATURES))
    for value in VALUES:
        row = [
            "".join(f"{summary['confusion'][f][value][c] or '.'} " for c in VALUES).rstrip() + " " * 4 for f in FEATURES
        ]
        lines.append(f"       {value} " + "   ".join(row))
    return lines


class SimulatedTrainee:
    """Codes each feature: the configured value with probability `accuracy`, else a neighbouring value."""

    def __init__(
        self,
        *,
        accuracy: float,
        delay_s: float,
        press: Press,
        profile_of: Callable[[int], Mapping[str, int]],
        rng: np.random.Generator,
    ) -> None:
        self.accuracy = accuracy
        self.delay = delay_s
        self._press = press
        self._profile_of = profile_of
        self.rng = rng

    def code(self, true_value: int) -> int:
        if self.rng.random() < self.accuracy:
            return true_value
        neighbours = [v for v in (true_value - 1, true_value + 1) if 0 <= v <= 3]
        return int(neighbours[int(self.rng.integers(len(neighbours)))])

    def on_event(self, event: Event) -> None:
        if event.topic != WIZARD_PROMPT or event.data.get("kind") != "coding":
            return
        profile = self._profile_of(int(event.data["customisation"]))
        value = self.code(profile[str(event.data["feature"])])
        delay = self.delay * (0.5 + float(self.rng.random()))
        asyncio.get_running_loop().call_later(delay, lambda: self._press("code", source="simulated", value=value))


CODING_COLUMNS = ("session_id", "customisation", "feature", "expected", "coded", "correct")
CONFUSION_COLUMNS = ("session_id", "feature", "configured", "coded", "count")


def coding_rows(session_id: str, events: Iterable[Event]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """A session's trainee codings as table rows (one per coded feature), and its confusion matrices
    as rows (feature, configured value, coded value, count: every cell, zeros included)."""
    codings = [e.data for e in events if e.topic == TRAINING and e.data.get("kind") == "coding"]
    rows = [{"session_id": session_id, **{k: c[k] for k in CODING_COLUMNS[1:]}} for c in codings]
    confusion = summarise(codings)["confusion"] if codings else {}
    cells = [
        {"session_id": session_id, "feature": f, "configured": i, "coded": j, "count": n}
        for f, matrix in confusion.items()
        for i, row in enumerate(matrix)
        for j, n in enumerate(row)
    ]
    return rows, cells
