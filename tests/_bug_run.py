"""Run `nao-session …` with a bug planted in the in-process fake robot: its 12th command raises
ZeroDivisionError with the child's name in the message (as a careless f-string would).

Used by tests/test_session_exits.py to check what the real command line does with an internal
error: exit code 1, the robot stopped, the screens black, a crash report without the name.

usage: python tests/_bug_run.py CHILD_NAME ARGS…   (ARGS as for nao-session)
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from runtime.cli.main import main  # noqa: E402
from runtime.robots import fake  # noqa: E402


def plant(name: str) -> None:
    original = fake.InProcessFakeRobot.execute
    calls = {"n": 0}

    async def execute(self: fake.InProcessFakeRobot, op: str, args: dict[str, Any]) -> dict[str, Any]:
        calls["n"] += 1
        if calls["n"] == 12:
            raise ZeroDivisionError(f"a bug while talking to {name}")
        return await original(self, op, args)

    fake.InProcessFakeRobot.execute = execute  # type: ignore[method-assign]


if __name__ == "__main__":
    plant(sys.argv[1])
    sys.exit(main(sys.argv[2:]))
