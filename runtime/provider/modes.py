"""Action sequences per mode (thesis §2.1.5; chapter 3 for 'optimal').

* assess   ⟨1, 2, …, T⟩ (levels capped at the scale's top)
* therapy  the child's feature f repeated for the first half, f + 1 for the second half;
           ⟨4, …, 4⟩ when f ≥ 4 (f = 5 means no success at any level)
* explore  levels drawn uniformly and independently
* optimal  OAssistMe on the child's assessed profile (runtime.planning.oassistme)
* adaptive OAssistMe on what the session has learned about the child so far (a `Learner`:
           runtime.planning.belief), re-planned by the runner after every failed trial
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from runtime.core.events import model_profile

LEVELS = 4

OptimalPlanner = Callable[[str, int, int], list[int]]  # (task, profile 1..4, horizon) -> sequence


class Learner(Protocol):
    """One session's belief about the child, per task (mode 'adaptive')."""

    def observe(self, task: str, level: int, success: bool) -> dict[str, Any]:
        """Learn from one trial outcome; returns the belief's summary (logged on `/task/belief`)."""
        ...

    def plan(self, task: str, horizon: int) -> list[int]:
        """The best sequence of `horizon` trials on what is believed now."""
        ...


def assess_plan(horizon: int) -> list[int]:
    return [min(t + 1, LEVELS) for t in range(horizon)]


def therapy_plan(feature: int, horizon: int) -> list[int]:
    if feature >= LEVELS:
        return [LEVELS] * horizon
    first = (horizon + 1) // 2
    return [feature] * first + [feature + 1] * (horizon - first)


def explore_plan(rng: np.random.Generator, horizon: int) -> list[int]:
    return [int(level) for level in rng.integers(1, LEVELS + 1, size=horizon)]


def plan_for(
    mode: str,
    task: str,
    *,
    feature: int | None,
    horizon: int,
    rng: np.random.Generator,
    optimal: OptimalPlanner | None = None,
    learner: Learner | None = None,
) -> list[int]:
    """The planned sequence for one task instance. `feature` is RJA (JATT) or RNA (NAME)."""
    if mode == "assess":
        return assess_plan(horizon)
    if mode == "explore":
        return explore_plan(rng, horizon)
    f = feature if feature is not None else LEVELS  # no assessment: the most supportive default
    if mode == "therapy":
        return therapy_plan(f, horizon)
    if mode == "optimal":
        if optimal is None:
            raise ValueError("mode 'optimal' needs a planner")
        return optimal(task, model_profile(f), horizon)
    if mode == "adaptive":
        if learner is None:
            raise ValueError("mode 'adaptive' needs a learner")
        return learner.plan(task, horizon)
    raise ValueError(f"unknown mode {mode!r}")
