"""Simulated children like the lab's own (issue 19 §6): how close each `fit` model brings the
simulated per-mode metrics to those of the logs it was fitted on.

The "lab" is a simulation whose children answer with a model the study's basic weights do not
have: less successful at first, better with each trial of an instance (a trial model, weights
`LAB_WEIGHTS`). Its logs (`simulate --record`, modes assess, therapy and explore) are what a lab
would have. On them: `fit --modes assess,therapy,explore --model M` for each of the four models,
(profile predictor: the assessed profile, as a lab has it, and the true one, which only a
simulation knows), then `simulate --child-model FIT` with other children (another seed), and the distance of its
metrics to the lab's, per mode and task: mean |Δ mean trials| and mean |Δ within-T success %|.
The default child (the study's basic weights, no `--child-model`) is the baseline in the same run.

Prints JSON lines ``{"name", "unit", "value", ...}``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "scenarios" / "storytelling.toml"
CHILDREN = 200
LAB_SEED, SIM_SEED = 11, 12
MODELS = ("basic", "trial", "cost", "repetition")
# what a lab has (the session's assessed profile), and what only a simulation knows (the true one)
PROFILE_SOURCES = tuple(os.environ.get("BENCH_CHILD_MODEL_PROFILES", "assessed,simulated").split(","))
# const, profile, action, trial: half as likely to answer a first trial, more likely with each trial
LAB_WEIGHTS = {"JATT": [0.6, -0.98, 0.79, 0.6], "NAME": [0.3, -1.74, 0.65, 0.5]}


def _cli(*args: str) -> str:
    done = subprocess.run([sys.executable, "-m", "runtime.cli", *args], capture_output=True, text=True, cwd=REPO)
    if done.returncode != 0:
        raise RuntimeError(f"{args[0]} failed: {done.stderr}")
    return done.stdout


def _lab_model(path: Path) -> None:
    study = json.loads((REPO / "runtime" / "planning" / "study.json").read_text(encoding="utf-8"))
    for task, weights in LAB_WEIGHTS.items():
        study["tasks"][task]["models"] = {"trial": {"predictors": ["const", "profile", "action", "trial"],
                                                    "weights": weights}}
    path.write_text(json.dumps(study), encoding="utf-8")


def _simulate(*extra: str, seed: int) -> dict[tuple[str, str], dict[str, Any]]:
    out = json.loads(_cli("simulate", str(SCENARIO), "--children", str(CHILDREN), "--seed", str(seed), "--jobs", "2",
                          "--modes", "therapy,explore", "--json", *extra))
    return {(m["mode"], m["task"]): m for m in out["metrics"]}


def _distance(sim: dict[tuple[str, str], dict[str, Any]], lab: dict[tuple[str, str], dict[str, Any]],
              field: str) -> float:
    keys = [k for k in lab if k in sim and lab[k][field] is not None and sim[k][field] is not None]
    return sum(abs(sim[k][field] - lab[k][field]) for k in keys) / len(keys)


def _line(name: str, sim: dict[tuple[str, str], dict[str, Any]], lab: dict[tuple[str, str], dict[str, Any]]) -> None:
    print(json.dumps({"name": f"child_model.{name}.mean_abs_diff_trials", "unit": "trials",
                      "value": round(_distance(sim, lab, "mean_trials"), 3),
                      "within_T_pct_mean_abs_diff": round(_distance(sim, lab, "within_T_pct"), 2),
                      "per_mode_trials": {f"{m}/{t}": v["mean_trials"] for (m, t), v in sim.items()}}), flush=True)


def run() -> None:
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        lab_model, logs = tmp / "lab.json", tmp / "logs"
        _lab_model(lab_model)
        lab = _simulate("--child-model", str(lab_model), "--record", str(logs), seed=LAB_SEED)
        print(json.dumps({"name": "child_model.lab.per_mode_trials", "unit": "trials", "value": None,
                          "per_mode_trials": {f"{m}/{t}": v["mean_trials"] for (m, t), v in lab.items()}}), flush=True)
        _line("default_basic_weights", _simulate(seed=SIM_SEED), lab)
        files = [str(p) for p in sorted(logs.glob("*.mcap"))]
        for source in PROFILE_SOURCES:
            for model in MODELS:
                fitted = tmp / f"{model}-{source}.json"
                _cli("fit", *files, "--modes", "assess,therapy,explore", "--model", model, "--profile", source,
                     "--out", str(fitted))
                _line(f"fitted_{model}.{source}_profile", _simulate("--child-model", str(fitted), seed=SIM_SEED), lab)


if __name__ == "__main__":
    run()
