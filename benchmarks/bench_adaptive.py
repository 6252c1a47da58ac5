"""Mode adaptive (issue 16): what one trial outcome costs the session before the next action —
the grid posterior's update plus OAssistMe on its predictive probabilities for the remaining
trials (goal ≤ 5 ms p99) — next to the baseline of a plain OAssistMe plan of the same size
(N = 4 levels, the same number of remaining trials), measured in the same run.

Prints JSON lines ``{"name", "unit": "ms", "p50", "p99", "n"}``.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.bench_planning import _emit
from runtime.planning import oassistme as planning
from runtime.planning.belief import AdaptivePlanner

TRIALS = 2000
HORIZON = 4


def run() -> None:
    params = planning.load_params()
    adaptive = AdaptivePlanner(params, ("JATT", "NAME"), params.reward)
    rng = np.random.default_rng(16)
    costs = params.task("NAME").costs
    plain: list[float] = []
    update_replan: list[float] = []
    update_only: list[float] = []
    cpu_replan: list[float] = []  # the same, in this thread's CPU time: what preemption by other work adds is left out
    belief = adaptive.session()
    for i in range(TRIALS):
        if i % 40 == 0:  # a new child now and then: the posterior's spread varies as in a session
            belief = adaptive.session()
        level, success, remaining = int(rng.integers(1, 5)), bool(rng.random() < 0.4), HORIZON - i % HORIZON
        probs = np.sort(rng.uniform(0.05, 0.95, 4))
        t0 = time.perf_counter()
        planning.oassistme(costs, probs, remaining, params.reward)
        t1 = time.perf_counter()
        belief.observe("NAME", level, success)
        belief.plan("NAME", remaining)
        t2 = time.perf_counter()
        belief.observe("NAME", level, success)
        t3 = time.perf_counter()
        c0 = time.thread_time()
        belief.observe("NAME", level, success)
        belief.plan("NAME", remaining)
        cpu_replan.append((time.thread_time() - c0) * 1e3)
        plain.append((t1 - t0) * 1e3)
        update_replan.append((t2 - t1) * 1e3)
        update_only.append((t3 - t2) * 1e3)
    _emit("planning.adaptive.baseline_oassistme.N4.T1-4", plain)
    _emit("planning.adaptive.update_and_replan.N4.T1-4", update_replan)
    _emit("planning.adaptive.update_only", update_only)
    _emit("planning.adaptive.update_and_replan.cpu_time", cpu_replan)
    t0 = time.perf_counter()
    for _ in range(200):
        adaptive.session()
    _emit("planning.adaptive.new_session_posteriors", [(time.perf_counter() - t0) * 1e3 / 200])


if __name__ == "__main__":
    run()
