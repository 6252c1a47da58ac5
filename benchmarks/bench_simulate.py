"""`simulate` throughput (issues 3 and 19): whole storytelling sessions per second in virtual
time, recording off, with 1 and 2 worker processes — measured as the whole `nao-session simulate
--children 400 --jobs J` process, start-up included (goal: ≥ 200 per second with --jobs 2 on the
2-core machine) — next to a raw baseline in the same run: a fixed pure-Python workload in one
and in two processes (`simulate.baseline.*`: what the machine gives right now, and how much a
second process adds); the CPU time of one session; what the virtual loop's building blocks cost
(an awaited sleep, a task, a gather and the session's own `run_together`, a publish:
`simulate.asyncio_cost.*`); what planning costs
a session in mode "optimal" with and without the per-scenario plan cache; on a Dask LocalCluster
(issue 19): that its metrics equal `--jobs 1`'s, its sessions/s, and the client's memory growth
for 10⁴ and 10⁵ children (a one-part scenario, to keep the run short).

Prints JSON lines ``{"name", "unit", "value"}`` / ``{"name", "unit", "p50", "p99", "n"}``.
The machine is shared: sessions per second depend on what else runs (the CPU-time line does
less so). The whole-process rate is therefore measured in `WHOLE_PROCESS_ROUNDS` rounds, each
next to the two-process baseline measured just before it: the line gives the median, the
slowest and fastest round, every round's rate, and the rate per baseline Mloop/s (a figure that
moves less with the machine's speed on the day).
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from runtime.sim.batch import SimulationSpec, parse_profiles, run_simulation

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "scenarios" / "storytelling.toml"
GOAL_PER_S = 200.0
WHOLE_PROCESS_CHILDREN = 400
WHOLE_PROCESS_ROUNDS = 5
MEMORY_CHILDREN = (10_000, 100_000)
_BASELINE_LOOPS = 3_000_000


def _value(name: str, unit: str, value: float, **extra: object) -> None:
    print(json.dumps({"name": name, "unit": unit, "value": round(value, 3), **extra}), flush=True)


def _spread(name: str, unit: str, samples: list[float]) -> None:
    p50, p99 = np.percentile(samples, [50, 99])
    print(json.dumps({"name": name, "unit": unit, "p50": round(float(p50), 3), "p99": round(float(p99), 3),
                      "n": len(samples)}), flush=True)


def _whole_process_per_s(jobs: int, n: int = WHOLE_PROCESS_CHILDREN) -> float:
    """`nao-session simulate --children n --jobs J` as a user runs it: start-up, workers, report."""
    cmd = [sys.executable, "-m", "runtime.cli", "simulate", str(SCENARIO), "--children", str(n), "--jobs", str(jobs),
           "--seed", "2020", "--json"]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=REPO)
    wall = time.perf_counter() - t0
    assert json.loads(done.stdout)["sessions"] == n
    return n / wall


def _whole_process_rounds(jobs: int) -> None:
    """`WHOLE_PROCESS_ROUNDS` whole processes, each right after the baseline with as many processes."""
    rates, baselines = [], []
    for _ in range(WHOLE_PROCESS_ROUNDS):
        baselines.append(_baseline_mloops_per_s(jobs))
        rates.append(_whole_process_per_s(jobs))
    _value(f"simulate.baseline.python_{jobs}proc_mloops_per_s", "Mloops/s", float(np.median(baselines)),
           rounds=[round(b, 1) for b in baselines])
    _value(f"simulate.jobs{jobs}.sessions_per_s", "sessions/s", float(np.median(rates)),
           goal=GOAL_PER_S * jobs / 2, slowest=round(min(rates), 1), fastest=round(max(rates), 1),
           rounds=[round(r, 1) for r in rates], children=WHOLE_PROCESS_CHILDREN, whole_process=True,
           cpus=os.cpu_count())
    _value(f"simulate.jobs{jobs}.sessions_per_baseline_mloop", "sessions/s per Mloop/s",
           float(np.median([r / b for r, b in zip(rates, baselines, strict=True)])))


def _spin(loops: int = _BASELINE_LOOPS) -> int:
    total = 0
    for i in range(loops):
        total += i & 7
    return total


def _baseline_mloops_per_s(processes: int) -> float:
    """The raw baseline: a fixed pure-Python loop in 1 or 2 processes at once (million loops/s)."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(processes) as pool:
        list(pool.map(_spin, [1000] * processes))  # started
        t0 = time.perf_counter()
        list(pool.map(_spin, [_BASELINE_LOOPS] * processes))
        wall = time.perf_counter() - t0
    return processes * _BASELINE_LOOPS / wall / 1e6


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
    time against: an awaited virtual sleep, a task created and awaited, a two-way gather and a
    two-way `run_together`, a bus publish with three subscribers."""
    import asyncio

    from runtime.core.bus import EventBus
    from runtime.core.clock import SessionClock, VirtualTimeLoop
    from runtime.core.concurrency import run_together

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

    async def togethers() -> None:  # what the session's concurrent commands use instead of gather
        for _ in range(n):
            await run_together([nothing(), nothing()])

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
    blocks = (("virtual_sleep", sleeps), ("task", tasks), ("gather2", gathers), ("run_together2", togethers),
              ("publish", publishes))
    for name, body in blocks:
        loop = VirtualTimeLoop()
        try:
            t0 = time.process_time()
            loop.run_until_complete(body())
            costs[name] = (time.process_time() - t0) / n * 1e6
        finally:
            loop.close()
    return costs


_TINY = """
[session]
title = "Benchmark: one assessment part, one main part"
story = "{story}"
speech_speed = 200
[timing]
trial_timeout_s = 1.0
name_task_after_s = 0.5
black_between_parts_s = 0.2
pause_between_lines_s = 0.0
narration_lines = 1
[assessment]
parts = 1
[main]
parts = 1
modes = ["explore"]
first_mode = "explore"
[theme]
before_main = false
at_farewell = false
"""


def _cluster(tmp: Path) -> None:
    """A Dask LocalCluster: its metrics equal --jobs 1's, and its rate. Then, on a real `dask
    scheduler` with two `dask worker` processes (so that this process is the client alone, as a
    lab's laptop would be), the client's memory growth — peak RSS over the run minus RSS before
    it — for 10⁴ and 10⁵ children of a one-part scenario."""
    from runtime.sim.cluster import DaskCluster, parse_cluster

    spec = SimulationSpec(scenario=SCENARIO)
    alone = run_simulation(spec, 40, profiles=parse_profiles("uniform"), seed=2020, keep=False)
    with DaskCluster(parse_cluster("local:2")) as cluster:
        on = run_simulation(spec, 40, profiles=parse_profiles("uniform"), seed=2020, runner=cluster, keep=False)
    _value("simulate.cluster_local2.metrics_equal_jobs1", "bool", float(on.metrics.rows() == alone.metrics.rows()))
    _value("simulate.cluster_local2.sessions_per_s", "sessions/s", on.sessions_per_s, children=40)
    tiny = tmp / "tiny.toml"
    tiny.write_text(_TINY.format(story=REPO / "stories" / "pip-learns-to-fly" / "story.toml"), encoding="utf-8")
    with _dask_processes(tmp) as address, DaskCluster(parse_cluster(address)) as cluster:
        while cluster.workers < 2:
            time.sleep(0.2)
        for n in MEMORY_CHILDREN:
            _client_memory(cluster, SimulationSpec(scenario=tiny), n)


@contextlib.contextmanager
def _dask_processes(tmp: Path) -> Iterator[str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env, "cwd": tmp}
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--port", str(port), "--no-dashboard"],
                              **quiet)]  # type: ignore[call-overload]
    procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nworkers", "2", "--nthreads",
                                   "1", "--no-dashboard"], **quiet))  # type: ignore[call-overload]
    try:
        deadline = time.monotonic() + 120  # a loaded machine starts a scheduler slowly
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
                break
            time.sleep(0.2)
        yield address
    finally:
        for proc in reversed(procs):
            proc.terminate()
            proc.wait(timeout=30)


def _client_memory(cluster: object, spec: SimulationSpec, n: int) -> None:
    import psutil

    me = psutil.Process()
    start = me.memory_info().rss
    peak = [start]
    running = threading.Event()
    running.set()

    def sample() -> None:
        while running.is_set():
            peak[0] = max(peak[0], me.memory_info().rss)
            time.sleep(0.2)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    result = run_simulation(spec, n, profiles=parse_profiles("uniform"), seed=1, runner=cluster,  # type: ignore[arg-type]
                            keep=False)
    running.clear()
    sampler.join()
    _value(f"simulate.cluster_tcp.client_rss_growth_mb.children_{n}", "MB", (peak[0] - start) / 2**20,
           sessions=result.sessions, sessions_per_s=round(result.sessions_per_s, 1),
           client_rss_start_mb=round(start / 2**20, 1), workers=2)


def run() -> None:
    for name, cost in _asyncio_costs_us().items():
        _value(f"simulate.asyncio_cost.{name}", "us", cost)
    spec = SimulationSpec(scenario=SCENARIO)
    _throughput(spec, 4, 1)  # warm up: imports, scenario, caches
    _spread("simulate.session_cpu_ms", "ms", _session_cpu_ms(spec, 30))
    for jobs in (1, 2):
        _whole_process_rounds(jobs)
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
    with tempfile.TemporaryDirectory() as tmp:
        _cluster(Path(tmp))

if __name__ == "__main__":
    run()
