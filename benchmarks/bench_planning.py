"""Planning benchmarks (issue 3): OAssistMe at N = 10, T = 10,000 (goal < 10 ms); the cost- and
repetition-sensitive extensions and the general history-feature case at N = 4, T = 8 (goal < 1 s
each), and how their time grows with T.

Prints JSON lines ``{"name", "unit": "ms", "p50", "p99", "n"}``; growth lines carry T in the name.
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable

import numpy as np

from runtime.planning import oassistme as planning

# A realistic N = 4 scale: the JATT costs (table 3.2) and the study's weights with a history term.
_JATT_COSTS = (57.92, 62.23, 65.77, 74.85)
_REWARD = 950.0


def _timings(fn: Callable[[], object], repeats: int) -> list[float]:
    fn()  # warm up (imports, caches)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _emit(name: str, samples_ms: list[float]) -> None:
    p50, p99 = np.percentile(samples_ms, [50, 99])
    print(json.dumps({"name": name, "unit": "ms", "p50": round(float(p50), 4), "p99": round(float(p99), 4),
                      "n": len(samples_ms)}), flush=True)


def _repeats_for(estimate_ms: float, budget_ms: float = 1500.0, most: int = 200, least: int = 5) -> int:
    return int(max(least, min(most, budget_ms / max(estimate_ms, 1e-3))))


def _measure(name: str, fn: Callable[[], object]) -> None:
    t0 = time.perf_counter()
    fn()
    first = (time.perf_counter() - t0) * 1e3
    _emit(name, _timings(fn, _repeats_for(first)))


def run() -> None:
    rng = np.random.default_rng(2020)
    costs10 = rng.uniform(10, 100, 10)
    probs10 = np.sort(rng.uniform(0.02, 0.95, 10))
    _emit("planning.oassistme.N10.T10000", _timings(lambda: planning.oassistme(costs10, probs10, 10_000, _REWARD), 200))
    for horizon in (10, 100, 1000, 100_000):
        _measure(f"planning.oassistme.N10.T{horizon}", lambda h=horizon: planning.oassistme(costs10, probs10, h, _REWARD))

    cost_model = planning.logistic_model((2.19, -1.04, 0.81, 0.0025), 2)   # cost in table-3.2 units
    rep_model = planning.logistic_model((1.81, -1.61, 0.61, -0.76), 2)      # NAME, repetitions
    feature_model = planning.logistic_model((1.81, -1.61, 0.61, -0.5), 2)

    def immediate_repeat(prefix: tuple[int, ...], action: int) -> float:  # depends on the order
        return 1.0 if prefix and prefix[-1] == action else 0.0

    cases: dict[str, tuple[Callable[[int], object], tuple[int, ...]]] = {
        "planning.cs_oassistme.N4": (lambda h: planning.cs_oassistme(_JATT_COSTS, cost_model, h, _REWARD), (2, 4, 6, 8, 10, 12)),
        "planning.rs_oassistme.N4": (lambda h: planning.rs_oassistme(_JATT_COSTS, rep_model, h, _REWARD), (2, 4, 6, 8, 10, 12)),
        "planning.g_oassistme.N4": (lambda h: planning.g_oassistme(_JATT_COSTS, feature_model, immediate_repeat, h, _REWARD),
                           (2, 4, 6, 8, 9)),
    }
    for name, (fn, horizons) in cases.items():
        for horizon in horizons:
            _measure(f"{name}.T{horizon}", lambda h=horizon: fn(h))


if __name__ == "__main__":
    run()
