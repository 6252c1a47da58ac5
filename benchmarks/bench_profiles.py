"""DB-MMS: 10,000 accepted 29-feature samples for a mid-range total (goal: under 1 s).

Model: fitted to the SYNTHETIC examples/synthetic_clinic.csv (29 features). ψ: total = 14 under
the 'none' algorithm (the middle of 0–28; ADOS-Sim picks one total, §4.4). Prints JSON lines as
docs/CONVENTIONS.md asks; times in milliseconds.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "synthetic_clinic.csv"
REPEATS = 7
N = 10_000
TOTAL = 14


def _emit(**fields: object) -> None:
    print(json.dumps(fields), flush=True)


def _timed(fn, repeats: int = REPEATS) -> tuple[list[float], object]:  # noqa: ANN001
    times, last = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        last = fn()
        times.append((time.perf_counter() - t0) * 1000)
    return times, last


def _stats(name: str, times: list[float]) -> None:
    _emit(name=name, unit="ms", p50=round(float(np.percentile(times, 50)), 2),
          p99=round(float(np.percentile(times, 99)), 2), n=len(times))


def run() -> None:
    from runtime.adossim import dbmms as profiles

    model = profiles.fit_csv(EXAMPLE).model
    psi = profiles.TotalRange("none", TOTAL, TOTAL)
    for marginals in ("uniform", "data"):
        setup, params = _timed(lambda: profiles.mean_mapping_params(model.correlation, model.marginals_for(marginals), model.labels))
        _stats(f"profiles.mean_mapping_params.m29.{marginals}", setup)
        seeds = iter(range(1000))
        sampling, result = _timed(lambda: profiles.db_mms(model, N, psi, params=params, seed=next(seeds)))
        _stats(f"profiles.db_mms.10k_accepted.m29.total{TOTAL}.{marginals}", sampling)
        end_to_end, _ = _timed(lambda: profiles.db_mms(model, N, psi, marginals=marginals, seed=next(seeds)))
        _stats(f"profiles.db_mms.10k_accepted.m29.total{TOTAL}.{marginals}.with_setup", end_to_end)
        _emit(name=f"profiles.db_mms.acceptance_rate.m29.total{TOTAL}.{marginals}", unit="ratio",
              value=round(result.acceptance_rate, 5))


if __name__ == "__main__":
    run()
