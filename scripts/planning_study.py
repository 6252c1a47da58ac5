#!/usr/bin/env python3
"""The policy study of docs/planning.md ("Mode adaptive: what it is worth").

Runs `simulate`'s engine (`runtime.sim.batch.run_simulation`: whole sessions, virtual clock,
simulated children) once per mode with the same seed, so child i has the same true profile, the
same session seed and the same assessment in every cell (common random numbers), then reports per
mode and task, over the main phase's task instances: the expected overall cost of eq. 3.5 (the
mean of Σ c(a_t) − R·[success] per instance, costs and R of the planning parameters), within-2 and
within-4 success, mean trials and mean successful level, each with a 95 % confidence interval
that treats the child as the unit (a child's 8 instances are not independent: ratio estimator,
delta method); and the paired difference of each mode's cost from mode optimal's.

    python scripts/planning_study.py run --children 10000 --jobs 2 --out study/ [--params FILE]
    python scripts/planning_study.py table study/            # markdown tables
    python scripts/planning_study.py fast --children 10000 --out fast/ [--params F] [--child-params F]

`fast` is the same study without the sessions: the task instances alone (assessment of four
⟨1, 2, 3, 4⟩ instances, eq. 2.1, then eight main instances per task) with the very planners the
runner calls (`runtime.provider.modes.plan_for`, `runtime.planning.belief`) and the simulated
child's response model, drawn with common random numbers per trial slot. It needs no robot,
screens or clock, so it runs ~100× faster; docs/planning.md checks it against the sessions.
`--child-params` makes the children answer with another parameter file's basic weights (a
model fitted on logs) while the robot plans with `--params` (default table 3.3).

`run` writes one `<mode>.npz` per mode (per child and task: the main instances' trials, success
trial and level, cost) and `study.json` (the options), so `table` can be re-run without the
sessions. Dev tool: the runtime does not use it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

MODES = ("therapy", "explore", "optimal", "adaptive")
TASKS = ("JATT", "NAME")
FEATURE = {"JATT": "RJA", "NAME": "RNA"}
# Robot-assessed profiles of the study (fig. 2.5): RJA spanned 1–4 with mean 2.55, RNA mean 2.09.
# The eleven children's values are not given, so these mixtures match those means.
STUDY_LIKE = "JATT=1:0.15,2:0.35,3:0.30,4:0.20;NAME=1:0.30,2:0.40,3:0.20,4:0.10"
MAIN_INSTANCES = 8
Z95 = 1.959964


def _run(args: argparse.Namespace) -> int:
    from runtime.planning import oassistme as planning
    from runtime.sim.batch import SimulationSpec, parse_profiles, run_simulation

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    params = planning.load_params(args.params)
    costs = {t: np.array(params.task(t).costs) for t in TASKS}
    profiles = parse_profiles(args.profiles)
    meta = {
        "children": args.children,
        "seed": args.seed,
        "profiles": args.profiles,
        "params": str(args.params) if args.params else "runtime/planning/study.json",
        "reward": params.reward,
        "scenario": str(args.scenario),
        "modes": list(args.modes),
        "runs": {},
    }
    for mode in args.modes:
        spec = SimulationSpec(
            scenario=args.scenario.resolve(), modes=(mode,), params=args.params.resolve() if args.params else None
        )
        started = time.perf_counter()
        result = run_simulation(spec, args.children, profiles=profiles, seed=args.seed, jobs=args.jobs)
        wall = time.perf_counter() - started
        arrays = _arrays(result.children, costs, params.reward)
        np.savez_compressed(out / f"{mode}.npz", **arrays)
        meta["runs"][mode] = {
            "wall_s": round(wall, 1),
            "outcomes": result.outcomes(),
            "assessed_equals_true": result.assessment_agreement(),
        }
        (out / "study.json").write_text(json.dumps(meta, indent=2))
        print(f"{mode}: {args.children} sessions in {wall:.0f} s", flush=True)
    return 0


def _fast(args: argparse.Namespace) -> int:
    from runtime.planning import oassistme as planning
    from runtime.planning.belief import AdaptivePlanner
    from runtime.provider.assessment import estimate_feature
    from runtime.provider.modes import plan_for
    from runtime.sim.batch import parse_profiles

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    params = planning.load_params(args.params)
    child_params = planning.load_params(args.child_params) if args.child_params else params
    child_weights = {t: child_params.task(t).model("basic").weights[:3] for t in TASKS}
    profiles = parse_profiles(args.profiles)
    adaptive = AdaptivePlanner(params, TASKS, params.reward)
    cache: dict[tuple[str, int, int], list[int]] = {}

    def optimal(task: str, profile: int, horizon: int) -> list[int]:
        key = (task, profile, horizon)
        if key not in cache:
            cache[key] = list(planning.plan(params.task(task), profile, horizon, params.reward).sequence)
        return list(cache[key])

    def p_true(task: str, true: int, level: int) -> float:
        w0, w1, w2 = child_weights[task]
        return 1.0 / (1.0 + math.exp(-(w0 + w1 * true + w2 * level)))

    meta = {
        "children": args.children,
        "seed": args.seed,
        "profiles": args.profiles,
        "modes": list(args.modes),
        "params": str(args.params) if args.params else "runtime/planning/study.json",
        "child_params": str(args.child_params) if args.child_params else "the planner's",
        "reward": params.reward,
        "engine": "fast (task instances only)",
        "runs": {},
    }
    costs = {t: np.array(params.task(t).costs) for t in TASKS}
    for mode in args.modes:
        started = time.perf_counter()
        m = args.children
        arrays: dict[str, np.ndarray] = {}
        for task in TASKS:
            arrays[f"{task}_trials"] = np.zeros((m, MAIN_INSTANCES), dtype=np.int8)
            arrays[f"{task}_success_trial"] = np.zeros((m, MAIN_INSTANCES), dtype=np.int8)
            arrays[f"{task}_success_level"] = np.zeros((m, MAIN_INSTANCES), dtype=np.int8)
            arrays[f"{task}_cost"] = np.zeros((m, MAIN_INSTANCES))
            arrays[f"{task}_true"] = np.zeros(m, dtype=np.int8)
            arrays[f"{task}_assessed"] = np.zeros(m, dtype=np.int8)
        for i in range(m):
            seeds = np.random.SeedSequence(args.seed, spawn_key=(args.start + i,)).spawn(3)
            true_profile = profiles.draw(np.random.default_rng(seeds[0]))
            slots = np.random.default_rng(seeds[1]).random((len(TASKS), 4 + MAIN_INSTANCES, 4))  # CRN per trial slot
            explore_rng = np.random.default_rng(seeds[2])
            belief = adaptive.session()
            learns = mode == "adaptive"  # the other modes do not read the belief: no need to update it
            for j, task in enumerate(TASKS):
                true = true_profile[task]
                samples = []
                for k in range(4):
                    sample = 5
                    for level in range(1, 5):
                        ok = bool(slots[j, k, level - 1] < p_true(task, true, level))
                        if learns:
                            belief.observe(task, level, ok)
                        if ok:
                            sample = level
                            break
                    samples.append(sample)
                feature = estimate_feature(samples)
                arrays[f"{task}_true"][i], arrays[f"{task}_assessed"][i] = true, feature or 0
                for k in range(MAIN_INSTANCES):
                    plan = plan_for(
                        mode, task, feature=feature, horizon=4, rng=explore_rng, optimal=optimal, learner=belief
                    )
                    executed: list[int] = []
                    success_trial = 0
                    for t in range(4):
                        level = plan[t]
                        executed.append(level)
                        ok = bool(slots[j, 4 + k, t] < p_true(task, true, level))
                        if learns:
                            belief.observe(task, level, ok)
                        if ok:
                            success_trial = t + 1
                            break
                        if mode == "adaptive" and t < 3:
                            plan = plan[: t + 1] + belief.plan(task, 3 - t)
                    arrays[f"{task}_trials"][i, k] = len(executed)
                    arrays[f"{task}_success_trial"][i, k] = success_trial
                    arrays[f"{task}_success_level"][i, k] = executed[-1] if success_trial else 0
                    arrays[f"{task}_cost"][i, k] = float(costs[task][np.array(executed) - 1].sum()) - (
                        params.reward if success_trial else 0.0
                    )
        np.savez_compressed(out / f"{mode}.npz", **arrays)
        wall = time.perf_counter() - started
        meta["runs"][mode] = {"wall_s": round(wall, 1)}
        (out / "study.json").write_text(json.dumps(meta, indent=2))
        print(f"{mode}: {m} children in {wall:.0f} s", flush=True)
    return 0


def _merge(args: argparse.Namespace) -> int:
    """Join runs into one study folder: the modes of all, the children of runs split by `--start`
    concatenated in the order given."""
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    parts: dict[str, list[dict[str, np.ndarray]]] = {}
    meta: dict[str, Any] = {}
    for folder in args.folders:
        m, data = _load(folder)
        meta = meta or m
        for mode, arrays in data.items():
            parts.setdefault(mode, []).append(arrays)
    for mode, pieces in parts.items():
        joined = {key: np.concatenate([p[key] for p in pieces]) for key in pieces[0]}
        np.savez_compressed(out / f"{mode}.npz", **joined)
        meta["children"] = len(joined["JATT_true"])
    meta["modes"] = [m for m in MODES if m in parts]
    meta["runs"] = {}
    (out / "study.json").write_text(json.dumps(meta, indent=2))
    return 0


def _arrays(children: list[Any], costs: dict[str, np.ndarray], reward: float) -> dict[str, np.ndarray]:
    m = len(children)
    arrays: dict[str, np.ndarray] = {}
    for task in TASKS:
        trials = np.full((m, MAIN_INSTANCES), -1, dtype=np.int8)  # -1: no such instance (skipped)
        success_trial = np.zeros((m, MAIN_INSTANCES), dtype=np.int8)  # 0: no success
        success_level = np.zeros((m, MAIN_INSTANCES), dtype=np.int8)
        cost = np.zeros((m, MAIN_INSTANCES))
        for i, child in enumerate(children):
            main = [x for x in child.instances if x["task"] == task and x["phase"] == "main"]
            for k, inst in enumerate(main[:MAIN_INSTANCES]):
                if inst.get("skipped"):
                    continue
                executed = inst["executed"]
                trials[i, k] = len(executed)
                ok = inst["success_trial"] is not None
                success_trial[i, k] = inst["success_trial"] or 0
                success_level[i, k] = inst["success_level"] or 0
                cost[i, k] = float(costs[task][np.array(executed, dtype=int) - 1].sum()) - (reward if ok else 0.0)
        arrays[f"{task}_trials"] = trials
        arrays[f"{task}_success_trial"] = success_trial
        arrays[f"{task}_success_level"] = success_level
        arrays[f"{task}_cost"] = cost
        arrays[f"{task}_true"] = np.array([c.profile[task] for c in children], dtype=np.int8)
        arrays[f"{task}_assessed"] = np.array(
            [(c.assessed or {}).get(FEATURE[task], 0) for c in children], dtype=np.int8
        )
    return arrays


# --- statistics --------------------------------------------------------------------------------


def ratio(y: np.ndarray, n: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Σy / Σn over children, its delta-method standard error, and each child's influence."""
    total = n.sum()
    if total == 0:
        return math.nan, math.nan, np.zeros_like(y, dtype=float)
    r = y.sum() / total
    influence = (y - r * n) / (total / len(n))
    se = math.sqrt((influence**2).sum() / (len(n) * (len(n) - 1)))
    return float(r), se, influence


def _child_sums(data: dict[str, np.ndarray], task: str, keep: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    trials = data[f"{task}_trials"][keep]
    ran = trials >= 0
    st = data[f"{task}_success_trial"][keep]
    success = (st > 0) & ran
    n = ran.sum(axis=1).astype(float)
    return {
        "cost": (np.where(ran, data[f"{task}_cost"][keep], 0.0).sum(axis=1), n),
        "within_2": ((success & (st <= 2)).sum(axis=1).astype(float) * 100, n),
        "within_4": (success.sum(axis=1).astype(float) * 100, n),
        "trials": (np.where(ran, trials, 0).sum(axis=1).astype(float), n),
        "level": (
            np.where(success, data[f"{task}_success_level"][keep], 0).sum(axis=1).astype(float),
            success.sum(axis=1).astype(float),
        ),
    }


def _load(folder: Path) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    meta = json.loads((folder / "study.json").read_text())
    data = {}
    for mode in meta["modes"]:
        path = folder / f"{mode}.npz"
        if path.exists():
            with np.load(path) as z:
                data[mode] = {k: z[k] for k in z.files}
    return meta, data


def _cell(r: float, se: float, digits: int) -> str:
    return f"{r:.{digits}f} ± {Z95 * se:.{digits}f}"


METRICS = (("cost", 1), ("within_2", 1), ("within_4", 1), ("trials", 2), ("level", 2))


def _table(args: argparse.Namespace) -> int:
    meta, data = _load(args.folder)
    modes = [m for m in meta["modes"] if m in data]
    reference = "optimal" if "optimal" in data else modes[0]
    print(
        f"{meta['children']} children per mode, seed {meta['seed']}, profiles `{meta['profiles']}`, "
        f"parameters {meta['params']}, R = {meta['reward']:g}; ± is the 95 % CI (child as unit)\n"
    )
    for task in TASKS:
        first = data[modes[0]]
        agree = float(np.mean(first[f"{task}_assessed"] == first[f"{task}_true"]))
        print(f"**{task}** (assessed {FEATURE[task]} = true profile for {100 * agree:.1f} % of the children)\n")
        print(
            f"| mode | expected cost | Δ cost vs {reference} | within-2 % | within-4 % | mean trials | mean successful level |"
        )
        print("|---|---|---|---|---|---|---|")
        everyone = np.ones(len(first[f"{task}_true"]), dtype=bool)
        ref = _child_sums(data[reference], task, everyone)
        for mode in modes:
            sums = _child_sums(data[mode], task, everyone)
            cells = []
            for name, digits in METRICS:
                r, se, _ = ratio(*sums[name])
                cells.append(_cell(r, se, digits))
            diff = _paired(sums["cost"], ref["cost"])
            cells.insert(1, "—" if mode == reference else _cell(*diff, 1))
            print(f"| {mode} | " + " | ".join(cells) + " |")
        print()
        _by_profile(data, modes, task, reference)
    return 0


def _paired(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> tuple[float, float]:
    """Difference of two ratio estimates on the same children (common random numbers)."""
    ra, _, ia = ratio(*a)
    rb, _, ib = ratio(*b)
    d = ia - ib
    return ra - rb, math.sqrt((d**2).sum() / (len(d) * (len(d) - 1)))


def _by_profile(data: dict[str, dict[str, np.ndarray]], modes: list[str], task: str, reference: str) -> None:
    first = data[modes[0]]
    true, assessed = first[f"{task}_true"], first[f"{task}_assessed"]
    print(f"{task}, expected cost by true profile and whether the assessment found it (n children):\n")
    print("| true profile | assessed | n | " + " | ".join(modes) + f" | adaptive − {reference} |")
    print("|---|---|---|" + "---|" * len(modes) + "---|")
    for level in (1, 2, 3, 4):
        for label, keep in (
            ("right", (true == level) & (assessed == level)),
            ("wrong", (true == level) & (assessed != level)),
        ):
            if keep.sum() < 2:
                continue
            cells = []
            for mode in modes:
                r, se, _ = ratio(*_child_sums(data[mode], task, keep)["cost"])
                cells.append(_cell(r, se, 1))
            diff = "—"
            if "adaptive" in data and reference in data:
                diff = _cell(
                    *_paired(
                        _child_sums(data["adaptive"], task, keep)["cost"],
                        _child_sums(data[reference], task, keep)["cost"],
                    ),
                    1,
                )
            print(f"| {level} | {label} | {int(keep.sum())} | " + " | ".join(cells) + f" | {diff} |")
    print()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(required=True)
    run = sub.add_parser("run")
    run.add_argument("--children", type=int, default=10000)
    run.add_argument("--seed", type=int, default=16)
    run.add_argument("--jobs", type=int, default=2)
    run.add_argument("--profiles", default=STUDY_LIKE)
    run.add_argument("--params", type=Path)
    run.add_argument("--scenario", type=Path, default=Path("scenarios/planning_study.toml"))
    run.add_argument("--modes", type=lambda s: tuple(s.split(",")), default=MODES)
    run.add_argument("--out", type=Path, required=True)
    run.set_defaults(handler=_run)
    fast = sub.add_parser("fast")
    fast.add_argument("--children", type=int, default=10000)
    fast.add_argument("--seed", type=int, default=16)
    fast.add_argument("--start", type=int, default=0, help="first child index (to split a run between processes)")
    fast.add_argument("--profiles", default=STUDY_LIKE)
    fast.add_argument("--params", type=Path)
    fast.add_argument("--child-params", type=Path)
    fast.add_argument("--modes", type=lambda s: tuple(s.split(",")), default=MODES)
    fast.add_argument("--out", type=Path, required=True)
    fast.set_defaults(handler=_fast)
    merge = sub.add_parser("merge")
    merge.add_argument("folders", type=Path, nargs="+")
    merge.add_argument("--out", type=Path, required=True)
    merge.set_defaults(handler=_merge)
    table = sub.add_parser("table")
    table.add_argument("folder", type=Path)
    table.set_defaults(handler=_table)
    args = parser.parse_args(argv)
    handler: Any = args.handler
    return int(handler(args))


if __name__ == "__main__":
    sys.exit(main())
