"""User-facing errors: a bad file, option or message gets one clear line and exit code 2.

Raise `UserError` anywhere a user's input is wrong; the CLI prints it without a traceback.
"""
from __future__ import annotations

from pathlib import Path

EXIT_USER_ERROR = 2


class UserError(Exception):
    """A mistake in what the user gave us: a file, a place in it, and the problem.

    `where` is the location inside the file: a key path (``parts[3].still``) or ``line 12``.
    """

    def __init__(self, problem: str, *, file: str | Path | None = None, where: str | None = None) -> None:
        self.problem = problem
        self.file = str(file) if file is not None else None
        self.where = where
        super().__init__(self.format())

    def format(self) -> str:
        parts = [p for p in (self.file, self.where) if p]
        prefix = ": ".join(parts)
        return f"{prefix}: {self.problem}" if prefix else self.problem
