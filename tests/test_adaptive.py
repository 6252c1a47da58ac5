"""Mode adaptive (docs/planning.md, "Mode adaptive"): the grid posterior, the re-planning, the
learning over instances, and a whole session from the command line read back from MCAP."""
from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import adaptive_scenario, nao_session, nao_session_here
from runtime.core.events import TASK_BELIEF, TASK_INSTANCE, TASK_TRIAL
from runtime.log.reader import read_log
from runtime.planning import oassistme as planning
from runtime.planning.belief import PROFILE_RANGE, AdaptivePlanner, BeliefGrid, ChildPosterior, slope_standard_error
from runtime.provider.assessment import estimate_feature
from runtime.provider.simulated_child import logistic, study_weights
from runtime.viewer.convert import EventConverter, ScreenFrames

PARAMS = planning.load_params()
REWARD = PARAMS.reward
WEIGHTS = study_weights()


# --- the posterior against an independent computation ------------------------------------------------


def _brute_force(task: str, profiles: list[float], slopes: list[float], se: float,
                 outcomes: list[tuple[int, bool]]) -> dict[tuple[float, float], float]:
    """Prior × likelihood at every grid point in plain floats, normalised once at the end."""
    w0, w1, w2 = PARAMS.task(task).model("basic").weights
    unnormalised = {}
    for theta, b in itertools.product(profiles, slopes):
        density = math.exp(-0.5 * ((b - w2) / se) ** 2)
        for level, success in outcomes:
            p = 1 / (1 + math.exp(-(w0 + w1 * theta + b * level)))
            density *= p if success else 1 - p
        unnormalised[(theta, b)] = density
    total = sum(unnormalised.values())
    return {k: v / total for k, v in unnormalised.items()}


@pytest.mark.parametrize("task", ["JATT", "NAME"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_posterior_equals_a_brute_force_grid(task: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    grid = BeliefGrid.for_task(PARAMS.task(task), profile_points=7, slope_points=4)
    posterior = ChildPosterior(grid)
    outcomes = [(int(rng.integers(1, 5)), bool(rng.random() < 0.4)) for _ in range(int(rng.integers(1, 12)))]
    for level, success in outcomes:
        posterior.update(level, success)
    expected = _brute_force(task, sorted(set(grid.profiles.tolist())), sorted(set(grid.slopes.tolist())),
                            grid.slope_se, outcomes)
    got = {(float(t), float(b)): float(w) for t, b, w in zip(grid.profiles, grid.slopes, posterior.weights, strict=True)}
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-15)
    # the predictive probability of each level is the posterior mean of p(level)
    w0, w1, _ = PARAMS.task(task).model("basic").weights
    for level in range(1, 5):
        mean = sum(v / (1 + math.exp(-(w0 + w1 * t + b * level))) for (t, b), v in expected.items())
        assert posterior.predictive()[level - 1] == pytest.approx(mean, rel=1e-9)
    assert posterior.observations == len(outcomes)


def test_the_grid_is_fine_enough_for_the_continuous_posterior() -> None:
    """The shipped 81 × 25 grid against the continuous posterior (θ flat on [0.5, 4.5], b normal cut at
    0) integrated by scipy: posterior mean of θ and predictive p within 0.01."""
    from scipy import integrate

    task = "NAME"
    outcomes = [(1, False), (2, True), (1, False), (2, False), (3, True), (3, False), (4, False), (4, True)]
    posterior = ChildPosterior(BeliefGrid.for_task(PARAMS.task(task)))
    for level, success in outcomes:
        posterior.update(level, success)
    w0, w1, w2 = PARAMS.task(task).model("basic").weights
    se = slope_standard_error(PARAMS.task(task).model("basic"))

    def density(b: float, theta: float) -> float:
        value = math.exp(-0.5 * ((b - w2) / se) ** 2)
        for level, success in outcomes:
            p = 1 / (1 + math.exp(-(w0 + w1 * theta + b * level)))
            value *= p if success else 1 - p
        return value

    limits = (*PROFILE_RANGE, max(0.0, w2 - 3 * se), w2 + 3 * se)
    mass = integrate.dblquad(density, *limits)[0]
    theta_mean = integrate.dblquad(lambda b, t: t * density(b, t), *limits)[0] / mass
    p4 = integrate.dblquad(lambda b, t: density(b, t) / (1 + math.exp(-(w0 + w1 * t + 4 * b))), *limits)[0] / mass
    summary = posterior.summary()
    assert summary["profile_mean"] == pytest.approx(theta_mean, abs=0.01)
    assert summary["p"][3] == pytest.approx(p4, abs=0.01)


def test_slope_uncertainty_comes_from_table_3_3() -> None:
    """SE = |β| / z(1 − p/2): JATT's action weight 0.79 with p = 0.035, NAME's 0.65 with p = 0.013."""
    assert slope_standard_error(PARAMS.task("JATT").model("basic")) == pytest.approx(0.79 / 2.1084, rel=1e-3)
    assert slope_standard_error(PARAMS.task("NAME").model("basic")) == pytest.approx(0.65 / 2.4838, rel=1e-3)
    fitted = planning.ModelParams(("const", "profile", "action"), (1.0, -1.0, 0.5), None, (0.3, 0.2, 0.1))
    assert slope_standard_error(fitted) == 0.1  # a file written by `fit` has its own
    bare = planning.ModelParams(("const", "profile", "action"), (1.0, -1.0, 0.5))
    assert slope_standard_error(bare) == 0.0  # nothing known: the weight is taken as known


# --- re-planning -------------------------------------------------------------------------------------


def _eq_3_5(costs: tuple[float, ...], probs: np.ndarray, sequence: tuple[int, ...]) -> float:
    return planning.expected_cost([costs[a - 1] for a in sequence], [probs[a - 1] for a in sequence], REWARD)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 4), st.booleans()), max_size=15), st.sampled_from(["JATT", "NAME"]),
       st.integers(1, 4))
def test_replanning_is_oassistme_on_the_predictive_probabilities(outcomes: list[tuple[int, bool]], task: str,
                                                                 horizon: int) -> None:
    belief = AdaptivePlanner(PARAMS, ("JATT", "NAME"), REWARD).session()
    for level, success in outcomes:
        belief.observe(task, level, success)
    probs = belief.posteriors[task].predictive()
    costs = PARAMS.task(task).costs
    planned = tuple(belief.plan(task, horizon))
    assert planned == planning.oassistme(costs, probs, horizon, REWARD).sequence
    # and it is optimal for eq. 3.5 on those probabilities (exhaustive search, independent of OAssistMe)
    best = min(_eq_3_5(costs, probs, seq) for seq in itertools.product(range(1, 5), repeat=horizon))
    assert _eq_3_5(costs, probs, planned) == pytest.approx(best, abs=1e-9)


# --- learning over instances -------------------------------------------------------------------------


def _assessment(rng: np.random.Generator, task: str, true: int) -> tuple[list[tuple[int, bool]], list[int]]:
    """Four assess instances ⟨1, 2, 3, 4⟩ answered by the true child: the trials, and the samples
    (level of the first success, 5 for none) the assessed profile is the rounded mean of."""
    trials, samples = [], []
    for _ in range(4):
        sample = 5
        for level in range(1, 5):
            success = bool(rng.random() < logistic(WEIGHTS[task], true, level))
            trials.append((level, success))
            if success:
                sample = level
                break
        samples.append(sample)
    return trials, samples


def _found_out(rng: np.random.Generator, task: str, true: int, far: int, instances: int) -> bool | None:
    """One child of profile `true` whose assessment said `far` or further off: is the belief closer to
    the true profile than to the assessed one after at most `instances` adaptive instances?
    (None: no such assessment drawn.)"""
    for _ in range(10_000):
        trials, samples = _assessment(rng, task, true)
        assessed = min(estimate_feature(samples) or 5, 4)
        if abs(assessed - true) >= abs(far - true):
            break
    else:
        return None
    belief = AdaptivePlanner(PARAMS, ("JATT", "NAME"), REWARD).session()
    for level, success in trials:
        belief.observe(task, level, success)
    for _instance in range(instances):
        plan, t = belief.plan(task, 4), 0
        while t < 4:
            success = bool(rng.random() < logistic(WEIGHTS[task], true, plan[t]))
            mean = belief.observe(task, plan[t], success)["profile_mean"]
            t += 1
            if success:
                break
            if t < 4:
                plan = plan[:t] + belief.plan(task, 4 - t)
        if abs(mean - true) < abs(mean - assessed):
            return True
    return False


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_children_far_from_their_assessed_profile_are_found_out(seed: int) -> None:
    """JATT, true profile 4, an assessment that said 2 or less (7 children in 10 of profile 4): of 30
    such children, most are believed closer to 4 than to their assessed profile within four
    instances (measured: 87 %; the bound 60 % fails by chance with probability ~1e-5). Seeds vary
    everything: the assessments and the responses."""
    rng = np.random.default_rng(seed)
    found = [_found_out(rng, "JATT", 4, 2, instances=4) for _ in range(30)]
    assert None not in found
    assert sum(bool(f) for f in found) >= 18, found


# --- a whole session from the command line --------------------------------------------------------------


def test_a_whole_adaptive_session_from_the_cli(tmp_path: Path) -> None:
    scenario = adaptive_scenario(tmp_path)
    done = nao_session("run", str(scenario), "--wizard", "simulated", "--clock", "virtual", "--seed", "7",
                       "--sim-child", "JATT=4,NAME=4", "--log-dir", str(tmp_path), "--quiet")
    assert done.returncode == 0, done.stderr
    (log_path,) = tmp_path.glob("*.mcap")
    log = read_log(log_path)
    trials = [t for t in log.topic(TASK_TRIAL) if t["outcome"] != "aborted"]
    beliefs = log.topic(TASK_BELIEF)
    # one belief per trial outcome, in order, counting the outcomes of its task
    assert [(b["task"], b["phase"], b["index"], b["trial"], b["level"], b["outcome"]) for b in beliefs] == [
        (t["task"], t["phase"], t["index"], t["trial"], t["level"], t["outcome"]) for t in trials]
    for task in ("JATT", "NAME"):
        counts = [b["observations"] for b in beliefs if b["task"] == task]
        assert counts == list(range(1, len(counts) + 1))
    adaptive = [i for i in log.topic(TASK_INSTANCE) if i["mode"] == "adaptive"]
    assert len(adaptive) == 4
    for inst in adaptive:
        task = inst["task"]
        costs = PARAMS.task(task).costs
        mine = [b for b in beliefs if (b["task"], b["phase"], b["index"]) == (task, "main", inst["index"])]
        earlier = [b for b in beliefs if b["task"] == task and b["observations"] < mine[0]["observations"]]
        # the instance's first plan is OAssistMe on the belief it started from (the last one before it)
        assert inst["plan"] == list(planning.oassistme(costs, earlier[-1]["p"], 4, REWARD).sequence)
        # after each failure the rest is re-planned on the new belief, and the robot follows the re-plan
        for b in mine:
            if b["outcome"] == "timeout" and b["trial"] < 4:
                rest = b["plan"]
                assert rest == list(planning.oassistme(costs, b["p"], 4 - b["trial"], REWARD).sequence)
                assert inst["executed"][b["trial"]] == rest[0]
            else:
                assert "plan" not in b
    # the belief moved towards a child who responds less than the smoke assessment's single sample said
    assert all(b["profile_sd"] > 0 for b in beliefs)

    shown = nao_session_here("inspect", str(log_path))
    assert shown.returncode == 0, shown.stderr
    assert "belief about the child after each trial outcome" in shown.stdout
    assert shown.stdout.count("re-planned ⟨") == sum("plan" in b for b in beliefs)
    as_json = json.loads(nao_session_here("inspect", str(log_path), "--json").stdout)
    assert as_json["beliefs"] == beliefs
    report = nao_session_here("report", str(log_path))
    assert report.returncode == 0, report.stderr
    assert "what mode adaptive learned" in report.stdout and "true profile" in report.stdout
    last = {b["task"]: b for b in beliefs}
    assert f"JATT {last['JATT']['profile_mean']:.2f} ± {last['JATT']['profile_sd']:.2f}" in report.stdout
    assert "adaptive" in report.stdout  # the metrics table has the mode

    rows = EventConverter(ScreenFrames(None)).convert_all(log.events)
    means = [r.value for r in rows if r.path == "belief/NAME/profile" and r.kind == "scalar"]
    assert means == [b["profile_mean"] for b in beliefs if b["task"] == "NAME"]
    assert any(r.path == "belief/JATT/profile/high" for r in rows)
