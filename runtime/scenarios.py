"""Scenario files of every kind: `load_scenario(path)` reads the file's `kind` and returns the
`Program` the session runs (storytelling: `runtime.provider`; receiver: `runtime.receiver`).

The one place that knows every kind; the session itself knows none (`runtime.session.contracts`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from runtime.core.errors import UserError
from runtime.core.validation import read_toml

if TYPE_CHECKING:
    from runtime.session.contracts import Program

KINDS = ("storytelling", "receiver")


def load_scenario(path: Path) -> Program:
    """The scenario at `path`, validated with everything it names (story, media, behaviours)."""
    path = Path(path)
    raw = read_toml(path)
    kind = raw.get("kind", "storytelling")
    # Each kind's code is imported only when a file of that kind is loaded.
    if kind == "receiver":  # the reversed tasks (robot as a simulated child)
        from runtime.receiver.program import load_receiver

        return load_receiver(path, raw)
    if kind != "storytelling":
        raise UserError(
            f"unknown scenario kind {kind!r}: expected 'storytelling' or 'receiver'", file=path, where="kind"
        )
    from runtime.provider.program import load_storytelling

    return load_storytelling(path, raw)
