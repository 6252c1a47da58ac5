"""Optimal action sequences (thesis chapter 3): every algorithm against exhaustive search, the
properties of §3.3.3, the study's parameters, choosing R from a failure tolerance, the `plan`
command, and the logistic fit.

The reference here is independent of runtime.planning.oassistme: eq. 3.5 exactly as printed (with
1 − Σ P_t), the logistic function written out, and all N^T sequences enumerated.
"""
from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from runtime.cli import main as cli

from runtime.planning import oassistme as planning
from runtime.core.errors import UserError
from runtime.analysis.fitting import fit_logistic, model_predictors

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------------------------------------
# Independent reference
# ------------------------------------------------------------------------------------------


def objective(seq, costs, probs_along, reward):
    """Eq. 3.5 as printed: Σ P_t (C_t − R) + (1 − Σ P_t) C_T."""
    total, survive, spent, sum_p = 0.0, 1.0, 0.0, 0.0
    for a, p in zip(seq, probs_along):
        spent += costs[a - 1]
        success_here = p * survive
        total += success_here * (spent - reward)
        sum_p += success_here
        survive *= 1.0 - p
    return total + (1.0 - sum_p) * spent


def probs_along(seq, prob_of):
    return [prob_of(seq[:t], seq[t]) for t in range(len(seq))]


def exhaustive(costs, prob_of, horizon, reward):
    """All N^T sequences with their eq.-3.5 cost, sorted by cost then lexicographically."""
    n = len(costs)
    out = []
    for seq in itertools.product(range(1, n + 1), repeat=horizon):
        out.append((objective(seq, costs, probs_along(seq, prob_of), reward), seq))
    out.sort()
    return out


def logistic(z):
    return 1.0 / (1.0 + math.exp(-z))


def scale_of(costs, reward):
    return reward + max(costs) * 4 + 1.0


def check_against_exhaustive(result, costs, prob_of, horizon, reward):
    ranked = exhaustive(costs, prob_of, horizon, reward)
    best_value, best_seq = ranked[0]
    tol = 2e-9 * horizon * scale_of(costs, reward)  # near-ties go to the lower action
    assert len(result.sequence) == horizon
    assert all(1 <= a <= len(costs) for a in result.sequence)
    own = objective(result.sequence, costs, probs_along(result.sequence, prob_of), reward)
    assert own == pytest.approx(best_value, abs=tol)
    assert result.expected_cost == pytest.approx(best_value, abs=tol)
    ps = probs_along(result.sequence, prob_of)
    assert result.probabilities == pytest.approx(ps, abs=1e-12)
    assert result.failure_probability == pytest.approx(math.prod(1 - p for p in ps), abs=1e-12)
    assert result.reward == reward
    unique = len(ranked) == 1 or ranked[1][0] - best_value > 1e-6 * scale_of(costs, reward)
    if unique:
        assert result.sequence == best_seq
    else:  # ties: the lexicographically smallest optimal sequence
        assert result.sequence <= max(s for v, s in ranked if v - best_value <= 1e-6 * scale_of(costs, reward))


# ------------------------------------------------------------------------------------------
# Strategies
# ------------------------------------------------------------------------------------------

sizes = st.tuples(st.integers(1, 4), st.integers(1, 4))
rewards = st.floats(0.0, 3000.0, allow_nan=False)


@st.composite
def basic_case(draw, distinct=False):
    n, horizon = draw(sizes)
    costs = draw(st.lists(st.floats(1.0, 100.0), min_size=n, max_size=n, unique=distinct))
    probs = sorted(draw(st.lists(st.floats(0.02, 0.98), min_size=n, max_size=n, unique=distinct)))
    return costs, probs, horizon, draw(rewards)


@st.composite
def logistic_case(draw, history_scale=1.0):
    n, horizon = draw(sizes)
    costs = draw(st.lists(st.floats(1.0, 100.0), min_size=n, max_size=n))
    w = [draw(st.floats(-3, 3)), draw(st.floats(-1.5, 1.5)), draw(st.floats(-1, 1.5)),
         draw(st.floats(-1.5, 1.5)) * history_scale]
    profile = draw(st.integers(1, 4))
    return costs, w, profile, horizon, draw(rewards)


def reference_prob(w, profile, feature):
    """prob_of(prefix, action) for weights w and a feature(prefix, action)."""
    def prob_of(prefix, action):
        return logistic(w[0] + w[1] * profile + w[2] * action + w[3] * feature(prefix, action))
    return prob_of


TRIAL = lambda prefix, a: len(prefix)                                      # noqa: E731
COST = lambda costs: (lambda prefix, a: sum(costs[x - 1] for x in prefix))  # noqa: E731
REPS = lambda prefix, a: prefix.count(a)                                   # noqa: E731
LAST = lambda prefix, a: float(prefix[-1]) if prefix else 0.0              # noqa: E731 (order matters)
AGAIN = lambda prefix, a: 1.0 if prefix and prefix[-1] == a else 0.0       # noqa: E731 (order matters)


# ------------------------------------------------------------------------------------------
# Every algorithm against exhaustive search
# ------------------------------------------------------------------------------------------


@SETTINGS
@given(basic_case())
def test_oassistme_matches_exhaustive_search(case):
    costs, probs, horizon, reward = case
    result = planning.oassistme(costs, probs, horizon, reward)
    check_against_exhaustive(result, costs, lambda prefix, a: probs[a - 1], horizon, reward)
    assert result.model == "basic"
    assert result.r_min == pytest.approx(min(c / p for c, p in zip(costs, probs)))


@SETTINGS
@given(logistic_case())
def test_trial_sensitive_matches_exhaustive_search(case):
    costs, w, profile, horizon, reward = case
    result = planning.ts_oassistme(costs, planning.logistic_model(w, profile), horizon, reward)
    check_against_exhaustive(result, costs, reference_prob(w, profile, TRIAL), horizon, reward)


@SETTINGS
@given(logistic_case(history_scale=0.03))
def test_cost_sensitive_matches_exhaustive_search(case):
    costs, w, profile, horizon, reward = case
    result = planning.cs_oassistme(costs, planning.logistic_model(w, profile), horizon, reward)
    check_against_exhaustive(result, costs, reference_prob(w, profile, COST(costs)), horizon, reward)


@SETTINGS
@given(logistic_case())
def test_repetition_sensitive_matches_exhaustive_search(case):
    costs, w, profile, horizon, reward = case
    result = planning.rs_oassistme(costs, planning.logistic_model(w, profile), horizon, reward)
    check_against_exhaustive(result, costs, reference_prob(w, profile, REPS), horizon, reward)


@SETTINGS
@given(logistic_case(), st.sampled_from(["last", "again"]))
def test_general_history_feature_matches_exhaustive_search(case, which):
    costs, w, profile, horizon, reward = case
    feature = {"last": LAST, "again": AGAIN}[which]
    result = planning.g_oassistme(costs, planning.logistic_model(w, profile), feature, horizon, reward)
    check_against_exhaustive(result, costs, reference_prob(w, profile, feature), horizon, reward)
    assert result.model == "general"


@SETTINGS
@given(logistic_case(), st.floats(-1, 1))
def test_general_case_with_two_features_and_order_free_histories(case, w4):
    costs, w, profile, horizon, reward = case
    weights = w + [w4]

    def distinct(prefix, a):  # depends on the counts only: (distinct levels so far, a seen before)
        return (len(set(prefix)), 1.0 if a in prefix else 0.0)

    def prob_of(prefix, a):
        f = distinct(prefix, a)
        return logistic(weights[0] + weights[1] * profile + weights[2] * a + weights[3] * f[0] + weights[4] * f[1])

    for order_free in (False, True):
        result = planning.g_oassistme(costs, planning.logistic_model(weights, profile), distinct, horizon, reward,
                                      order_free=order_free)
        check_against_exhaustive(result, costs, prob_of, horizon, reward)


@SETTINGS
@given(logistic_case(history_scale=0.5), st.floats(-0.02, 0.02), st.floats(-1, 1))
def test_all_three_predictors_together_match_exhaustive_search(case, w_cost, w_reps):
    """A model with trial, cost and repetitions at once (appendix B's "all predictors")."""
    costs, w, profile, horizon, reward = case
    weights = w + [w_cost, w_reps]
    task = planning.TaskParams("X", tuple(costs), {"all": planning.ModelParams(
        ("const", "profile", "action", "trial", "cost", "repetitions"), tuple(weights))})
    result = planning.plan(task, profile, horizon, reward, "all")

    def prob_of(prefix, a):
        z = (weights[0] + weights[1] * profile + weights[2] * a + weights[3] * len(prefix)
             + weights[4] * sum(costs[x - 1] for x in prefix) + weights[5] * prefix.count(a))
        return logistic(z)

    check_against_exhaustive(result, costs, prob_of, horizon, reward)
    assert result.model == "all"


@SETTINGS
@given(logistic_case(history_scale=0.03))
def test_extensions_agree_with_the_general_case_on_their_own_features(case):
    costs, w, profile, horizon, reward = case
    prob = planning.logistic_model(w, profile)
    for special, feature in ((planning.ts_oassistme, TRIAL), (planning.cs_oassistme, COST(costs)),
                             (planning.rs_oassistme, REPS)):
        a = special(costs, prob, horizon, reward)
        b = planning.g_oassistme(costs, prob, feature, horizon, reward)
        assert a.expected_cost == pytest.approx(b.expected_cost, abs=1e-9 * scale_of(costs, reward))
    # with no history effect every extension is the basic algorithm
    flat = [w[0], w[1], w[2], 0.0]
    base = planning.oassistme(costs, [logistic(flat[0] + flat[1] * profile + flat[2] * a)
                                      for a in range(1, len(costs) + 1)], horizon, reward)
    for special in (planning.ts_oassistme, planning.cs_oassistme, planning.rs_oassistme):
        assert special(costs, planning.logistic_model(flat, profile), horizon, reward).sequence == base.sequence


def literal_algorithm_1(costs, probs, horizon, reward):
    """Algorithm 1 line by line (argmin = first minimum), with the margin of every choice."""
    c, p = np.asarray(costs), np.asarray(probs)
    o_part = c - p * reward
    o = o_part.copy()
    seq, margins = [int(np.argmin(o))], [np.sort(o)[1] - np.min(o) if o.size > 1 else np.inf]
    best = float(np.min(o))
    for _ in range(horizon - 1):
        o = (1 - p) * best + o_part
        seq.insert(0, int(np.argmin(o)))
        margins.append(np.sort(o)[1] - np.min(o) if o.size > 1 else np.inf)
        best = float(np.min(o))
    return tuple(a + 1 for a in seq), best, min(margins)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 10), st.integers(1, 400), st.data())
def test_vectorised_oassistme_equals_algorithm_1_for_long_horizons(n, horizon, data):
    costs = data.draw(st.lists(st.floats(0.5, 100.0), min_size=n, max_size=n))
    probs = data.draw(st.lists(st.floats(0.01, 0.99), min_size=n, max_size=n))
    reward = data.draw(rewards)
    seq, value, margin = literal_algorithm_1(costs, probs, horizon, reward)
    result = planning.oassistme(costs, probs, horizon, reward)
    # near-ties (relative 1e-9) go to the lower action, which may cost up to that much per trial
    tol = 2e-9 * horizon * (abs(value) + scale_of(costs, reward))
    assert result.expected_cost == pytest.approx(value, abs=tol)
    if margin > 1e-7 * scale_of(costs, reward):
        assert result.sequence == seq


def test_long_horizon_result_is_well_formed():
    rng = np.random.default_rng(7)
    costs, probs = rng.uniform(1, 100, 10), np.sort(rng.uniform(0.01, 0.99, 10))
    result = planning.oassistme(costs, probs, 10_000, 950.0)
    assert len(result.sequence) == 10_000 and set(result.sequence) <= set(range(1, 11))
    seq, value, _ = literal_algorithm_1(costs, probs, 10_000, 950.0)
    assert result.sequence == seq
    assert result.expected_cost == pytest.approx(value, rel=1e-9)


# ------------------------------------------------------------------------------------------
# Ties resolve to the lower action
# ------------------------------------------------------------------------------------------


def test_exact_tie_takes_the_lower_action():
    # c − pR: 1 − 0.25·4 = 0 = 2 − 0.5·4
    assert planning.oassistme([1.0, 2.0], [0.25, 0.5], 1, 4.0).sequence == (1,)
    # the same tie seen from the other side of the scale
    assert planning.oassistme([2.0, 1.0], [0.5, 0.25], 1, 4.0).sequence == (1,)


@SETTINGS
@given(st.floats(1, 50), st.floats(0.05, 0.9), st.floats(0, 2000), st.integers(1, 6))
def test_duplicate_actions_never_pick_the_higher_copy(c, p, reward, horizon):
    costs, probs = [c, c, c + 10], [p, p, min(p + 0.09, 0.99)]
    assert 2 not in planning.oassistme(costs, probs, horizon, reward).sequence
    prob = planning.logistic_model([0.0, 0.0, 0.0, 0.3], 1)  # every level alike, trial matters
    assert set(planning.ts_oassistme([c, c], prob, horizon, reward).sequence) == {1}


def test_ties_are_deterministic_for_the_all_tied_uniform_example():
    """In fig. 3.9's uniform example every c(a)/p(a) is 100: all lines meet at the fixed point."""
    costs, probs = [12.5, 37.5, 62.5, 87.5], [0.125, 0.375, 0.625, 0.875]
    first = planning.oassistme(costs, probs, 3000, 950.0)
    assert all(planning.oassistme(costs, probs, 3000, 950.0) == first for _ in range(3))
    seq = first.sequence
    assert list(seq) == sorted(seq) and seq[-4:] == (4, 4, 4, 4)


# ------------------------------------------------------------------------------------------
# §3.3.3: lemmas 1–2, theorems 3–4, the effect of R
# ------------------------------------------------------------------------------------------


@st.composite
def ordered_case(draw):
    """p(1) < … < p(N), distinct positive costs (the assumptions of §3.3.1)."""
    n = draw(st.integers(2, 5))
    probs = sorted(draw(st.lists(st.floats(0.05, 0.95), min_size=n, max_size=n, unique=True)))
    assume(min(np.diff(probs)) > 1e-3)
    costs = draw(st.lists(st.floats(1.0, 100.0), min_size=n, max_size=n, unique=True))
    return costs, probs


def optimal_values(costs, probs, reward, horizons):
    return [planning.oassistme(costs, probs, t, reward).expected_cost for t in horizons]


@SETTINGS
@given(ordered_case(), st.floats(0.02, 0.98), st.booleans())
def test_lemmas_1_and_2_and_theorems_3_and_4(case, fraction, above):
    costs, probs = case
    rmin = min(c / p for c, p in zip(costs, probs))
    reward = rmin / fraction if above else rmin * fraction  # case (b) above R_min, (a) below
    limit = rmin - reward
    tol = 1e-9 * (reward + rmin)
    values = optimal_values(costs, probs, reward, range(1, 13))
    for t, (now, nxt) in enumerate(zip(values, values[1:]), start=1):
        if above:  # (b): 0 > O*_T > R_min − R, strictly decreasing
            assert limit - tol < now < 0
            assert nxt <= now + tol
            assert nxt < now or abs(now - limit) < 1e-6 * (reward + rmin)
        else:      # (a): 0 < O*_T < R_min − R, strictly increasing
            assert 0 < now < limit + tol
            assert nxt >= now - tol
            assert nxt > now or abs(now - limit) < 1e-6 * (reward + rmin)
    # theorem 3: O*_T → R_min − R
    far = planning.oassistme(costs, probs, 3000, reward).expected_cost
    assert far == pytest.approx(limit, abs=1e-6 * (reward + rmin))
    # theorem 4: optimal sequences are monotone, nondecreasing in (b), nonincreasing in (a)
    for horizon in (2, 4, 7, 12):
        seq = list(planning.oassistme(costs, probs, horizon, reward).sequence)
        assert seq == (sorted(seq) if above else sorted(seq, reverse=True))


def test_case_c_reward_equal_to_r_min_gives_zero_cost_and_constant_sequences():
    costs, probs = [1.0, 3.0, 7.0], [0.25, 0.5, 0.875]  # c/p = 4, 6, 8: R_min = 4, exact in binary
    for horizon in (1, 2, 5, 20):
        result = planning.oassistme(costs, probs, horizon, 4.0)
        assert result.expected_cost == pytest.approx(0.0, abs=1e-12)
        assert len(set(result.sequence)) == 1


@SETTINGS
@given(ordered_case(), st.integers(1, 8))
def test_longer_horizons_prepend_to_the_shorter_optimal_sequence(case, horizon):
    """Eq. 3.8: Π*_T = ⟨a, Π*_{T−1}⟩."""
    costs, probs = case
    reward = 2 * min(c / p for c, p in zip(costs, probs))
    short = planning.oassistme(costs, probs, horizon, reward).sequence
    assert planning.oassistme(costs, probs, horizon + 1, reward).sequence[1:] == short


@SETTINGS
@given(ordered_case(), st.integers(1, 6), st.lists(st.floats(0, 5000), min_size=2, max_size=6))
def test_higher_reward_gives_higher_actions_and_lower_failure(case, horizon, rs):
    costs, probs = case
    rs = sorted(rs)
    results = [planning.oassistme(costs, probs, horizon, r) for r in rs]
    for lo, hi in zip(results, results[1:]):
        assert all(b >= a for a, b in zip(lo.sequence, hi.sequence))
        assert hi.failure_probability <= lo.failure_probability + 1e-15


# ------------------------------------------------------------------------------------------
# Choosing R from a failure tolerance
# ------------------------------------------------------------------------------------------


@SETTINGS
@given(ordered_case(), st.integers(1, 6), st.floats(0, 1))
def test_smallest_reward_for_failure_is_the_smallest(case, horizon, x):
    costs, probs = case
    problem = planning.fixed_problem(costs, probs, horizon)
    floor = (1 - max(probs)) ** horizon  # R → ∞: always the most likely action
    if x < floor * (1 - 1e-9):
        with pytest.raises(planning.UnreachableFailure, match="unreachable"):
            problem.smallest_reward_for_failure(x)
        return
    assume(x > floor * (1 + 1e-9))
    result = problem.smallest_reward_for_failure(x)
    assert result.failure_probability <= x
    assert result == problem.plan(result.reward)
    if result.reward > 0:
        below = problem.plan(result.reward * (1 - 1e-6))
        assert below.failure_probability > x


def test_max_failure_for_the_study_tasks():
    study = planning.load_params()
    p = planning.problem(study.task("NAME"), 3, 4)
    result = p.smallest_reward_for_failure(0.3)
    assert result.failure_probability <= 0.3 < p.plan(result.reward * 0.999).failure_probability
    with pytest.raises(planning.UnreachableFailure, match=r"<4, 4, 4, 4>"):
        p.smallest_reward_for_failure(0.01)


# ------------------------------------------------------------------------------------------
# The study: shipped parameters, table 3.4, fig. 3.9
# ------------------------------------------------------------------------------------------


def test_shipped_parameters_are_tables_3_2_and_3_3():
    study = planning.load_params()
    assert study.reward == 950 and study.horizon == 4
    assert set(study.tasks) == {"JATT", "NAME"}
    jatt, name = study.task("jatt"), study.task("NAME")
    assert jatt.costs == (57.92, 62.23, 65.77, 74.85)
    assert name.costs == (38.18, 50.91, 47.63, 72.73)
    assert set(jatt.models) == set(planning.STUDY_MODELS)
    assert jatt.model("basic").weights == (2.20, -0.98, 0.79)
    assert name.model("repetition").predictors[-1] == "repetitions"
    assert name.model("repetition").weights == (1.81, -1.61, 0.61, -0.76)


def test_uniform_example_of_fig_3_9_gives_4444():
    result = planning.oassistme([12.5, 37.5, 62.5, 87.5], [0.125, 0.375, 0.625, 0.875], 4, 950)
    assert result.sequence == (4, 4, 4, 4)
    assert result.r_min == pytest.approx(100.0)


def study_table():
    study = planning.load_params()
    return {(task, prof): planning.plan(study.task(task), prof, study.horizon, study.reward)
            for task in ("JATT", "NAME") for prof in planning.PROFILES}


def test_r_min_table_3_4_justifies_r_950():
    """§3.5.2: R = 950 is the largest R_min of table 3.4 rounded up."""
    table = study_table()
    largest = max(r.r_min for r in table.values())
    assert largest < 950 and math.ceil(largest / 50) * 50 == 950
    assert max(table, key=lambda k: table[k].r_min) == ("NAME", 4)
    study = planning.load_params()
    for (task, prof), r in table.items():
        w0, w1, w2 = study.task(task).model("basic").weights
        probs = [logistic(w0 + w1 * prof + w2 * a) for a in range(1, 5)]
        assert r.r_min == pytest.approx(min(c / p for c, p in zip(study.task(task).costs, probs)))


def test_fig_3_9_sequences_with_the_shipped_weights():
    table = study_table()
    got = {k: r.sequence for k, r in table.items()}
    assert got == {
        ("JATT", 1): (1, 1, 2, 4), ("JATT", 2): (3, 3, 3, 4), ("JATT", 3): (3, 3, 4, 4), ("JATT", 4): (4, 4, 4, 4),
        ("NAME", 1): (3, 3, 3, 4), ("NAME", 2): (3, 3, 4, 4), ("NAME", 3): (4, 4, 4, 4), ("NAME", 4): (4, 4, 4, 4),
    }
    for task in ("JATT", "NAME"):
        for prof in (1, 2, 3):  # a higher profile never lowers an action (§3.5.2)
            assert all(b >= a for a, b in zip(got[task, prof], got[task, prof + 1]))
        for prof in planning.PROFILES:  # R = 950 > R_min: nondecreasing (theorem 4b)
            assert list(got[task, prof]) == sorted(got[task, prof])
    for prof in planning.PROFILES:  # NAME is the harder task: equal or higher levels
        assert all(n >= j for j, n in zip(got["JATT", prof], got["NAME", prof]))
    for (task, f), seq in got.items():  # never below Therapy mode's <f, f, f+1, f+1> (§3.5.2)
        therapy = (4, 4, 4, 4) if f >= 4 else (f, f, f + 1, f + 1)
        assert all(a >= b for a, b in zip(seq, therapy))


def test_profile_5_is_planned_as_4_and_history_models_run():
    study = planning.load_params()
    for task in ("JATT", "NAME"):
        assert planning.plan(study.task(task), 5, 4, 950) == planning.plan(study.task(task), 4, 4, 950)
        for model in planning.STUDY_MODELS:
            r = planning.plan(study.task(task), 2, 4, 950, model)
            assert r.model == model and len(r.sequence) == 4
    with pytest.raises(ValueError):
        planning.plan(study.task("JATT"), 0, 4, 950)


def test_history_features_mean_what_spec_4_says():
    costs = (10.0, 20.0, 30.0)
    names = ("trial", "cost", "repetitions")
    assert planning.history_features(names, (), 2, costs) == (0.0, 0.0, 0.0)
    assert planning.history_features(names, (2, 3, 2), 2, costs) == (3.0, 70.0, 2.0)
    assert planning.history_features(names, (2, 3, 2), 1, costs) == (3.0, 70.0, 0.0)


def test_success_probability_is_eq_3_14():
    w = (2.20, -0.98, 0.79)
    assert planning.success_probability(w, 2, 3) == pytest.approx(logistic(2.20 - 1.96 + 2.37))
    w4 = (2.20, -1.03, 0.835, 0.567)
    assert planning.success_probability(w4, 1, 2, 3) == pytest.approx(logistic(2.20 - 1.03 + 1.67 + 1.701))
    grid = planning.success_probability(w4, 1, np.arange(1, 5)[None, :], np.arange(3)[:, None])
    assert grid.shape == (3, 4) and np.all(np.diff(grid, axis=1) > 0)
    assert planning.success_probability((0.0, 0.0, 0.0), 1, 1) == 0.5
    assert planning.success_probability((-800.0, 0.0, 0.0), 1, 1) == 0.0  # no overflow warning
    with pytest.raises(ValueError):
        planning.success_probability(w, 1, 1, history=2)
    with pytest.raises(ValueError):
        planning.success_probability(w4, 1, 1)


def test_user_parameter_file_and_its_errors(tmp_path):
    data = json.loads(Path(planning.__file__).with_name("study.json").read_text())
    data["tasks"]["JATT"]["costs"] = [1.0, 2.0, 3.0, 4.0, 5.0]
    data["reward"] = 100
    good = tmp_path / "mine.json"
    good.write_text(json.dumps(data))
    study = planning.load_params(good)
    assert study.reward == 100 and study.task("JATT").n_actions == 5
    assert len(planning.plan(study.task("JATT"), 2, 3, 100).sequence) == 3

    def error_of(obj):
        path = tmp_path / "bad.json"
        path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
        with pytest.raises(UserError) as info:
            planning.load_params(path)
        assert info.value.file == str(path)
        return info.value

    assert "not valid JSON" in error_of("{").problem
    assert error_of({"tasks": {}}).where == "tasks"
    bad = json.loads(json.dumps(data))
    bad["tasks"]["NAME"]["costs"][2] = -1
    assert error_of(bad).where == "tasks.NAME.costs[2]"
    bad = json.loads(json.dumps(data))
    bad["tasks"]["NAME"]["models"]["trial"]["weights"] = [1, 2, 3]
    assert error_of(bad).where == "tasks.NAME.models.trial.weights"
    bad = json.loads(json.dumps(data))
    bad["tasks"]["NAME"]["models"]["basic"]["predictors"] = ["profile", "action"]
    assert error_of(bad).where == "tasks.NAME.models.basic.predictors"
    bad = json.loads(json.dumps(data))
    bad["horizon"] = 0
    assert error_of(bad).where == "horizon"
    with pytest.raises(UserError, match="no such file"):
        planning.load_params(tmp_path / "missing.json")


def test_too_many_histories_is_refused_clearly():
    study = planning.load_params()
    with pytest.raises(planning.PlanTooLarge, match="histories"):
        planning.plan(study.task("JATT"), 1, 200, 950, "repetition")
    # the basic algorithm has no such limit
    assert len(planning.plan(study.task("JATT"), 1, 200, 950).sequence) == 200


# ------------------------------------------------------------------------------------------
# The `plan` command
# ------------------------------------------------------------------------------------------


def run_cli(capsys, *args):
    code = cli.main(["plan", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_plan_command_json(capsys):
    code, out, err = run_cli(capsys, "--task", "JATT", "--profile", "2", "--json")
    assert code == 0 and err == ""
    data = json.loads(out)
    assert {"sequence", "expected_cost", "failure_probability", "r_min", "reward", "model"} <= set(data)
    expected = planning.plan(planning.load_params().task("JATT"), 2, 4, 950)
    assert data["sequence"] == list(expected.sequence) == [3, 3, 3, 4]
    assert data["expected_cost"] == pytest.approx(expected.expected_cost)
    assert data["model"] == "basic" and data["reward"] == 950


def test_plan_command_text_and_options(capsys):
    code, out, _ = run_cli(capsys, "--task", "NAME", "--profile", "1", "--horizon", "6", "--reward", "500",
                           "--model", "repetition")
    assert code == 0
    assert "optimal sequence" in out and "R_min" in out and "failure probability" in out and "O*" in out
    code, out, _ = run_cli(capsys, "--costs", "12.5,37.5,62.5,87.5", "--probs", "0.125,0.375,0.625,0.875", "--json")
    assert code == 0 and json.loads(out)["sequence"] == [4, 4, 4, 4]
    code, out, _ = run_cli(capsys, "--costs", "1,2,3,4,5,6", "--task", "JATT", "--profile", "3", "--json")
    assert code == 0 and len(json.loads(out)["sequence"]) == 4 and max(json.loads(out)["sequence"]) <= 6
    code, out, _ = run_cli(capsys, "--task", "NAME", "--profile", "3", "--max-failure", "0.3", "--json")
    data = json.loads(out)
    assert code == 0 and data["failure_probability"] <= 0.3 and data["max_failure"] == 0.3
    code, out, _ = run_cli(capsys, "--task", "NAME", "--profile", "3", "--max-failure", "0.3")
    assert "bisection" in out


@pytest.mark.parametrize("args, option", [
    (["--task", "JATT", "--profile", "0"], "--profile"),
    (["--task", "JATT", "--profile", "two"], "--profile"),
    (["--task", "JATT"], "--profile"),
    (["--profile", "1"], "--task"),
    (["--task", "KICK", "--profile", "1"], "--task"),
    (["--task", "JATT", "--profile", "1", "--horizon", "0"], "--horizon"),
    (["--task", "JATT", "--profile", "1", "--horizon", "200", "--model", "cost"], "--horizon"),
    (["--task", "JATT", "--profile", "1", "--reward", "-5"], "--reward"),
    (["--task", "JATT", "--profile", "1", "--reward", "nan"], "--reward"),
    (["--task", "JATT", "--profile", "1", "--model", "magic"], "--model"),
    (["--task", "JATT", "--profile", "4", "--max-failure", "0.0001"], "--max-failure"),
    (["--task", "JATT", "--profile", "4", "--max-failure", "1.5"], "--max-failure"),
    (["--costs", "1,2", "--probs", "0.5"], "--probs"),
    (["--costs", "1,,2", "--probs", "0.5,0.6"], "--costs"),
    (["--costs", "1,2", "--probs", "0.5,1.0"], "--probs"),
    (["--costs", "1,-2", "--probs", "0.5,0.6"], "--costs"),
    (["--costs", "1,2", "--probs", "0.5,0.6", "--model", "trial"], "--model"),
    (["--costs", "1,2", "--probs", "0.5,0.6", "--task", "JATT"], "--task"),
    (["--task", "JATT", "--profile", "1", "--params", "/nonexistent/params.json"], "/nonexistent/params.json"),
])
def test_plan_command_errors_exit_2_with_one_line(capsys, args, option):
    code, out, err = run_cli(capsys, *args)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nao-session: error: ") and option in lines[0]


def test_plan_command_in_a_real_process(tmp_path):
    bad = tmp_path / "p.json"
    bad.write_text('{"tasks": {"JATT": {"costs": [1, 2], "models": {}}}}')
    proc = subprocess.run([sys.executable, "-m", "runtime.cli.main", "plan", "--task", "JATT", "--profile", "1",
                           "--params", str(bad)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"{bad}: tasks.JATT.models:" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "runtime.cli.main", "plan", "--task", "JATT", "--profile", "1",
                           "--reward", "5", "--max-failure", "0.1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--max-failure" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "runtime.cli.main", "plan", "--task", "NAME", "--profile", "4",
                           "--json"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and json.loads(proc.stdout)["sequence"] == [4, 4, 4, 4]


# ------------------------------------------------------------------------------------------
# Fitting eq. 3.14 by maximum likelihood
# ------------------------------------------------------------------------------------------


def simulate_rows(weights, predictors, costs, instances, seed, horizon=4):
    """Explore-mode task instances (uniformly random levels) with children of profiles 1–4."""
    rng = np.random.default_rng(seed)
    n = len(costs)
    rows = []
    for _ in range(instances):
        profile = int(rng.integers(1, 5))
        prefix: tuple[int, ...] = ()
        for _t in range(horizon):
            level = int(rng.integers(1, n + 1))
            hist = planning.history_features(predictors[3:], prefix, level, costs)
            p = planning.success_probability(weights, profile, level, hist[0] if hist else None)
            success = bool(rng.random() < p)
            rows.append({"task": "JATT", "profile": profile, "level": level, "trial": len(prefix),
                         "cost_before": sum(costs[a - 1] for a in prefix),
                         "repetitions_before": prefix.count(level), "success": success})
            if success:
                break
            prefix += (level,)
    return rows


@pytest.mark.parametrize("model, weights", [
    ("basic", (2.2, -0.98, 0.79)),
    ("trial", (1.0, -0.9, 0.6, 0.3)),
    ("cost", (1.0, -0.9, 0.6, 0.01)),
    ("repetition", (1.0, -0.9, 0.7, -0.6)),
])
def test_fit_recovers_known_weights(model, weights):
    predictors = model_predictors(model)
    costs = (57.92, 62.23, 65.77, 74.85)
    rows = simulate_rows(weights, predictors, costs, 2500, seed=11)
    fit = fit_logistic(rows, model)
    assert fit.converged and fit.n == len(rows) and fit.predictors == predictors
    for true, got, se in zip(weights, fit.weights, fit.standard_errors):
        assert 0 < se < 1 and abs(got - true) < 4 * se
    # the deviance is −2 log L at the fitted weights
    row_key = {"trial": "trial", "cost": "cost_before", "repetitions": "repetitions_before"}
    loglik = 0.0
    for r in rows:
        z = fit.weights[0] + fit.weights[1] * r["profile"] + fit.weights[2] * r["level"]
        if len(predictors) == 4:
            z += fit.weights[3] * r[row_key[predictors[3]]]
        p = logistic(z)
        loglik += math.log(p if r["success"] else 1 - p)
    assert fit.deviance == pytest.approx(-2 * loglik, rel=1e-9)
    assert all(0 <= pv <= 1 for pv in fit.p_values)
    # a fitted model goes straight into a parameter file that `plan` accepts
    study = planning.parse_params({"tasks": {"JATT": {"costs": list(costs), "models": {model: fit.to_model_json()}}}})
    assert len(planning.plan(study.task("JATT"), 2, 4, 950, model).sequence) == 4


def test_fit_rejects_what_cannot_be_fitted():
    rows = [{"task": "JATT", "profile": 1 + i % 4, "level": 1 + i % 3, "success": True} for i in range(20)]
    with pytest.raises(UserError, match="every trial"):
        fit_logistic(rows)
    rows[0]["success"] = False
    rows[1]["task"] = "NAME"
    with pytest.raises(UserError, match="mix tasks"):
        fit_logistic(rows)
    assert fit_logistic(rows, task="JATT").n == 19
    rows[2]["level"] = "three"
    with pytest.raises(UserError, match="finite number"):
        fit_logistic(rows, task="JATT")
    with pytest.raises(UserError, match="unknown model"):
        fit_logistic(rows, "quadratic")
