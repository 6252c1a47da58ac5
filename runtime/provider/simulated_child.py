"""The simulated child, acting as the wizard would (`--wizard simulated`).

For each executed action it succeeds with probability p(level | profile) from the logistic
model of table 3.3 (predictors: constant, profile 1–4, action level), at a plausible response
time: sometimes while the robot is still acting, usually within the timeout after it. It answers
its name in the greeting, codes imitation prompts at random, confirms preconditions, and it does
all of this by pressing the same wizard inputs a person would.
"""

from __future__ import annotations

import asyncio
import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from runtime.core.bus import EventBus
from runtime.core.errors import UserError
from runtime.core.events import TASK_PROGRESS, TASKS, WIZARD_PROMPT, Event
from runtime.planning.oassistme import KNOWN_HISTORY_PREDICTORS, history_features, load_params
from runtime.session.wizard_control import Press

DURING_ACTION_SHARE = 0.25  # share of successes that come while the robot still acts
MIN_RESPONSE_S = 0.3


def study_weights(model: str = "basic") -> dict[str, list[float]]:
    """The table-3.3 weights per task from the shipped parameter file."""
    return {task: list(weights) for task, weights in _study_weights(model)}


@functools.cache
def _study_weights(model: str) -> tuple[tuple[str, tuple[float, ...]], ...]:
    # Read once per process (immutable): every simulated session needs them.
    data = json.loads(resources.files("runtime.planning").joinpath("study.json").read_text("utf-8"))
    return tuple((task, tuple(spec["models"][model]["weights"])) for task, spec in data["tasks"].items())


def logistic(weights: Sequence[float], profile: int, level: int, history: Sequence[float] = ()) -> float:
    z = weights[0] + weights[1] * profile + weights[2] * level
    for weight, feature in zip(weights[3:], history, strict=True):
        z += weight * feature
    try:
        return 1.0 / (1.0 + math.exp(-z))
    except OverflowError:  # z below about -709.78: p is below 1e-308
        return 0.0


@dataclass(frozen=True)
class TaskResponse:
    """How a simulated child answers one task: eq. 3.14's weights and the history predictors after
    [const, profile, action] (trial, cost, repetitions; none for the basic model), with the costs
    the cost predictor sums."""

    weights: tuple[float, ...]
    history: tuple[str, ...] = ()
    costs: tuple[float, ...] = ()


ChildModel = Mapping[str, TaskResponse]  # task -> response


@functools.lru_cache(maxsize=8)
def load_child_model(path: Path) -> ChildModel:
    """`--child-model FILE`: a parameter file written by `fit` (the format of study.json); per
    task its first model (basic, trial, cost or repetition — `fit --model trial` writes one)."""
    params = load_params(path)
    model: dict[str, TaskResponse] = {}
    for task in TASKS:
        spec = params.task(task)
        name, first = next(iter(spec.models.items()))
        unknown = [h for h in first.history_predictors if h not in KNOWN_HISTORY_PREDICTORS]
        if unknown:  # the simulated child computes only these (a planner may take its own feature)
            raise UserError(
                f"history predictor(s) {', '.join(unknown)} unknown to the simulated child: "
                f"known are {', '.join(KNOWN_HISTORY_PREDICTORS)}",
                file=path,
                where=f"tasks.{task}.models.{name}.predictors",
            )
        model[task] = TaskResponse(first.weights, first.history_predictors, spec.costs)
    return MappingProxyType(model)


class SimulatedChild:
    """Subscribes to task progress and presses wizard inputs with the child's response model."""

    TOPICS = frozenset({TASK_PROGRESS, WIZARD_PROMPT})  # what `on_event` reads (subscribe with these)

    def __init__(
        self,
        bus: EventBus,
        press: Press,
        *,
        profile: dict[str, int],
        rng: np.random.Generator,
        timeout_s: float,
        weights: dict[str, list[float]] | None = None,
        model: ChildModel | None = None,
    ) -> None:
        self.bus = bus
        self._press = press
        self.profile = profile
        self._rng = rng
        self._timeout = timeout_s
        self._weights = weights or study_weights()
        self._model = model  # None: the basic model with `weights`
        self._history: dict[tuple[Any, ...], list[int]] = {}  # instance -> levels of its answered trials
        self._pending: asyncio.TimerHandle | None = None
        self._trial: tuple[Any, ...] | None = None
        self._will_succeed = False

    def on_event(self, event: Event) -> None:
        if event.topic == TASK_PROGRESS:
            self._on_progress(event.data)
        elif event.topic == WIZARD_PROMPT:
            self._on_prompt(event.data)

    def _on_progress(self, data: dict[str, Any]) -> None:
        kind = data.get("kind")
        key = (data.get("task"), data.get("phase"), data.get("index"), data.get("trial"))
        if kind == "trial_started":
            self._cancel()
            self._trial = key
            p = self._p_success(data["task"], int(data["level"]), key[:3])
            self._will_succeed = bool(self._rng.random() < p)
            if self._will_succeed and self._rng.random() < DURING_ACTION_SHARE:
                # Respond while the robot still speaks (a success counts from the action's start).
                self._schedule(MIN_RESPONSE_S + self._rng.random() * 0.7)
                self._will_succeed = False
        elif kind == "action_done" and key == self._trial and self._will_succeed:
            self._will_succeed = False
            self._schedule(MIN_RESPONSE_S + self._rng.random() * max(0.0, self._timeout - 2 * MIN_RESPONSE_S))
        elif kind in ("trial_ended", "paused"):
            self._cancel()
            if kind == "trial_ended" and data.get("outcome") in ("success", "timeout") and self._model is not None:
                self._history.setdefault(key[:3], []).append(int(data["level"]))

    def _p_success(self, task: str, level: int, instance: tuple[Any, ...]) -> float:
        if self._model is None:
            return logistic(self._weights[task], self.profile[task], level)
        response = self._model[task]
        earlier = self._history.get(instance, [])
        features = history_features(response.history, earlier, level, response.costs) if response.history else ()
        return logistic(response.weights, self.profile[task], level, features)

    def _on_prompt(self, data: dict[str, Any]) -> None:
        kind = data.get("kind")
        if kind == "ask_name":
            asks = int(data.get("asks", 1))
            # Children usually answer by the second ask; after three the parent answers for them.
            if asks >= 3:
                self._later(1.0, "parent_answered")
            elif self._rng.random() < 0.6:
                self._later(0.8 + self._rng.random() * 1.5, "child_answered")
        elif kind == "imitation":
            self._later(1.0 + self._rng.random() * 2.0, "imitation", int(self._rng.integers(1, 4)))
        elif kind == "precondition":
            self._later(0.3 + self._rng.random() * 0.5, "confirm")

    def _schedule(self, delay: float) -> None:
        self._cancel()
        self._pending = asyncio.get_running_loop().call_later(delay, self._press_success)

    def _press_success(self) -> None:
        self._pending = None
        self._press("success", source="simulated")

    def _later(self, delay: float, action: str, value: int | None = None) -> None:
        asyncio.get_running_loop().call_later(delay, lambda: self._press(action, source="simulated", value=value))

    def _cancel(self) -> None:
        if self._pending is not None:
            self._pending.cancel()
            self._pending = None
