"""By true profile and whether the assessment found it: the same sessions' records, the same
estimator (MetricsTable per group of children, paired_cost_difference vs optimal)."""
import json, sys, collections
from pathlib import Path
from runtime.analysis.metrics import MetricsTable, paired_cost_difference
from runtime.sim.batch import objective_of
from runtime.sim.sweep import load_sweep

run, s_id, sweep_path, k = Path(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4])
sweep = load_sweep(sweep_path)
modes = [c.values["modes"] for c in sweep.cells]
obj = objective_of(sweep.cells[0].spec)
FEAT = {"JATT": "RJA", "NAME": "RNA"}
groups = collections.defaultdict(lambda: {m: MetricsTable(per_child=True) for m in modes})
for line in (run / "children.jsonl").open():
    r = json.loads(line)
    if r["sweep"] != s_id or r["index"] >= k:
        continue
    mode = modes[r["cell"]]
    for task in ("JATT", "NAME"):
        true = r["profile"][task]; assessed = (r["assessed"] or {}).get(FEAT[task])
        key = (task, true, "right" if assessed == true else "wrong")
        groups[key][mode].add_all([i for i in r["instances"] if i["task"] == task], child=r["index"])
for task in ("JATT", "NAME"):
    print(f"\n{task}, expected cost by true profile and whether the assessment found it (n children):\n")
    print("| true profile | assessed | n | " + " | ".join(modes) + " | adaptive − optimal (paired) |")
    print("|---|---|---|" + "---|" * len(modes) + "---|")
    for true in (1, 2, 3, 4):
        for label in ("right", "wrong"):
            g = groups.get((task, true, label))
            if not g: continue
            cells = []
            n = 0
            for m in modes:
                (row,) = [x for x in g[m].rows(obj) if x.mode == m]
                n = row.children
                cells.append(f"{row.expected_cost:.1f}" + ("" if row.expected_cost_ci is None else f" ± {row.expected_cost_ci:.1f}"))
            p = paired_cost_difference(g["adaptive"].per_child(("adaptive", task)), g["optimal"].per_child(("optimal", task)), task, obj)
            d = "—" if p.difference is None else f"{p.difference:+.1f}" + ("" if p.ci is None else f" ± {p.ci:.1f}")
            print(f"| {true} | {label} | {n} | " + " | ".join(cells) + f" | {d} |")
