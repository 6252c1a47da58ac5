"""Code rules that a reviewer would otherwise have to remember (see docs/CONVENTIONS.md)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _calls_to_wait_for(path: Path) -> list[int]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return [node.lineno for node in ast.walk(tree)
            if isinstance(node, ast.Attribute) and node.attr == "wait_for"
            and isinstance(node.value, ast.Name) and node.value.id == "asyncio"]


def test_no_asyncio_wait_for_in_the_engine() -> None:
    """Python 3.11's asyncio.wait_for can swallow an outside cancellation (a pause, a SIGTERM)."""
    offenders = [f"{path.relative_to(REPO)}:{line}"
                 for package in ("runtime", "behaviours") for path in sorted((REPO / package).rglob("*.py"))
                 for line in _calls_to_wait_for(path)]
    assert offenders == [], "use asyncio.timeout() or asyncio.wait(): " + ", ".join(offenders)


def test_the_rule_sees_a_wait_for_call(tmp_path: Path) -> None:
    sample = tmp_path / "sample.py"
    sample.write_text("import asyncio\nasync def f(x):\n    return await asyncio.wait_for(x, 1)\n")
    assert _calls_to_wait_for(sample) == [3]


def test_every_test_named_for_a_promise_exists() -> None:
    """docs/CONVENTIONS.md's claim → test table names real tests (a renamed test must be renamed there)."""
    import re

    text = (REPO / "docs" / "CONVENTIONS.md").read_text(encoding="utf-8")
    table = text.split("## Promises and the tests that hold them", 1)[1]
    named = re.findall(r"`(test_\w+\.py)::(test_\w+)`", table)
    assert len(named) > 40
    missing = []
    for file, test in named:
        source = (REPO / "tests" / file).read_text(encoding="utf-8")
        if not re.search(rf"^(async )?def {test}\(", source, re.M):
            missing.append(f"{file}::{test}")
    assert missing == [], "named in docs/CONVENTIONS.md but not found: " + ", ".join(missing)
