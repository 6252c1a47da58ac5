"""Optimal action sequences for the robot as provider (thesis chapter 3, SPEC §4).

A task instance executes a planned sequence ⟨a_1 … a_T⟩ of action levels (1-based) until the
first success. With action costs c(a), success probabilities p(a), a reward R for a success
(equivalently a penalty R for a failure: only the difference matters) and the horizon T, the
*expected overall cost* of a sequence is eq. 3.5::

    O_T = Σ_t P_t (C_t − R) + (1 − Σ_t P_t) C_T,   P_t = p(a_t) Π_{τ<t} (1 − p(a_τ)),  C_t = Σ_{τ≤t} c(a_τ)

Algorithms (all minimise O_T exactly, up to the tie rule below):

- ``oassistme``     algorithm 1, fixed p(a); the recursion of eq. 3.7–3.8, O(TN), vectorised.
- ``ts_oassistme``  algorithm 2, p(a, trial).
- ``cs_oassistme``  algorithm 3, p(a, cost of the history), over unordered histories.
- ``rs_oassistme``  algorithm 4, p(a, repetitions of a in the history), over unordered histories.
- ``g_oassistme``   §3.4.4, p(a, φ(h_t, a)) for a user-supplied feature φ of the executed prefix
                    h_t = ⟨a_1 … a_{t−1}⟩, over ordered histories (or unordered ones when φ does not
                    depend on the order, ``order_free=True``).

History predictors (SPEC §4, and the fitted models of table 3.3) mean exactly:
*trial* = number of trials already executed in this task instance (0 for the first);
*cost* = sum of the table-3.2 costs of the earlier actions of the instance;
*repetitions* = times this same action was already executed in the instance.

Decisions where the thesis is ambiguous (also in docs/planning.md):

- Eq. 3.7 starts at O*_1 = min_a {c(a) − p(a)R}; we start at O*_0 = 0, which gives the same O*_1
  (as algorithm 2 does) and lets one backward pass serve every algorithm.
- Ties: values within a relative 1e-9 (of |O| + R + max c) are equal and the *lowest* action
  wins, so exact ties in the mathematics (such as the uniform example of fig. 3.9, where every
  c(a)/p(a) is 100) resolve to the lower action whatever the rounding. The returned sequence is
  then the lexicographically smallest optimal one.
- ``expected_cost`` is eq. 3.5 computed with Π(1 − p) for (1 − Σ P_t); they are equal, the
  product does not cancel catastrophically for long horizons.
- For history models, p(a_t) in the failure probability and in O_T is p(a_t, h_t) along the
  planned sequence (the prefix is known whenever trial t is reached); ``r_min`` uses the
  first-trial probabilities p(a, ∅).
- Profiles are 1–4 (the fitted range); ``plan`` clips an assessed profile of 5 ("no success
  during assessment") to 4.
- R may be 0 (pure cost minimisation); the thesis asks R > 0, and R > R_min for nondecreasing
  sequences (theorem 4b).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from runtime.core.errors import UserError

#: Predictors every model starts with, in this order (eq. 3.14).
BASE_PREDICTORS: tuple[str, ...] = ("const", "profile", "action")
#: History predictors the planner knows how to compute from a prefix.
KNOWN_HISTORY_PREDICTORS: tuple[str, ...] = ("trial", "cost", "repetitions")
#: Model names of the shipped parameter file.
STUDY_MODELS: tuple[str, ...] = ("basic", "trial", "cost", "repetition")
#: Profiles the logistic model was fitted on.
PROFILES: tuple[int, ...] = (1, 2, 3, 4)


_TIE_RTOL = 1e-9
#: The largest number of histories the extensions may enumerate (CS/RS/G); beyond it we refuse.
MAX_HISTORIES = 3_000_000

#: prob(levels, features) -> success probabilities, broadcasting levels (1-based) against features.
#: ``features`` is None for the basic model, shape (..., ) for one history feature, (..., F) for F.
ProbFn = Callable[[np.ndarray, "np.ndarray | None"], np.ndarray]
#: A history feature of the executed prefix and the candidate action: float, or F floats.
HistoryFeature = Callable[[tuple[int, ...], int], "float | Sequence[float]"]
_FeatureValue = float | Sequence[float]  # what a HistoryFeature returns
#: Numbers given as a sequence or as a 1-D numpy array (the objective functions take either).
Floats = Sequence[float] | np.ndarray


class UnreachableFailure(UserError):
    """No reward R makes the optimal sequence's failure probability as small as asked."""


class PlanTooLarge(UserError):
    """The extension would enumerate more than MAX_HISTORIES histories."""


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelParams:
    """One logistic model (a row of table 3.3): predictors in order, their weights β."""

    predictors: tuple[str, ...]
    weights: tuple[float, ...]
    p_values: tuple[float, ...] | None = None
    standard_errors: tuple[float, ...] | None = None
    deviance: float | None = None

    @property
    def history_predictors(self) -> tuple[str, ...]:
        return self.predictors[len(BASE_PREDICTORS) :]


@dataclass(frozen=True)
class TaskParams:
    """A task's action costs (table 3.2) and its fitted success models (table 3.3)."""

    name: str
    costs: tuple[float, ...]
    models: Mapping[str, ModelParams]

    @property
    def n_actions(self) -> int:
        return len(self.costs)

    def model(self, name: str) -> ModelParams:
        try:
            return self.models[name]
        except KeyError:
            known = ", ".join(self.models) or "none"
            raise UserError(f"task {self.name} has no model {name!r} (it has: {known})") from None


@dataclass(frozen=True)
class StudyParams:
    """A parameter file: tasks, and the default reward R and horizon T."""

    tasks: Mapping[str, TaskParams]
    reward: float
    horizon: int
    source: str = ""

    def task(self, name: str) -> TaskParams:
        """The task called ``name`` (case-insensitive)."""
        for key, task in self.tasks.items():
            if key.lower() == name.lower():
                return task
        known = ", ".join(self.tasks) or "none"
        raise UserError(f"unknown task {name!r} (the parameters have: {known})")


def load_params(path: str | Path | None = None) -> StudyParams:
    """Read a parameter file (the format of ``runtime/planning/study.json``).

    Without ``path`` the shipped study parameters are loaded (``runtime/planning/study.json``).
    Errors in the file raise ``UserError`` naming the file and the key path.
    """
    if path is None:
        name = "runtime/planning/study.json"
        text = resources.files("runtime.planning").joinpath("study.json").read_text(encoding="utf-8")
    else:
        name = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise UserError("no such file", file=name) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise UserError(f"cannot read: {exc}", file=name) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"not valid JSON: {exc.msg}", file=name, where=f"line {exc.lineno}") from None
    return parse_params(data, file=name)


def parse_params(data: Any, *, file: str | None = None) -> StudyParams:
    """Validate a decoded parameter file. ``reward`` and ``horizon`` default to the study's."""
    if not isinstance(data, dict):
        raise UserError("expected a JSON object", file=file)
    reward = data.get("reward", 950)
    if not _is_number(reward) or reward < 0:
        raise UserError(f"must be a number ≥ 0, got {reward!r}", file=file, where="reward")
    horizon = data.get("horizon", 4)
    if not isinstance(horizon, int) or isinstance(horizon, bool) or horizon < 1:
        raise UserError(f"must be an integer ≥ 1, got {horizon!r}", file=file, where="horizon")
    tasks_data = data.get("tasks")
    if not isinstance(tasks_data, dict) or not tasks_data:
        raise UserError("missing or empty: expected an object of tasks", file=file, where="tasks")
    tasks = {name: _parse_task(name, t, file) for name, t in tasks_data.items()}
    source = data.get("source", "")
    return StudyParams(MappingProxyType(tasks), float(reward), horizon, str(source))


def _parse_task(name: str, data: Any, file: str | None) -> TaskParams:
    where = f"tasks.{name}"
    if not isinstance(data, dict):
        raise UserError("expected an object with costs and models", file=file, where=where)
    costs = _number_list(data.get("costs"), file, f"{where}.costs", positive=True)
    models_data = data.get("models")
    if not isinstance(models_data, dict) or not models_data:
        raise UserError("missing or empty: expected an object of models", file=file, where=f"{where}.models")
    models = {m: _parse_model(m, md, file, f"{where}.models.{m}") for m, md in models_data.items()}
    return TaskParams(name, costs, MappingProxyType(models))


def _parse_model(name: str, data: Any, file: str | None, where: str) -> ModelParams:
    if not isinstance(data, dict):
        raise UserError("expected an object with predictors and weights", file=file, where=where)
    predictors = data.get("predictors")
    if (
        not isinstance(predictors, list)
        or not all(isinstance(p, str) for p in predictors)
        or tuple(predictors[:3]) != BASE_PREDICTORS
    ):
        raise UserError(
            f"must be a list starting with {list(BASE_PREDICTORS)}, got {predictors!r}",
            file=file,
            where=f"{where}.predictors",
        )
    if len(set(predictors)) != len(predictors):
        raise UserError(f"repeated predictor in {predictors!r}", file=file, where=f"{where}.predictors")
    weights = _number_list(data.get("weights"), file, f"{where}.weights")
    if len(weights) != len(predictors):
        raise UserError(
            f"has {len(weights)} weights for {len(predictors)} predictors", file=file, where=f"{where}.weights"
        )
    optional: dict[str, tuple[float, ...] | None] = {}
    for key in ("p_values", "standard_errors"):
        optional[key] = None
        if data.get(key) is not None:
            values = _number_list(data[key], file, f"{where}.{key}")
            optional[key] = values
            if len(values) != len(predictors):
                raise UserError(
                    f"has {len(values)} values for {len(predictors)} predictors",
                    file=file,
                    where=f"{where}.{key}",
                )
    deviance = data.get("deviance")
    if deviance is not None and not _is_number(deviance):
        raise UserError(f"must be a number, got {deviance!r}", file=file, where=f"{where}.deviance")
    return ModelParams(
        tuple(predictors),
        weights,
        optional["p_values"],
        optional["standard_errors"],
        None if deviance is None else float(deviance),
    )


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _number_list(value: Any, file: str | None, where: str, *, positive: bool = False) -> tuple[float, ...]:
    if not isinstance(value, list) or not value:
        raise UserError(f"must be a non-empty list of numbers, got {value!r}", file=file, where=where)
    for i, v in enumerate(value):
        if not _is_number(v) or (positive and v <= 0):
            kind = "a number > 0" if positive else "a finite number"
            raise UserError(f"must be {kind}, got {v!r}", file=file, where=f"{where}[{i}]")
    return tuple(float(v) for v in value)


# --------------------------------------------------------------------------------------------
# Success probabilities (eq. 3.14) and history features
# --------------------------------------------------------------------------------------------


def _sigmoid(x: np.ndarray) -> np.ndarray:
    e = np.exp(-np.abs(x))
    p: np.ndarray = np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    return p


def success_probability(weights: Sequence[float], profile: float, level: Any, history: Any = None) -> Any:
    """p = 1 / (1 + exp(−β·φ)), φ = [1, profile, level, history feature(s)…] (eq. 3.14).

    ``level`` and ``history`` may be arrays (they broadcast); ``history`` has a trailing axis of
    length F when the weights have F > 1 history terms. Returns a float for scalar input.
    """
    w = np.asarray(weights, dtype=float)
    n_history = w.size - len(BASE_PREDICTORS)
    if n_history < 0:
        raise ValueError(f"need at least {len(BASE_PREDICTORS)} weights (const, profile, action), got {w.size}")
    logit = w[0] + w[1] * float(profile) + w[2] * np.asarray(level, dtype=float)
    if n_history == 0:
        if history is not None:
            raise ValueError("these weights have no history term, but a history feature was given")
    else:
        if history is None:
            raise ValueError(f"these weights have {n_history} history term(s): give the history feature")
        h = np.asarray(history, dtype=float)
        if n_history == 1:
            logit = logit + w[3] * h
        else:
            if h.shape[-1:] != (n_history,):
                raise ValueError(f"history must have a last axis of length {n_history}, got shape {h.shape}")
            logit = logit + h @ w[3:]
    p = _sigmoid(np.asarray(logit, dtype=float))
    return float(p) if p.ndim == 0 else p


def logistic_model(weights: Sequence[float], profile: float) -> ProbFn:
    """The vectorised ``prob(levels, features)`` of eq. 3.14 for one profile."""
    w = tuple(float(x) for x in weights)

    def prob(levels: np.ndarray, features: np.ndarray | None = None) -> np.ndarray:
        return np.asarray(success_probability(w, profile, levels, features), dtype=float)

    return prob


def history_features(
    predictors: Sequence[str], prefix: Sequence[int], action: int, costs: Sequence[float]
) -> tuple[float, ...]:
    """The named history predictors for ``action`` after the executed ``prefix`` (1-based levels).

    trial = len(prefix); cost = Σ costs of the prefix; repetitions = prefix.count(action).
    """
    values = []
    for name in predictors:
        if name == "trial":
            values.append(float(len(prefix)))
        elif name == "cost":
            values.append(float(sum(costs[a - 1] for a in prefix)))
        elif name == "repetitions":
            values.append(float(sum(1 for a in prefix if a == action)))
        else:
            raise ValueError(f"unknown history predictor {name!r} (known: {', '.join(KNOWN_HISTORY_PREDICTORS)})")
    return tuple(values)


# --------------------------------------------------------------------------------------------
# Results and the objective
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanResult:
    """An optimal sequence (1-based levels) and its figures.

    ``probabilities`` are p(a_t, h_t) along the sequence; ``expected_cost`` is O* of eq. 3.5;
    ``failure_probability`` is Π(1 − p(a_t)); ``r_min`` is min_a c(a)/p(a) (first-trial p).
    """

    sequence: tuple[int, ...]
    expected_cost: float
    failure_probability: float
    r_min: float
    reward: float
    model: str
    probabilities: tuple[float, ...] = field(default=(), repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "sequence": list(self.sequence),
            "expected_cost": self.expected_cost,
            "failure_probability": self.failure_probability,
            "r_min": self.r_min,
            "reward": self.reward,
            "model": self.model,
        }


def expected_cost(costs_along: Floats, probs_along: Floats, reward: float) -> float:
    """Eq. 3.5 for a sequence given the cost and success probability of each of its trials."""
    c = np.asarray(costs_along, dtype=float)
    p = np.asarray(probs_along, dtype=float)
    survive = np.cumprod(1.0 - p)  # Π_{τ≤t} (1 − p_τ)
    before = np.concatenate(([1.0], survive[:-1]))  # Π_{τ<t} (1 − p_τ)
    success_at = p * before  # P_t, eq. 3.1
    spent = np.cumsum(c)  # C_t, eq. 3.3
    tail = survive[-1] * spent[-1] if c.size else 0.0  # (1 − Σ P_t) C_T
    return float(np.sum(success_at * (spent - reward)) + tail)


def failure_probability(probs_along: Floats) -> float:
    """Π_t (1 − p(a_t)): the probability that the whole sequence runs without a success."""
    return float(np.prod(1.0 - np.asarray(probs_along, dtype=float)))


def r_min(costs: Floats, probs: Floats) -> float:
    """R_min = min_a c(a)/p(a): R above it gives nondecreasing optimal sequences (theorem 4b)."""
    return float(np.min(np.asarray(costs, dtype=float) / np.asarray(probs, dtype=float)))


def _result(
    costs: np.ndarray, actions: np.ndarray, probs_along: np.ndarray, first_probs: np.ndarray, reward: float, model: str
) -> PlanResult:
    costs_along = costs[actions]
    return PlanResult(
        sequence=tuple((actions + 1).tolist()),
        expected_cost=expected_cost(costs_along, probs_along, reward),
        failure_probability=failure_probability(probs_along),
        r_min=r_min(costs, first_probs),
        reward=float(reward),
        model=model,
        probabilities=tuple(probs_along.tolist()),
    )


# --------------------------------------------------------------------------------------------
# Algorithms
# --------------------------------------------------------------------------------------------


def _select(values: np.ndarray, scale: float) -> np.ndarray | np.intp:
    """Index of the lowest action whose value is within the tie tolerance of the row minimum
    (one index for a single row of values, an array of them for a stack of rows)."""
    best = values.min(axis=-1, keepdims=True)
    choice: np.ndarray | np.intp = np.argmax(values <= best + _TIE_RTOL * (np.abs(best) + scale), axis=-1)
    return choice


def _stage(
    p: np.ndarray, follow: np.ndarray | float, c: np.ndarray, reward: float, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """One backward step over M histories: p (M, N), follow = O* after each h ∪ a (M, N).

    Returns the chosen action and its value (1 − p) O*_next + c − pR for every history.
    """
    values = (1.0 - p) * follow + c[None, :] - p * reward
    choice = _select(values, scale)
    assert isinstance(choice, np.ndarray)  # values is (M, N): one index per history
    return choice, values[np.arange(p.shape[0]), choice]


def _check_inputs(costs: Sequence[float], horizon: int, reward: float) -> np.ndarray:
    c = np.asarray(costs, dtype=float)
    if c.ndim != 1 or c.size == 0 or not np.all(np.isfinite(c)) or np.any(c < 0):
        raise ValueError(f"costs must be a non-empty list of finite numbers ≥ 0, got {costs!r}")
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon must be an integer ≥ 1, got {horizon!r}")
    if not math.isfinite(reward) or reward < 0:
        raise ValueError(f"reward must be a finite number ≥ 0, got {reward!r}")
    return c


def _check_probs(p: np.ndarray, what: str) -> np.ndarray:
    if not np.all((p >= 0) & (p <= 1)):
        raise ValueError(f"{what} must lie in [0, 1]")
    return p


def oassistme(costs: Sequence[float], probs: Floats, horizon: int, reward: float) -> PlanResult:
    """Algorithm 1 (OAssistMe): the optimal sequence for fixed p(a), by eq. 3.7–3.8.

    The recursion x_k = min_a {(1 − p(a)) x_{k−1} + c(a) − p(a)R}, x_0 = 0, is a scalar iteration
    of a concave piecewise-linear map, and O*_k = x_k is monotone in k (lemma 2), so the chosen
    action changes at most a few times. While it stays a, x_k = x*_a + (1 − p(a))^j (x − x*_a)
    with x*_a = c(a)/p(a) − R; we evaluate blocks of iterations at once in that closed form and
    re-check the choice at every one of them (all N actions, vectorised), stopping a block at the
    first iteration where the choice changes. Work O(TN), a handful of numpy calls.
    """
    c = _check_inputs(costs, horizon, reward)
    p = _check_probs(np.asarray(probs, dtype=float), "probabilities")
    if p.shape != c.shape:
        raise ValueError(f"{c.size} costs but {p.size} probabilities")
    if np.any(p <= 0):
        raise ValueError("probabilities must be > 0 for the basic model")
    actions, _value = _basic_backward(c, p, int(horizon), float(reward))
    return _result(c, actions, p[actions], p, reward, "basic")


def _basic_backward(c: np.ndarray, p: np.ndarray, horizon: int, reward: float) -> tuple[np.ndarray, float]:
    """Actions (0-based, in trial order) and O*_T for the basic model."""
    q = 1.0 - p
    b = c - p * reward
    scale = reward + float(np.max(np.abs(c)))
    chosen = np.empty(horizon, dtype=np.intp)  # chosen[k] = action of iteration k+1 = trial T−k
    x, k, block = 0.0, 0, 16
    while k < horizon:
        a = int(_select(q * x + b, scale))
        fixed = b[a] / p[a]
        n = min(block, horizon - k)
        xs = fixed + q[a] ** np.arange(n + 1) * (x - fixed)  # x after j more iterations with a
        xs[0] = x
        picks = _select(q[None, :] * xs[:n, None] + b[None, :], scale)
        changed = np.flatnonzero(picks != a)
        run = int(changed[0]) if changed.size else n  # ≥ 1: picks[0] == a
        chosen[k : k + run] = a
        x = float(q[a] * x + b[a]) if run == 1 else float(xs[run])
        k += run
        block = block * 2 if run == n else 16
    return chosen[::-1].copy(), x


def _trial_backward(c: np.ndarray, probs: np.ndarray, reward: float) -> tuple[np.ndarray, float]:
    """Algorithm 2's backward pass for a (T, N) table p(a, t); returns actions and O*."""
    horizon = probs.shape[0]
    scale = reward + float(np.max(np.abs(c)))
    actions = np.empty(horizon, dtype=np.intp)
    value = 0.0
    for t in range(horizon - 1, -1, -1):
        row = (1.0 - probs[t]) * value + c - probs[t] * reward
        actions[t] = int(_select(row, scale))
        value = float(row[actions[t]])
    return actions, value


def ts_oassistme(costs: Sequence[float], prob: ProbFn, horizon: int, reward: float) -> PlanResult:
    """Algorithm 2 (TS-OAssistMe): p depends on the trial (trials already executed: 0, 1, …)."""
    c = _check_inputs(costs, horizon, reward)
    levels = np.arange(1, c.size + 1)
    trials = np.arange(horizon, dtype=float)[:, None]
    table = _check_probs(np.broadcast_to(prob(levels[None, :], trials), (horizon, c.size)), "probabilities")
    actions, _value = _trial_backward(c, table, float(reward))
    return _result(c, actions, table[np.arange(horizon), actions], table[0], reward, "trial")


#: features(counts (M, N), k) -> array broadcastable to (M, N) or (M, N, F); k = trials executed.
CountFeatures = Callable[[np.ndarray, int], np.ndarray]


def _count_histories(n_actions: int, horizon: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Unordered histories ⟨n(1) … n(N)⟩ of sizes 0 … T−1, and the child index of h ∪ a."""
    total = math.comb(n_actions + horizon - 1, horizon - 1)
    if total > MAX_HISTORIES:
        raise PlanTooLarge(
            f"N = {n_actions}, T = {horizon} needs {total:,} histories "
            f"(more than {MAX_HISTORIES:,}): use a smaller horizon"
        )
    levels = [np.zeros((1, n_actions), dtype=np.int64)]
    children: list[np.ndarray] = []
    eye = np.eye(n_actions, dtype=np.int64)
    for _ in range(horizon - 1):
        grown = (levels[-1][:, None, :] + eye[None, :, :]).reshape(-1, n_actions)
        unique, inverse = np.unique(grown, axis=0, return_inverse=True)
        levels.append(unique)
        children.append(inverse.reshape(-1, n_actions))
    return levels, children


def _counts_dp(
    c: np.ndarray, prob: ProbFn, features: CountFeatures, horizon: int, reward: float, model: str
) -> PlanResult:
    """Algorithms 3 and 4 (and §3.4.4 for order-free features) over unordered histories."""
    n = c.size
    levels = np.arange(1, n + 1)
    scale = reward + float(np.max(np.abs(c)))
    hists, children = _count_histories(n, horizon)
    choice: list[np.ndarray] = [np.empty(0, dtype=np.intp)] * horizon
    probs: list[np.ndarray] = [np.empty((0, n))] * horizon
    value_next = np.zeros(0)
    for k in range(horizon - 1, -1, -1):
        h = hists[k]
        p = _check_probs(np.broadcast_to(prob(levels[None, :], features(h, k)), h.shape), "probabilities")
        follow = value_next[children[k]] if k < horizon - 1 else 0.0
        choice[k], value_next = _stage(p, follow, c, reward, scale)
        probs[k] = p
    actions = np.empty(horizon, dtype=np.intp)
    along = np.empty(horizon)
    row = 0
    for k in range(horizon):
        actions[k] = choice[k][row]
        along[k] = probs[k][row, actions[k]]
        if k < horizon - 1:
            row = int(children[k][row, actions[k]])
    return _result(c, actions, along, probs[0][0], reward, model)


def _named_count_features(names: Sequence[str], c: np.ndarray) -> CountFeatures:
    """Vectorised trial / cost / repetitions features of unordered histories."""
    unknown = [x for x in names if x not in KNOWN_HISTORY_PREDICTORS]
    if unknown or not names:
        raise ValueError(f"unknown history predictor(s) {unknown or list(names)}: give a history_feature")

    def features(counts: np.ndarray, k: int) -> np.ndarray:
        m, n = counts.shape
        columns = []
        for name in names:
            if name == "trial":
                col = np.full((m, 1), float(k))
            elif name == "cost":
                col = (counts @ c)[:, None]
            else:
                col = counts.astype(float)
            columns.append(np.broadcast_to(col, (m, n)))
        return columns[0] if len(columns) == 1 else np.stack(columns, axis=-1)

    return features


def cs_oassistme(costs: Sequence[float], prob: ProbFn, horizon: int, reward: float) -> PlanResult:
    """Algorithm 3 (CS-OAssistMe): p depends on the cost of the history (Σ of earlier costs)."""
    c = _check_inputs(costs, horizon, reward)
    return _counts_dp(c, prob, _named_count_features(("cost",), c), int(horizon), float(reward), "cost")


def rs_oassistme(costs: Sequence[float], prob: ProbFn, horizon: int, reward: float) -> PlanResult:
    """Algorithm 4 (RS-OAssistMe): p(a) depends on how often a was already executed."""
    c = _check_inputs(costs, horizon, reward)
    return _counts_dp(c, prob, _named_count_features(("repetitions",), c), int(horizon), float(reward), "repetition")


def _feature_array(values: Sequence[_FeatureValue] | Sequence[Sequence[_FeatureValue]]) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"the history feature must return a number or a fixed-length list of numbers: {exc}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError("the history feature returned a value that is not finite")
    return arr


def g_oassistme(
    costs: Sequence[float],
    prob: ProbFn,
    feature: HistoryFeature,
    horizon: int,
    reward: float,
    *,
    order_free: bool = False,
    model: str = "general",
) -> PlanResult:
    """§3.4.4 (G-OAssistMe): p(a, φ(h_t, a)) for a feature φ of the executed prefix h_t.

    ``feature(prefix, action)`` gets the prefix as a tuple of 1-based levels (empty for the first
    trial) and the candidate action; it returns a number or a fixed-length list of numbers, which
    ``prob(levels, features)`` turns into probabilities. The prefix is a full ordered history
    (Σ N^t of them, O(N^{T+1})); with ``order_free=True`` (φ depends only on how often each action
    occurs) histories are unordered count tuples as in algorithms 3–4 and φ sees the prefix sorted.
    """
    c = _check_inputs(costs, horizon, reward)
    horizon, reward = int(horizon), float(reward)
    n = c.size
    actions_1 = tuple(range(1, n + 1))
    if order_free:

        def features(counts: np.ndarray, k: int) -> np.ndarray:
            rows = []
            for h in counts:
                prefix = tuple(np.repeat(np.arange(1, n + 1), h).tolist())
                rows.append([feature(prefix, a) for a in actions_1])
            return _feature_array(rows)

        return _counts_dp(c, prob, features, horizon, reward, model)

    total = sum(n**k for k in range(horizon))
    if total > MAX_HISTORIES:
        raise PlanTooLarge(
            f"N = {n}, T = {horizon} needs {total:,} ordered histories "
            f"(more than {MAX_HISTORIES:,}): use a smaller horizon or order_free=True"
        )
    levels = np.arange(1, n + 1)
    scale = reward + float(np.max(np.abs(c)))
    # Histories of size k in lexicographic order: the children of history i are i*N + a.
    prefixes: list[tuple[int, ...]] = [()]
    probs: list[np.ndarray] = []
    for k in range(horizon):
        feats = _feature_array([[feature(pre, a) for a in actions_1] for pre in prefixes])
        shape = (len(prefixes), n)
        probs.append(_check_probs(np.broadcast_to(prob(levels[None, :], feats), shape), "probabilities"))
        if k < horizon - 1:
            prefixes = [(*pre, a) for pre in prefixes for a in actions_1]
    choice: list[np.ndarray] = [np.empty(0, dtype=np.intp)] * horizon
    value_next = np.zeros(0)
    for k in range(horizon - 1, -1, -1):
        p = probs[k]
        follow = value_next.reshape(p.shape) if k < horizon - 1 else 0.0
        choice[k], value_next = _stage(p, follow, c, reward, scale)
    actions = np.empty(horizon, dtype=np.intp)
    along = np.empty(horizon)
    row = 0
    for k in range(horizon):
        actions[k] = choice[k][row]
        along[k] = probs[k][row, actions[k]]
        row = row * n + int(actions[k])
    return _result(c, actions, along, probs[0][0], reward, model)


# --------------------------------------------------------------------------------------------
# Problems: one task, one profile, one model; plan for any R, choose R from a failure tolerance
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Problem:
    """Everything but R: costs, the probability model, the horizon and the history it uses.

    ``history`` is () for the basic model, a tuple of known predictor names (trial, cost,
    repetitions), or a user ``HistoryFeature`` (then ``order_free`` says whether it depends only
    on the action counts of the prefix).
    """

    costs: tuple[float, ...]
    prob: ProbFn
    horizon: int
    model: str = "basic"
    history: tuple[str, ...] | HistoryFeature = ()
    order_free: bool = False

    def plan(self, reward: float) -> PlanResult:
        """The optimal sequence for reward R, with the algorithm the history calls for."""
        c = self.costs
        if callable(self.history):
            return g_oassistme(
                c, self.prob, self.history, self.horizon, reward, order_free=self.order_free, model=self.model
            )
        names = tuple(self.history)
        if not names:
            probs = np.broadcast_to(self.prob(np.arange(1, len(c) + 1), None), (len(c),))
            return replace(oassistme(c, probs, self.horizon, reward), model=self.model)
        if names == ("trial",):
            return replace(ts_oassistme(c, self.prob, self.horizon, reward), model=self.model)
        carr = _check_inputs(c, self.horizon, reward)
        return _counts_dp(
            carr, self.prob, _named_count_features(names, carr), int(self.horizon), float(reward), self.model
        )

    def first_probabilities(self) -> np.ndarray:
        """p(a, ∅) for a = 1 … N: the success probabilities at the first trial."""
        levels = np.arange(1, len(self.costs) + 1)
        if callable(self.history):
            feats = _feature_array([self.history((), int(a)) for a in levels])
        elif self.history:
            feats = np.asarray([history_features(self.history, (), int(a), self.costs) for a in levels])
            feats = feats[:, 0] if feats.shape[1] == 1 else feats
        else:
            feats = None
        return np.broadcast_to(self.prob(levels, feats), levels.shape)

    def r_min(self) -> float:
        return r_min(self.costs, self.first_probabilities())

    def smallest_reward_for_failure(self, max_failure: float, *, rtol: float = 1e-9) -> PlanResult:
        """The plan at the smallest R whose optimal sequence fails with probability ≤ max_failure.

        The failure probability of the optimal sequence is nonincreasing in R (§3.3.3, "Effect of
        R"), a step function: we double R until it meets the tolerance, then bisect to a relative
        ``rtol``. Raises ``UnreachableFailure`` when even a very large R (10^15 × the largest cost,
        where costs no longer matter and the plan maximises the success probability) fails more
        often. For history models monotonicity is not proven; the R returned still meets the
        tolerance and R·(1 − rtol) does not.
        """
        if not 0.0 <= max_failure <= 1.0 or math.isnan(max_failure):
            raise ValueError(f"max_failure must lie in [0, 1], got {max_failure!r}")
        at_zero = self.plan(0.0)
        if at_zero.failure_probability <= max_failure:
            return at_zero
        cap = 1e15 * max(1.0, max(self.costs))
        lo, hi = 0.0, max(1.0, self.r_min())
        best = self.plan(hi)
        while best.failure_probability > max_failure:
            if hi >= cap:
                raise UnreachableFailure(
                    f"failure probability ≤ {max_failure:g} is unreachable: even for R → ∞ the optimal "
                    f"sequence {format_sequence(best.sequence)} fails with probability "
                    f"{best.failure_probability:.6g}"
                )
            lo, hi = hi, min(hi * 2.0, cap)
            best = self.plan(hi)
        while hi - lo > rtol * hi:
            mid = 0.5 * (lo + hi)
            trial = self.plan(mid)
            if trial.failure_probability <= max_failure:
                hi, best = mid, trial
            else:
                lo = mid
        return best


def problem(
    task: TaskParams,
    profile: int,
    horizon: int,
    model: str = "basic",
    *,
    history_feature: HistoryFeature | None = None,
    order_free: bool = False,
) -> Problem:
    """The planning problem for a task, an assessed profile (1–4; 5 is clipped to 4) and a model.

    The model's history predictors pick the algorithm: none → OAssistMe, trial → TS, cost → CS,
    repetitions → RS, several known ones → the unordered-history DP. A ``history_feature``
    replaces the built-in features (any predictor names; G-OAssistMe).
    """
    if isinstance(profile, bool) or not isinstance(profile, (int, np.integer)) or not 1 <= profile <= 5:
        raise ValueError(f"profile must be an integer 1–5, got {profile!r}")
    params = task.model(model)
    history: tuple[str, ...] | HistoryFeature = params.history_predictors
    if history_feature is not None:
        if not params.history_predictors:
            raise ValueError(f"model {model!r} has no history predictor for the history feature")
        history = history_feature
    else:
        unknown = [x for x in params.history_predictors if x not in KNOWN_HISTORY_PREDICTORS]
        if unknown:
            raise UserError(
                f"model {model!r} of task {task.name} uses unknown history predictor(s) "
                f"{', '.join(unknown)}: known are {', '.join(KNOWN_HISTORY_PREDICTORS)}"
            )
    return Problem(
        task.costs, logistic_model(params.weights, min(int(profile), 4)), int(horizon), model, history, order_free
    )


def fixed_problem(costs: Sequence[float], probs: Sequence[float], horizon: int) -> Problem:
    """A basic problem from explicit cost and probability lists (any N)."""
    p = np.asarray(probs, dtype=float)
    if len(costs) != p.size:
        raise ValueError(f"{len(costs)} costs but {p.size} probabilities")

    def prob(levels: np.ndarray, features: np.ndarray | None = None) -> np.ndarray:
        return p[np.asarray(levels, dtype=np.intp) - 1]

    return Problem(tuple(float(x) for x in costs), prob, int(horizon), "basic")


def plan(
    task_params: TaskParams,
    profile: int,
    horizon: int,
    reward: float,
    model: str = "basic",
    *,
    history_feature: HistoryFeature | None = None,
    order_free: bool = False,
) -> PlanResult:
    """The optimal sequence for a task and an assessed profile (what mode "optimal" runs)."""
    return problem(task_params, profile, horizon, model, history_feature=history_feature, order_free=order_free).plan(
        reward
    )


def format_sequence(sequence: Sequence[int]) -> str:
    return "<" + ", ".join(str(a) for a in sequence) + ">"
