"""How fast the command line starts (the structure issue's goals), as whole processes.

Each command is timed against its baseline measured in the same run, interleaved (A B A B …) so
that a busy moment of the machine hits both:
  `nao-session --help`                               vs a bare `python -c pass`            (goal ≤ 4×)
  `plan --task JATT --profile 2`                     vs `python -c "import numpy"`         (goal ≤ 1.6×)
  `validate scenarios/storytelling.toml`             vs `python -c "import numpy"`         (goal ≤ 1.6×)

Prints JSON lines: one per command and per baseline (`unit` ms, p50 and p99 of the wall time),
and one ratio line per pair (`unit` "x", the ratio of the medians, and the median of the pairwise
ratios).
"""
from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RUNS = 21
CLI = [sys.executable, "-m", "runtime.cli"]
BARE = [sys.executable, "-c", "pass"]
NUMPY = [sys.executable, "-c", "import numpy"]
PAIRS = (
    ("cli_help", [*CLI, "--help"], "python_bare", BARE),
    ("cli_plan", [*CLI, "plan", "--task", "JATT", "--profile", "2"], "python_numpy", NUMPY),
    ("cli_validate", [*CLI, "validate", "scenarios/storytelling.toml"], "python_numpy", NUMPY),
)


def _wall_ms(argv: list[str]) -> float:
    started = time.perf_counter()
    subprocess.run(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return (time.perf_counter() - started) * 1e3


def _p99(samples: list[float]) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def _line(name: str, samples: list[float]) -> None:
    print(json.dumps({"name": name, "unit": "ms", "p50": round(statistics.median(samples), 2),
                      "p99": round(_p99(samples), 2), "n": len(samples)}), flush=True)


def run() -> None:
    for name, command, base_name, baseline in PAIRS:
        _wall_ms(command), _wall_ms(baseline)  # warm the file cache
        ours: list[float] = []
        base: list[float] = []
        for _ in range(RUNS):
            ours.append(_wall_ms(command))
            base.append(_wall_ms(baseline))
        _line(name, ours)
        _line(f"{base_name} (baseline of {name})", base)
        ratios = [a / b for a, b in zip(ours, base, strict=True)]
        print(json.dumps({"name": f"{name} / {base_name}", "unit": "x",
                          "value": round(statistics.median(ours) / statistics.median(base), 2),
                          "p50_pairwise": round(statistics.median(ratios), 2), "n": RUNS}), flush=True)


if __name__ == "__main__":
    run()
