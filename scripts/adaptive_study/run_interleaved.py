"""Runs the two study sweeps with sweep's own engine (load_sweep's cells, run_chunk, child_seeds),
children interleaved across cells so that a run cut short has the same children in every cell.
Writes each child's ChildResult as a JSON line. Numbers depend only on (seed, child index)."""
import dataclasses, json, sys, time
from pathlib import Path
from runtime.sim.batch import Chunk, load_spec, run_chunk
from runtime.sim.sweep import load_sweep
from runtime.sim.workers import LocalProcesses
import runtime.session.run  # noqa: F401  (warm before fork)

BLOCK = 25

def work(item):
    tag, chunk = item
    return tag, run_chunk(chunk), time.time()

def items(sweeps, n):
    for s_id, sweep in enumerate(sweeps):
        for start in range(0, n, BLOCK):
            for c_id, cell in enumerate(sweep.cells):
                yield (s_id, c_id), Chunk(cell.spec, cell.profiles, sweep.seed, range(start, min(n, start + BLOCK)), True)

def main():
    out = Path(sys.argv[1]); n = int(sys.argv[2]); paths = [Path(p) for p in sys.argv[3:]]
    sweeps = [load_sweep(p) for p in paths]
    for s in sweeps:
        for c in s.cells:
            load_spec(c.spec)
    meta = {"sweeps": [str(p) for p in paths], "seeds": [s.seed for s in sweeps],
            "cells": [[c.values for c in s.cells] for s in sweeps], "children": n, "started": time.time()}
    (out / "meta.json").write_text(json.dumps(meta))
    with (out / "children.jsonl").open("a") as f:
        for (s_id, c_id), tally, t in LocalProcesses(2).map_unordered(work, items(sweeps, n)):
            for child in tally.children:
                f.write(json.dumps({"sweep": s_id, "cell": c_id, "t": t, **dataclasses.asdict(child)}) + "\n")
            f.flush()
    meta["finished"] = time.time()
    (out / "meta.json").write_text(json.dumps(meta))

if __name__ == "__main__":
    main()
