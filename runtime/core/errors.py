"""User-facing errors: a bad file, option or message gets one clear line and exit code 2.

Raise `UserError` anywhere a user's input is wrong; the CLI prints it without a traceback.
A file with several problems names them all: `also` holds the others as (where, problem) pairs;
they join the first line when everything is short, else follow it, one per line.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

EXIT_USER_ERROR = 2
ONE_LINE_MAX = 160  # characters: longer lists of problems get one line each


class UserError(Exception):
    """A mistake in what the user gave us: a file, a place in it, and the problem.

    `where` is the location inside the file: a key path (``parts[3].still``) or ``line 12``.
    """

    def __init__(
        self,
        problem: str,
        *,
        file: str | Path | None = None,
        where: str | None = None,
        also: Sequence[tuple[str | None, str]] = (),
    ) -> None:
        self.problem = problem
        self.file = str(file) if file is not None else None
        self.where = where
        self.also = tuple(also)
        super().__init__(self.format())

    def format(self) -> str:
        first = _joined(self.file, self.where, self.problem)
        if not self.also:
            return first
        others = [_joined(where, problem) for where, problem in self.also]
        one_line = "; ".join([first, *others])
        if len(one_line) <= ONE_LINE_MAX and "\n" not in one_line:
            return one_line
        count = len(others)
        head = f"{first} (and {count} more problem{'s' if count > 1 else ''}, below)"
        return "\n".join([head, *(f"  {line}" for line in others)])


def _joined(*parts: str | None) -> str:
    return ": ".join(p for p in parts if p)
