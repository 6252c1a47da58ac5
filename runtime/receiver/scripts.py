"""Perception scripts: timed perception events fed to the fake robot, for scripted receiver runs.

JSON lines `{"t": 2.0, "event": "word", "text": "NAO!", "azimuth_deg": 60}`; '#' lines are comments.
The keys besides "t" and "event" are the fake robot's own (`PERCEPTION_KEYS`), so a script and a
ZeroMQ inject accept the same events.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.core.errors import UserError
from runtime.robots.perception import PERCEPTION_KEYS, validate_perception

SCRIPT_MAX_S = 24 * 3600  # the last time a perception script line may have
SCRIPT_KEYS: dict[str, tuple[str, ...]] = PERCEPTION_KEYS


@dataclass(frozen=True)
class ScriptEvent:
    t: float
    event: dict[str, Any]  # as injected into the fake robot (validated)
    line: int


def load_perception_script(path: Path) -> list[ScriptEvent]:
    """JSON lines `{"t": 2.0, "event": "word", "text": "NAO!", "azimuth_deg": 60}`; '#' lines are comments."""
    path = Path(path)
    if not path.is_file():
        raise UserError("perception script not found", file=path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise UserError(f"not UTF-8 text (byte {exc.start})", file=path) from None
    events: list[ScriptEvent] = []
    for number, text in enumerate(lines, 1):
        if not text.strip() or text.lstrip().startswith("#"):
            continue
        events.append(_script_line(text, path, number, functools.partial(validate_perception, also_known=("t",))))
    if not events:
        raise UserError("the perception script has no events", file=path)
    return sorted(events, key=lambda e: (e.t, e.line))


def _script_line(text: str, path: Path, number: int, validate: Callable[[Any], dict[str, Any]]) -> ScriptEvent:
    where = f"line {number}"
    try:
        item = json.loads(text)
    except (ValueError, RecursionError) as exc:  # RecursionError: [[[[…]]]] nested too deep
        raise UserError(f"not JSON: {exc}", file=path, where=where) from None
    if not isinstance(item, dict):
        raise UserError("each line is a JSON object", file=path, where=where)
    t = item.get("t")
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 <= t <= SCRIPT_MAX_S:
        got = "it is missing" if t is None else f"got {json.dumps(t)[:40]}"
        raise UserError(
            f"'t' (seconds from the start) must be a number from 0 to {SCRIPT_MAX_S} (24 h), {got}",
            file=path,
            where=where,
        )
    raw = {k: v for k, v in item.items() if k != "t"}
    try:
        validate(raw)
    except ValueError as exc:
        raise UserError(str(exc), file=path, where=where) from None
    return ScriptEvent(t=float(t), event=raw, line=number)
