"""Learning the child during the session (thesis §6.2.1): an exact grid posterior per task, and
OAssistMe re-planned on its predictive success probabilities (mode 'adaptive').

The child's response model is the study's basic model (eq. 3.14, table 3.3),

    p(l | θ, b) = σ(β_0 + β_1 θ + b l),

with two things uncertain for each child and task (docs/planning.md says why these two):

* θ, the child's profile on the model's continuous scale: flat on [0.5, 4.5] (the four fitted
  categories, each with its rounding half) before the first trial. Every trial of the task —
  the assessment's four ⟨1, 2, 3, 4⟩ instances first — updates it, so the belief the main phase
  starts from is what the assessment showed (its rounded mean is the assessed profile);
* b, the child's action weight: normal around β_2 with the parameter file's standard error
  (table 3.3's p-values give it: SE = |β| / z_{1−p/2}), kept ≥ 0 (more assistance never lowers
  the chance of a response: the thesis's p(1) < … < p(N)).

β_0 and β_1 stay at their estimates: for one child they only fix where its intercept
β_0 + β_1 θ lies, and the flat prior on θ already covers every intercept the study's children
had (their standard errors without the covariance, which table 3.3 does not give, would only
smear that range further).

The posterior is computed exactly on the product grid (81 values of θ × 25 of b): each outcome
multiplies it by p or 1 − p at every grid point (in logs, renormalised). The predictive success
probability of level l is the posterior mean of p(l | θ, b). Both are a few thousand numbers:
update plus re-plan take tens of microseconds (`make bench`: `planning.adaptive.*`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from runtime.planning.oassistme import ModelParams, StudyParams, TaskParams, oassistme

PROFILE_RANGE = (0.5, 4.5)  # the support of θ: profiles 1–4, each with its rounding half
PROFILE_POINTS = 81  # grid step 0.05 on the profile scale
SLOPE_POINTS = 25
SLOPE_SPREAD = 3.0  # the grid of b covers β_2 ± 3 SE (cut at 0)


def slope_standard_error(model: ModelParams) -> float:
    """The standard error of the action weight: the file's, else from its two-sided Wald p-value,
    else 0 (the weight is then taken as known and only the profile is learned)."""
    index = model.predictors.index("action")
    if model.standard_errors is not None:
        return float(model.standard_errors[index])
    if model.p_values is not None:
        p = model.p_values[index]
        if 0.0 < p < 1.0:
            return abs(model.weights[index]) / NormalDist().inv_cdf(1.0 - p / 2.0)
    return 0.0


@dataclass(frozen=True)
class BeliefGrid:
    """What every child's posterior for one task shares: the grid, the prior, log p and log(1 − p)."""

    task: str
    costs: tuple[float, ...]
    weights: tuple[float, float, float]
    slope_se: float
    profiles: np.ndarray  # (G,) θ of each grid point
    slopes: np.ndarray  # (G,) b of each grid point
    log_prior: np.ndarray  # (G,) normalised
    prob: np.ndarray  # (N, G) p(l | θ, b), l = 1..N
    log_p: np.ndarray  # (N, G)
    log_q: np.ndarray  # (N, G) log(1 − p)

    @classmethod
    def for_task(
        cls,
        task: TaskParams,
        *,
        profile_points: int = PROFILE_POINTS,
        slope_points: int = SLOPE_POINTS,
        slope_se: float | None = None,
    ) -> BeliefGrid:
        model = task.model("basic")
        w0, w1, w2 = (float(w) for w in model.weights[:3])
        se = slope_standard_error(model) if slope_se is None else slope_se
        theta = np.linspace(*PROFILE_RANGE, profile_points)
        if se > 0:
            slope = np.linspace(max(0.0, w2 - SLOPE_SPREAD * se), w2 + SLOPE_SPREAD * se, slope_points)
            slope_log_prior = -0.5 * ((slope - w2) / se) ** 2
        else:
            slope, slope_log_prior = np.array([w2]), np.zeros(1)
        profiles, slopes = (a.ravel() for a in np.meshgrid(theta, slope, indexing="ij"))
        log_prior = np.repeat(np.zeros(theta.size), slope.size) + np.tile(slope_log_prior, theta.size)
        log_prior -= _logsumexp(log_prior)
        levels = np.arange(1, task.n_actions + 1, dtype=float)[:, None]
        z = w0 + w1 * profiles[None, :] + slopes[None, :] * levels
        # log σ(z) and log(1 − σ(z)) = log σ(−z), without overflow for large |z|
        log_p, log_q = -np.logaddexp(0.0, -z), -np.logaddexp(0.0, z)
        return cls(task.name, task.costs, (w0, w1, w2), se, profiles, slopes, log_prior, np.exp(log_p), log_p, log_q)

    @property
    def n_actions(self) -> int:
        return len(self.costs)


P_FLOOR = 1e-12  # a success probability below it is no chance at all, and c / p must stay finite


def _logsumexp(x: np.ndarray) -> float:
    top = float(np.max(x))
    return top + math.log(float(np.sum(np.exp(x - top))))


class ChildPosterior:
    """One child's belief about its response model in one task, updated by every trial outcome."""

    def __init__(self, grid: BeliefGrid) -> None:
        self.grid = grid
        self.log_post = grid.log_prior.copy()
        self.observations = 0
        self._weights: np.ndarray = np.exp(self.log_post)

    def update(self, level: int, success: bool) -> None:
        """Bayes' rule for one trial: level l (1-based) succeeded or timed out."""
        if not 1 <= level <= self.grid.n_actions:
            raise ValueError(f"level must be 1..{self.grid.n_actions}, got {level}")
        self.log_post = self.log_post + (self.grid.log_p if success else self.grid.log_q)[level - 1]
        self.log_post -= _logsumexp(self.log_post)
        self._weights = np.asarray(np.exp(self.log_post))
        self.observations += 1

    @property
    def weights(self) -> np.ndarray:
        """Posterior probability of every grid point (sums to 1)."""
        return self._weights

    def predictive(self) -> np.ndarray:
        """P(success | level l, the outcomes so far) for l = 1..N: the posterior mean of p(l),
        kept within [P_FLOOR, 1]: with extreme weights the sum may round to just above 1, or a
        posterior that has left every grid point giving p > 0 to exactly 0, which no plan takes."""
        predicted: np.ndarray = np.clip(self.grid.prob @ self._weights, P_FLOOR, 1.0)
        return predicted

    def plan(self, horizon: int, reward: float) -> list[int]:
        """OAssistMe (algorithm 1) on the predictive probabilities, for the trials that remain."""
        return list(oassistme(self.grid.costs, self.predictive(), horizon, reward).sequence)

    def summary(self) -> dict[str, Any]:
        """Mean and standard deviation of θ and b, the predictive p(l), and how many outcomes."""
        w, grid = self._weights, self.grid
        profile_mean = float(w @ grid.profiles)
        slope_mean = float(w @ grid.slopes)
        profile_sd = math.sqrt(max(0.0, float(w @ (grid.profiles - profile_mean) ** 2)))
        slope_sd = math.sqrt(max(0.0, float(w @ (grid.slopes - slope_mean) ** 2)))
        return {  # unrounded: a reader can re-plan from the logged p exactly
            "observations": self.observations,
            "profile_mean": profile_mean,
            "profile_sd": profile_sd,
            "action_weight_mean": slope_mean,
            "action_weight_sd": slope_sd,
            "p": [float(p) for p in self.predictive()],
        }


class AdaptivePlanner:
    """The prior grids of the tasks (built once per parameter file, shared by all sessions)."""

    def __init__(self, params: StudyParams, tasks: tuple[str, ...], reward: float) -> None:
        self.reward = reward
        self.grids = {name: BeliefGrid.for_task(params.task(name)) for name in tasks}

    def session(self) -> SessionBelief:
        return SessionBelief(self)

    def check(self) -> None:
        """A ValueError if some level of some task has (almost) no chance of success before any
        outcome is seen: the parameters are no model of a child a session could plan for."""
        for name, grid in self.grids.items():
            prior = grid.prob @ np.exp(grid.log_prior)
            for level, p in enumerate(prior, start=1):
                if not p >= P_FLOOR:
                    raise ValueError(f"task {name}, level {level}: a success probability of {p:.3g} before any outcome")


class SessionBelief:
    """One session's posteriors, one per task: they carry from each instance to the next
    (the `Learner` of `runtime.provider.modes`)."""

    def __init__(self, planner: AdaptivePlanner) -> None:
        self._planner = planner
        self.posteriors = {task: ChildPosterior(grid) for task, grid in planner.grids.items()}

    def observe(self, task: str, level: int, success: bool) -> dict[str, Any]:
        posterior = self.posteriors[task]
        posterior.update(level, success)
        return posterior.summary()

    def plan(self, task: str, horizon: int) -> list[int]:
        return self.posteriors[task].plan(horizon, self._planner.reward)
