"""The score of `make mutate` over the mutants it was asked to run (docs/testing.md).

    .venv/bin/python scripts/mutation_summary.py [--list STATUS]

`mutmut results` lists every mutant of the mutated files, also those outside the Makefile's
`MUTATE` globs (never run: "not checked"). This counts only the mutants the globs name, per
function, from mutmut's own records (`mutants/**/*.py.meta`). A survivor named in backticks in
docs/testing.md's "Survivors judged equivalent" section is counted as equivalent, not survived.
"""

from __future__ import annotations

import argparse
import collections
import fnmatch
import json
import re
import shlex
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STATUS = {
    1: "killed",
    3: "killed",
    0: "survived",
    5: "no tests",
    33: "no tests",
    34: "skipped",
    36: "timeout",
    -24: "timeout",
    24: "timeout",
    152: "timeout",
    255: "timeout",
    None: "not checked",
    37: "type check",
    -11: "segfault",
    -9: "segfault",
}
COLUMNS = ["killed", "survived", "equivalent", "no tests", "timeout", "not checked"]


def mutate_globs() -> list[str]:
    found = re.search(r"^MUTATE \?= (.*?)\n\n", (ROOT / "Makefile").read_text(), re.S | re.M)
    assert found, "no MUTATE ?= … in the Makefile"
    return shlex.split(found.group(1).replace("\\\n", " "))


def equivalents() -> set[str]:
    text = (ROOT / "docs" / "testing.md").read_text()
    section = text.split("### Survivors judged equivalent", 1)[-1].split("\n## ", 1)[0].split("\n### ", 1)[0]
    return set(re.findall(r"`([\w.ǁ]+__mutmut_\d+)`", section))


def statuses() -> dict[str, str]:
    codes: dict[str, int | None] = {}
    for meta in (ROOT / "mutants").rglob("*.py.meta"):
        codes.update(json.loads(meta.read_text())["exit_code_by_key"])
    globs, same = mutate_globs(), equivalents()
    out = {}
    for name, code in sorted(codes.items()):
        if any(fnmatch.fnmatchcase(name, g) for g in globs):
            status = STATUS.get(code, f"suspicious ({code})")
            out[name] = "equivalent" if status == "survived" and name in same else status
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--list", metavar="STATUS", help="print the mutants of one status instead")
    args = parser.parse_args()
    found = statuses()
    if args.list:
        print("\n".join(name for name, status in found.items() if status == args.list))
        return
    rows: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    for name, status in found.items():
        rows[name.rsplit("__mutmut_", 1)[0]][status] += 1
    total = sum(rows.values(), collections.Counter[str]())
    print("| function | " + " | ".join(COLUMNS) + " | all |")
    print("|---" * (len(COLUMNS) + 2) + "|")
    for function, counts in rows.items():
        print(f"| {function} | " + " | ".join(str(counts[c]) for c in COLUMNS) + f" | {sum(counts.values())} |")
    print("| **total** | " + " | ".join(str(total[c]) for c in COLUMNS) + f" | {sum(total.values())} |")
    other = {k: v for k, v in total.items() if k not in COLUMNS}
    n, killed, same = sum(total.values()), total["killed"], total["equivalent"]
    print(
        f"\nkilled {killed} of {n} ({100 * killed / max(n, 1):.1f} %); of the {n - same} not judged equivalent: "
        f"{100 * killed / max(n - same, 1):.1f} %" + (f"; also {other}" if other else "")
    )


if __name__ == "__main__":
    main()
