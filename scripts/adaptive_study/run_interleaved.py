"""Runs the two study sweeps with sweep's own engine (load_sweep's cells, run_chunk, child_seeds),
children interleaved across cells so that a run cut short has the same children in every cell.
Writes each child's ChildResult as a JSON line. Numbers depend only on (seed, child index).
Run again on the same OUT, it resumes: chunks whose children are all in children.jsonl are skipped."""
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

def done_children(out):
    done = set()
    path = out / "children.jsonl"
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except ValueError:  # a line torn by a stopped run
                continue
            done.add((r["sweep"], r["cell"], r["index"]))
    return done

def items(sweeps, n, done=frozenset()):
    for s_id, sweep in enumerate(sweeps):
        for start in range(0, n, BLOCK):
            for c_id, cell in enumerate(sweep.cells):
                block = range(start, min(n, start + BLOCK))
                if all((s_id, c_id, i) in done for i in block):
                    continue
                yield (s_id, c_id), Chunk(cell.spec, cell.profiles, sweep.seed, block, True)

def main():
    out = Path(sys.argv[1]); n = int(sys.argv[2]); paths = [Path(p) for p in sys.argv[3:]]
    sweeps = [load_sweep(p) for p in paths]
    for s in sweeps:
        for c in s.cells:
            load_spec(c.spec)
    meta = {"sweeps": [str(p) for p in paths], "seeds": [s.seed for s in sweeps],
            "cells": [[c.values for c in s.cells] for s in sweeps], "children": n, "started": time.time()}
    done = done_children(out)
    if done:
        meta = {**json.loads((out / "meta.json").read_text()), "resumed": time.time()}
    (out / "meta.json").write_text(json.dumps(meta))
    with (out / "children.jsonl").open("a") as f:
        for (s_id, c_id), tally, t in LocalProcesses(2).map_unordered(work, items(sweeps, n, done)):
            for child in tally.children:
                f.write(json.dumps({"sweep": s_id, "cell": c_id, "t": t, **dataclasses.asdict(child)}) + "\n")
            f.flush()
    meta["finished"] = time.time()
    (out / "meta.json").write_text(json.dumps(meta))

if __name__ == "__main__":
    main()
