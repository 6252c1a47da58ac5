"""Maximum-likelihood fit of the child-response model (thesis eq. 3.14, §3.5.2, table 3.3).

One row per executed trial: ``{"task", "profile", "level", "trial", "cost_before",
"repetitions_before", "success"}`` where ``trial`` is the number of trials already executed in
the instance (0 for the first), ``cost_before`` the sum of the table-3.2 costs of the earlier
actions of the instance and ``repetitions_before`` how often this same level was already
executed in it (SPEC §4). The model is p = 1 / (1 + exp(−β·φ)) with φ = [1, profile, level,
history predictor(s)…]; the weights maximise the Bernoulli likelihood (scipy), standard errors
come from the inverse Fisher information, p-values are two-sided Wald tests, and the deviance is
the residual deviance −2 log L (the saturated model of 0/1 outcomes has log L = 0), as reported
by MATLAB's glmfit for table 3.3.

scipy is imported inside ``fit_logistic`` only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime.core.errors import UserError
from runtime.planning.oassistme import BASE_PREDICTORS, KNOWN_HISTORY_PREDICTORS

#: The study's models (table 3.3) and the history predictors each adds.
MODEL_HISTORY: Mapping[str, tuple[str, ...]] = {
    "basic": (),
    "trial": ("trial",),
    "cost": ("cost",),
    "repetition": ("repetitions",),
}
#: Row key holding each predictor.
ROW_KEYS: Mapping[str, str] = {
    "profile": "profile",
    "action": "level",
    "trial": "trial",
    "cost": "cost_before",
    "repetitions": "repetitions_before",
}
_SEPARATION_LIMIT = 30.0  # |β| beyond this means the likelihood has no finite maximum


@dataclass(frozen=True)
class FitResult:
    """Weights β in the order of ``predictors``, with standard errors, Wald p-values, deviance."""

    weights: tuple[float, ...]
    standard_errors: tuple[float, ...]
    p_values: tuple[float, ...]
    deviance: float
    n: int
    predictors: tuple[str, ...] = BASE_PREDICTORS
    converged: bool = True

    def to_model_json(self) -> dict[str, Any]:
        """A model entry for a parameter file (``tasks.<T>.models.<name>`` of study.json)."""
        return {
            "predictors": list(self.predictors),
            "weights": list(self.weights),
            "standard_errors": list(self.standard_errors),
            "p_values": list(self.p_values),
            "deviance": self.deviance,
            "n": self.n,
        }


def model_predictors(model: str | Sequence[str]) -> tuple[str, ...]:
    """All predictors of a model name (basic/trial/cost/repetition) or of a list of history ones."""
    if isinstance(model, str):
        if model not in MODEL_HISTORY:
            raise UserError(f"unknown model {model!r} (known: {', '.join(MODEL_HISTORY)})", where="model")
        return BASE_PREDICTORS + MODEL_HISTORY[model]
    history = tuple(model)
    unknown = [h for h in history if h not in KNOWN_HISTORY_PREDICTORS]
    if unknown or len(set(history)) != len(history):
        raise UserError(
            f"history predictors must be distinct ones of {', '.join(KNOWN_HISTORY_PREDICTORS)}, got {list(history)}",
            where="model",
        )
    return BASE_PREDICTORS + history


def design_matrix(rows: Sequence[Mapping[str, Any]], predictors: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """X (n × len(predictors), first column 1) and y (0/1) from trial rows."""
    x = np.empty((len(rows), len(predictors)))
    y = np.empty(len(rows))
    for i, row in enumerate(rows):
        x[i, 0] = 1.0
        for j, name in enumerate(predictors[1:], start=1):
            key = ROW_KEYS[name]
            value = row.get(key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise UserError(f"must be a finite number, got {value!r}", where=f"rows[{i}].{key}")
            x[i, j] = value
        success = row.get("success")
        if not isinstance(success, bool) and success not in (0, 1):
            raise UserError(f"must be true or false, got {success!r}", where=f"rows[{i}].success")
        y[i] = float(success)
    return x, y


def _select_task(rows: Iterable[Mapping[str, Any]], task: str | None) -> list[Mapping[str, Any]]:
    rows = list(rows)
    if task is not None:
        return [r for r in rows if str(r.get("task", "")).lower() == task.lower()]
    tasks = sorted({str(r.get("task")) for r in rows if r.get("task") is not None})
    if len(tasks) > 1:
        raise UserError(f"the rows mix tasks {', '.join(tasks)}: fit one task at a time", where="task")
    return rows


def fit_logistic(
    rows: Iterable[Mapping[str, Any]], model: str | Sequence[str] = "basic", *, task: str | None = None
) -> FitResult:
    """Fit eq. 3.14 by maximum likelihood on trial rows (of one task, or of ``task``)."""
    from scipy import optimize, special, stats

    predictors = model_predictors(model)
    selected = _select_task(rows, task)
    x, y = design_matrix(selected, predictors)
    n, k = x.shape
    if n <= k:
        raise UserError(f"{n} trials are too few to fit {k} weights", where="rows")
    if y.min() == y.max():
        what = "success" if y[0] else "failure"
        raise UserError(f"every trial is a {what}: the logistic model has no finite fit", where="rows")
    for j, name in enumerate(predictors[1:], start=1):
        if np.ptp(x[:, j]) == 0:
            raise UserError(f"predictor {name} ({ROW_KEYS[name]}) has the same value in every trial", where="rows")
    if np.linalg.matrix_rank(x) < k:
        raise UserError(f"predictors {', '.join(predictors[1:])} are collinear in these trials", where="rows")

    def nll(beta: np.ndarray) -> float:
        z = x @ beta
        return float(np.sum(np.logaddexp(0.0, z) - y * z))

    def grad(beta: np.ndarray) -> np.ndarray:
        gradient: np.ndarray = x.T @ (special.expit(x @ beta) - y)  # expit is a ufunc: typed as returning Any
        return gradient

    def hess(beta: np.ndarray) -> np.ndarray:
        p = special.expit(x @ beta)
        hessian: np.ndarray = (x.T * (p * (1.0 - p))) @ x
        return hessian

    res = optimize.minimize(
        nll, np.zeros(k), jac=grad, hess=hess, method="Newton-CG", options={"xtol": 1e-12, "maxiter": 500}
    )
    beta = res.x
    stationary = bool(res.success) or float(np.max(np.abs(grad(beta)))) <= 1e-6 * n
    converged = stationary and bool(np.all(np.abs(beta) < _SEPARATION_LIMIT))
    try:
        cov = np.linalg.inv(hess(beta))
        se = np.sqrt(np.diag(cov))
    except np.linalg.LinAlgError:
        se = np.full(k, np.inf)
        converged = False
    with np.errstate(divide="ignore", invalid="ignore"):
        p_values = 2.0 * stats.norm.sf(np.abs(beta / se))
    return FitResult(
        weights=tuple(beta.tolist()),
        standard_errors=tuple(se.tolist()),
        p_values=tuple(np.nan_to_num(p_values, nan=1.0).tolist()),
        deviance=2.0 * nll(beta),
        n=n,
        predictors=predictors,
        converged=converged,
    )
