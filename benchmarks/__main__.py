"""Run every benchmark module: ``python -m benchmarks [NAME_SUBSTRING ...]``.

Each ``benchmarks/bench_*.py`` module is imported and its ``run()`` called in isolation: a bench
that fails prints a JSON line ``{"name": <module>, "unit": "error", "value": <message>}`` (and its
traceback on stderr) and the others still run. The exit status is 1 when any bench failed.
"""
from __future__ import annotations

import importlib
import json
import os
import sys
import traceback
from pathlib import Path


def _modules(filters: list[str]) -> list[str]:
    here = Path(__file__).resolve().parent
    names = sorted(p.stem for p in here.glob("bench_*.py"))
    return [n for n in names if not filters or any(f in n for f in filters)]


def _run_one(name: str) -> bool:
    try:
        module = importlib.import_module(f"benchmarks.{name}")
        module.run()
    except (KeyboardInterrupt, BrokenPipeError):
        raise
    except BaseException as exc:  # noqa: BLE001 - one failing bench must not stop the rest
        traceback.print_exc(file=sys.stderr)
        print(json.dumps({"name": name, "unit": "error", "value": f"{type(exc).__name__}: {exc}"}), flush=True)
        return False
    sys.stdout.flush()
    return True


def main(argv: list[str]) -> int:
    results = [_run_one(name) for name in _modules(argv)]
    return 0 if all(results) else 1


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except BrokenPipeError:  # the reader went away (`| head`): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)
