"""ADOS-Sim (issue 14): one simulation in process, and the page's answer over loopback.

* `adossim.simulate` — one run of the fig. 4.8 pipeline with a prepared `Simulator` (default
  model fitted on the SYNTHETIC clinic table, illustrative conversion table, shipped behaviour
  database): a total drawn in the range, one DB-MMS vector, ten GBS selections. Goal p99 ≤ 20 ms.
  Beside it, its two parts measured alone in the same run (`…dbmms_one_vector`, `…gbs_ten_tasks`),
  and the same runs in CPU time (`…cpu_time`): on a shared machine the difference is time spent
  waiting for a core.
* `adossim.page_answer` — `POST /simulate` to the page's server (real aiohttp server and client,
  loopback, keep-alive), next to `adossim.http_roundtrip_baseline`: `GET /health` on the same
  server, interleaved with it. Goal p99 ≤ 100 ms.

Descriptors cycle over ages 2–14, severities 1–10 and both language abilities. JSON lines as
docs/CONVENTIONS.md asks; times in milliseconds.
"""
from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import numpy as np

N_SIM = 1000
N_HTTP = 400
GOALS_P99_MS = {"simulate": 20.0, "page_answer": 100.0}


def _emit(name: str, samples: list[float], goal: float | None = None) -> None:
    p50, p99 = np.percentile(samples, [50, 99])
    line: dict[str, Any] = {"name": name, "unit": "ms", "p50": round(float(p50), 3), "p99": round(float(p99), 3),
                            "n": len(samples)}
    if goal is not None:
        line["goal_p99"] = goal
        line["met"] = bool(p99 <= goal)
    print(json.dumps(line), flush=True)


def _descriptors(i: int) -> tuple[int, int, str]:
    return 2 + i % 13, 1 + (i // 13) % 10, ("none", "some")[i % 2]


def _in_process(simulator: Any) -> None:
    from runtime.adossim import dbmms

    rng = np.random.default_rng(1)
    whole, cpu, draw, select = [], [], [], []
    for i in range(N_SIM):
        age, severity, language = _descriptors(i)
        t0, c0 = time.perf_counter(), time.process_time()
        sim = simulator.simulate(age, severity, language, rng)
        whole.append((time.perf_counter() - t0) * 1000)
        cpu.append((time.process_time() - c0) * 1000)
        t0 = time.perf_counter()
        psi = dbmms.TotalRange(language, sim.total, sim.total)
        dbmms.db_mms(simulator.model, 1, psi, seed=rng, params=simulator.params, first_batch=2048)
        draw.append((time.perf_counter() - t0) * 1000)
        t0 = time.perf_counter()
        for task in simulator.tasks:
            simulator._observe(task, sim.features, rng)  # noqa: SLF001 - the GBS part alone
        select.append((time.perf_counter() - t0) * 1000)
    _emit("adossim.simulate", whole, GOALS_P99_MS["simulate"])
    _emit("adossim.simulate.cpu_time", cpu)  # the same runs in CPU time: what is left is waiting for a core
    _emit("adossim.simulate.part.dbmms_one_vector", draw)
    _emit("adossim.simulate.part.gbs_ten_tasks", select)


async def _page(simulator: Any) -> None:
    import aiohttp

    from runtime.adossim.server import AdosSimServer

    server = AdosSimServer(simulator, port=0, seed=2)
    await server.start()
    base = f"http://127.0.0.1:{server.port}"
    answers, bare = [], []
    try:
        async with aiohttp.ClientSession() as http:
            for i in range(N_HTTP):
                age, severity, language = _descriptors(i)
                t0 = time.perf_counter()
                async with http.get(f"{base}/health") as r:
                    await r.read()
                bare.append((time.perf_counter() - t0) * 1000)
                t0 = time.perf_counter()
                async with http.post(f"{base}/simulate", json={"age": age, "severity": severity, "speech": language},
                                     headers={"Origin": base}) as r:
                    body = await r.json()
                    assert r.status == 200, body
                answers.append((time.perf_counter() - t0) * 1000)
    finally:
        await server.close()
    _emit("adossim.http_roundtrip_baseline", bare)
    _emit("adossim.page_answer", answers, GOALS_P99_MS["page_answer"])


def run() -> None:
    from runtime.adossim.simulator import Simulator

    t0 = time.perf_counter()
    simulator = Simulator()
    print(json.dumps({"name": "adossim.prepare", "unit": "ms", "value": round((time.perf_counter() - t0) * 1000, 1)}),
          flush=True)
    _in_process(simulator)
    asyncio.run(_page(simulator))


if __name__ == "__main__":
    run()
