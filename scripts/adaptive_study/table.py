import json, sys
d = json.load(open(sys.argv[1]))
cells = {c["modes"]: c for c in d["cells"]}
def f(v, ci, dig, sign=False):
    if v is None: return "—"
    fmt = f"{{:{'+' if sign else ''}.{dig}f}}"
    return fmt.format(v) + ("" if ci is None else f" ± {ci:.{dig}f}")
first = d["cells"][0]
print(f"{d['children']} children per cell, seed {d['seed']}; assessment differs from cell 1 for {[c['assessment_differs'] for c in d['cells']]} children; outcomes {[c['outcomes'] for c in d['cells']]}")
for task, feat in (("JATT", "RJA"), ("NAME", "RNA")):
    print(f"\n**{task}** (assessed {feat} = true profile for {100*first['assessed_equals_true'][feat]:.1f} % of the children)\n")
    print("| mode | expected cost | Δ cost vs optimal (paired) | within-2 % | within-4 % | mean trials | mean successful level |")
    print("|---|---|---|---|---|---|---|")
    for mode, c in cells.items():
        r = next(x for x in c["metrics"] if x["mode"] == mode and x["task"] == task)
        print(f"| {mode} | {f(r['expected_cost'], r['expected_cost_ci'], 1)} | {f(r['delta_cost_vs_optimal'], r['delta_cost_vs_optimal_ci'], 1, True)} | "
              f"{f(r['within_2_pct'], r['within_2_ci'], 1)} | {f(r['within_T_pct'], r['within_T_ci'], 1)} | "
              f"{f(r['mean_trials'], r['mean_trials_ci'], 2)} | {f(r['mean_success_level'], r['mean_success_level_ci'], 2)} |")
if "wall_span_s" in d: print(f"\nwall span {d['wall_span_s']:.0f} s")
