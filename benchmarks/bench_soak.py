"""Soak: 1,000 simulated smoke sessions back to back in one process (virtual clock, recording on).

Memory must stay flat: the figures are the process's RSS and the number of live Python objects
after a warm-up and at the end, sampled every 100 sessions, and the growth per session between
the warm-up and the end. Also the wall time of one session (p50/p99, ms).
"""
from __future__ import annotations

import gc
import json
import resource
import tempfile
import time
from pathlib import Path

SESSIONS = 1000
WARMUP = 100
SAMPLE_EVERY = 100
SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "smoke.toml"


def _emit(**fields: object) -> None:
    print(json.dumps(fields), flush=True)


def _rss_kb() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * resource.getpagesize() // 1024


def run() -> None:
    from runtime.session.run import execute
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions

    scenario = load_scenario(SCENARIO)
    times: list[float] = []
    samples: list[tuple[int, int, int]] = []  # (sessions done, rss kB, live objects)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(SESSIONS):
            log_dir = Path(tmp) / f"{i // 100}"
            options = SessionOptions(program=scenario, wizard="simulated", clock="virtual",
                                     log_dir=log_dir, console=False, seed=i)
            started = time.perf_counter()
            outcome = execute(options).outcome
            times.append((time.perf_counter() - started) * 1000)
            if outcome != "finished":
                raise RuntimeError(f"session {i} ended {outcome}")
            if (i + 1) % SAMPLE_EVERY == 0:
                gc.collect()
                samples.append((i + 1, _rss_kb(), len(gc.get_objects())))
    times.sort()
    _emit(name="soak_session_wall", unit="ms", p50=round(times[len(times) // 2], 2),
          p99=round(times[int(len(times) * 0.99)], 2), n=len(times))
    base = next(s for s in samples if s[0] == WARMUP)
    end = samples[-1]
    per_session = end[0] - base[0]
    _emit(name="soak_rss_after_warmup", unit="kB", value=base[1])
    _emit(name="soak_rss_at_end", unit="kB", value=end[1])
    _emit(name="soak_rss_growth_per_session", unit="B", value=round((end[1] - base[1]) * 1024 / per_session, 1))
    _emit(name="soak_live_objects_growth_per_session", unit="objects",
          value=round((end[2] - base[2]) / per_session, 3))
    _emit(name="soak_samples", unit="(sessions, rss kB, objects)", value=samples)


if __name__ == "__main__":
    run()
