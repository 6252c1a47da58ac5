"""Feeds the driver's per-child records (ChildResult) into the branch's sweep reporting:
Tally.add per child, then sweep's swept_cells and the CLI's json/text. Children 0..K-1 only
(K given, or the largest K complete in every cell of the sweep)."""
import json, sys, collections
from pathlib import Path
from runtime.analysis.metrics import MetricsTable
from runtime.sim.batch import ChildResult, SimulationResult, Tally
from runtime.sim.sweep import load_sweep, swept_cells, REFERENCE_MODE
from runtime.cli import sim_commands as sc

run, s_id, sweep_path = Path(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
limit = int(sys.argv[4]) if len(sys.argv) > 4 else None
sweep = load_sweep(sweep_path)
meta = json.loads((run / "meta.json").read_text())
have = collections.defaultdict(set); first_t = {}; last_t = {}
for line in (run / "children.jsonl").open():
    r = json.loads(line)
    if r["sweep"] == s_id:
        have[r["cell"]].add(r["index"])
k = 0
while all(k in have[c] for c in range(len(sweep.cells))):
    k += 1
if limit is not None:
    k = min(k, limit)
tallies = [Tally(metrics=MetricsTable(per_child=True)) for _ in sweep.cells]
times = [[] for _ in sweep.cells]
for line in (run / "children.jsonl").open():
    r = json.loads(line)
    if r["sweep"] != s_id or r["index"] >= k:
        continue
    c = r.pop("cell"); r.pop("sweep"); t = r.pop("t")
    times[c].append(t)
    tallies[c].add(ChildResult(**r), keep=False)
done = [(cell, SimulationResult(t, k, sweep.seed, 2, 0.0, cell.profiles)) for cell, t in zip(sweep.cells, tallies)]
swept = swept_cells(done)
if "--text" in sys.argv:
    for c in swept:
        print("\n".join(sc._swept_lines(c, REFERENCE_MODE)), end="\n\n")
else:
    cells = [sc._swept_json(c, REFERENCE_MODE) for c in swept]
    print(json.dumps({"seed": sweep.seed, "children": k, "cells": cells,
                      "wall_span_s": max(max(t) for t in times) - meta["started"]}, indent=2))
