"""`simulate` throughput (issue 3): whole storytelling sessions per second in virtual time,
recording off, with 1 and 2 worker processes (goal: ≥ 200 per second with --jobs 2 on the
2-core machine); the CPU time of one session; what the virtual loop's building blocks cost (an
awaited sleep, a task, a gather, a publish: `simulate.asyncio_cost.*`); and what planning costs
a session in mode "optimal" with and without the per-scenario plan cache.

Prints JSON lines ``{"name", "unit", "value"}`` / ``{"name", "unit", "p50", "p99", "n"}``.
The machine is shared: sessions per second depend on what else runs (the CPU-time line does
less so).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from runtime.sim.batch import SimulationSpec, parse_profiles, run_simulation

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "storytelling.toml"
GOAL_PER_S = 200.0


def _value(name: str, unit: str, value: float, **extra: object) -> None:
    print(json.dumps({"name": name, "unit": unit, "value": round(value, 3), **extra}), flush=True)


def _spread(name: str, unit: str, samples: list[float]) -> None:
    p50, p99 = np.percentile(samples, [50, 99])
    print(json.dumps({"name": name, "unit": unit, "p50": round(float(p50), 3), "p99": round(float(p99), 3),
                      "n": len(samples)}), flush=True)


def _throughput(spec: SimulationSpec, n: int, jobs: int) -> float:
    return run_simulation(spec, n, profiles=parse_profiles("uniform"), seed=2020, jobs=jobs).sessions_per_s


def _session_cpu_ms(spec: SimulationSpec, n: int) -> list[float]:
    from runtime.sim.batch import simulate_child

    samples = []
    for i in range(n):
        t0 = time.process_time()
        simulate_child(spec, parse_profiles("uniform"), 2020, i)
        samples.append((time.process_time() - t0) * 1e3)
    return samples


def _planning_ms_per_call(repeats: int = 100) -> list[float]:
    from runtime.planning import oassistme as planning

    params = planning.load_params(None)
    samples = []
    for i in range(repeats):
        task = params.task(("JATT", "NAME")[i % 2])
        t0 = time.perf_counter()
        planning.plan(task, 1 + i % 4, params.horizon, params.reward)
        samples.append((time.perf_counter() - t0) * 1e3)
    return samples


def _cached_call_ms(spec: SimulationSpec, repeats: int = 2000) -> float:
    """One call of the scenario's optimal planner once its plans are cached (what sessions pay)."""
    from runtime.sim.batch import load_spec

    planner = load_spec(spec).optimal_planner
    assert planner is not None
    planner("JATT", 2, 4)
    t0 = time.perf_counter()
    for i in range(repeats):
        planner(("JATT", "NAME")[i % 2], 1 + i % 4, 4)
    return (time.perf_counter() - t0) * 1e3 / repeats


def _asyncio_costs_us(n: int = 20_000) -> dict[str, float]:
    """What the virtual-time loop's building blocks cost (CPU µs each), to read the session's CPU
    time against: an awaited virtual sleep, a task created and awaited, a two-way gather, a bus
    publish with three subscribers."""
    import asyncio

    from runtime.core.bus import EventBus
    from runtime.core.clock import SessionClock, VirtualTimeLoop

    async def nothing() -> None:
        return None

    async def sleeps() -> None:
        for _ in range(n):
            await asyncio.sleep(0.1)

    async def tasks() -> None:
        for _ in range(n):
            await asyncio.ensure_future(nothing())

    async def gathers() -> None:
        for _ in range(n):
            await asyncio.gather(nothing(), nothing())

    class Quiet:
        def on_event(self, event: object) -> None:
            return None

    async def publishes() -> None:
        bus = EventBus(SessionClock(asyncio.get_running_loop(), virtual=True))
        for _ in range(3):
            bus.subscribe(Quiet())
        for i in range(n):
            bus.publish("/robot/command", {"op": "say", "id": i})

    costs = {}
    for name, body in (("virtual_sleep", sleeps), ("task", tasks), ("gather2", gathers), ("publish", publishes)):
        loop = VirtualTimeLoop()
        try:
            t0 = time.process_time()
            loop.run_until_complete(body())
            costs[name] = (time.process_time() - t0) / n * 1e6
        finally:
            loop.close()
    return costs


def run() -> None:
    for name, cost in _asyncio_costs_us().items():
        _value(f"simulate.asyncio_cost.{name}", "us", cost)
    spec = SimulationSpec(scenario=SCENARIO)
    _throughput(spec, 4, 1)  # warm up: imports, scenario, caches
    _spread("simulate.session_cpu_ms", "ms", _session_cpu_ms(spec, 30))
    _value("simulate.jobs1.sessions_per_s", "sessions/s", _throughput(spec, 60, 1), goal=GOAL_PER_S / 2)
    _value("simulate.jobs2.sessions_per_s", "sessions/s", _throughput(spec, 200, 2), goal=GOAL_PER_S,
           cpus=os.cpu_count())
    optimal = SimulationSpec(scenario=SCENARIO, modes=("therapy", "explore", "optimal"))
    _throughput(optimal, 2, 1)
    result = run_simulation(optimal, 40, profiles=parse_profiles("uniform"), seed=2020)
    _value("simulate.optimal.jobs1.sessions_per_s", "sessions/s", result.sessions_per_s)
    plans_per_session = sum(r.n for r in result.metrics.rows() if r.mode == "optimal") / len(result.children)
    per_call = _planning_ms_per_call()
    _spread("simulate.planning_ms_per_call", "ms", per_call)
    _value("simulate.planning_ms_per_session_uncached", "ms", plans_per_session * float(np.median(per_call)),
           plans_per_session=plans_per_session)
    _value("simulate.planning_ms_per_session_cached", "ms", plans_per_session * _cached_call_ms(optimal))

if __name__ == "__main__":
    run()
