"""Perception events: what the robot perceives (a word, a head touch, a located sound), checked.

One table of the keys each kind may have (`PERCEPTION_KEYS`), used by the fake robot's inject
command and by perception scripts alike; the NAOqi backend produces events of the same shape.
"""

from __future__ import annotations

import json
import math
from typing import Any

# The keys a perception event of each kind may have besides its kind ("event", or "kind"): what
# validate_perception reads. Any other key is refused (a misspelt "azimuth" would be dropped
# silently); perception scripts (runtime.receiver.scripts) use the same table.
PERCEPTION_KEYS: dict[str, tuple[str, ...]] = {
    "touch": ("sensor",),
    "word": ("text", "confidence", "azimuth_deg"),
    "sound": ("azimuth_deg", "energy"),
}
PERCEPTION_KINDS = tuple(PERCEPTION_KEYS)
KEY_SHOWN_MAX = 60  # characters of an unknown key quoted in an error


def validate_perception(event: Any, also_known: tuple[str, ...] = ()) -> dict[str, Any]:
    """Check an injected perception event; raise ValueError naming the problem.

    `also_known`: keys the caller strips before (a perception script's "t"), named among the known."""
    if not isinstance(event, dict):
        raise ValueError("a perception event must be a JSON object")
    kind = event.get("event", event.get("kind"))
    if kind not in PERCEPTION_KINDS:
        raise ValueError(f"perception event kind must be one of {', '.join(PERCEPTION_KINDS)}, not {kind!r}")
    _refuse_unknown_keys(event, kind, also_known)
    clean: dict[str, Any] = {"kind": kind}
    if kind == "word":
        if not isinstance(event.get("text"), str) or not event["text"].strip():
            raise ValueError("a 'word' event needs a non-empty 'text'")
        clean["text"] = event["text"]
        clean["confidence"] = _number(event, "confidence", 1.0, 0.0, 1.0)
        if "azimuth_deg" in event:
            clean["azimuth_deg"] = _number(event, "azimuth_deg", 0.0, -180.0, 180.0)
    elif kind == "touch":
        sensor = event.get("sensor", "head_front")
        if sensor not in ("head_front", "head_middle", "head_rear"):
            raise ValueError(f"'sensor' must be head_front, head_middle or head_rear, not {sensor!r}")
        clean["sensor"] = sensor
    else:
        clean["azimuth_deg"] = _number(event, "azimuth_deg", 0.0, -180.0, 180.0)
        clean["energy"] = _number(event, "energy", 1.0, 0.0, 1e6)
    return clean


def _refuse_unknown_keys(event: dict[Any, Any], kind: str, also_known: tuple[str, ...] = ()) -> None:
    """A misspelt key ("azimuth" for "azimuth_deg") would be dropped silently: refuse it."""
    known = (*also_known, "event", *PERCEPTION_KEYS[kind])
    for key in event:
        if key not in known and key != "kind":
            raise ValueError(f'unknown key {_shown_key(key)} for a "{kind}" event (known: {", ".join(known)})')


def _shown_key(key: Any) -> str:
    text = json.dumps(key) if isinstance(key, str) else repr(key)
    return text if len(text) <= KEY_SHOWN_MAX else text[: KEY_SHOWN_MAX - 1] + "…"


def _finite(value: float) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer beyond any float (JSON allows 1000-digit numbers)
        return False


def _number(event: dict[str, Any], key: str, default: float, low: float, high: float) -> float:
    value = event.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not _finite(value):
        raise ValueError(f"'{key}' must be a number")
    if not low <= value <= high:
        raise ValueError(f"'{key}' must be between {low:g} and {high:g}, not {value}")
    return float(value)
