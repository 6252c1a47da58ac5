"""The receiver behaviours (thesis table 5.2): the robot as a simulated child, as data + small code.

`load_behaviours()` reads `receiver_behaviours.toml` (the file documents its format), checks it
and returns a `BehaviourLibrary`. A `ReceiverBehaviour` is one way of showing one value of one
feature: the actions of table 5.1 that trigger it, at which attempt it responds, its
behavioural-channel vector (§4.3.4) and its *beats* — lists of robot actions run at the same
time, one beat after the other. `perform_blend()` runs the behaviours selected for a task at the
same time (SNACK blends LANG and PNT), through the `Robot` facade so every command is logged.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from runtime.adossim.gbs import check_channels
from runtime.core.concurrency import run_together
from runtime.core.errors import UserError
from runtime.robots.port import PLACES, Robot

FEATURES = ("RNA", "RJA", "LANG", "PNT")
TASK_FEATURES: dict[str, tuple[str, ...]] = {"NAME": ("RNA",), "JATT": ("RJA",), "SNACK": ("LANG", "PNT")}
FEATURE_TASK = {feature: task for task, features in TASK_FEATURES.items() for feature in features}
VALUES = (0, 1, 2, 3)

# Table 5.1: the therapist's actions, as (task, level).
ACTIONS: dict[str, tuple[str, int]] = {
    "name_therapist": ("NAME", 1),
    "name_familiar": ("NAME", 2),
    "touch": ("NAME", 3),
    "look": ("JATT", 1),
    "look_at_that": ("JATT", 2),
    "object_sound": ("JATT", 3),
    "snack": ("SNACK", 1),
}
SPECIAL_TARGETS = {"$caller": "NAME", "$snack": "SNACK", "$sound": "JATT"}
_OPS = ("look_at", "point", "say", "hold", "leds", "random_gaze")
_EXTRA_KEYS = {"leds": {"color"}, "random_gaze": {"yaw", "pitch", "hold"}}
LED_PATTERNS = ("on", "off", "blink")

Angles = tuple[float, float]
Target = str | dict[str, float]


@dataclass(frozen=True)
class ReceiverBehaviour:
    id: str
    feature: str
    value: int
    description: str
    triggers: tuple[str, ...]
    respond_at_attempt: int
    channels: str
    beats: tuple[tuple[dict[str, Any], ...], ...]
    thesis: bool = False

    @property
    def task(self) -> str:
        return FEATURE_TASK[self.feature]

    def actions(self) -> list[dict[str, Any]]:
        return [action for beat in self.beats for action in beat]

    @property
    def uses_leds(self) -> bool:
        return any("leds" in action for action in self.actions())


@dataclass(frozen=True)
class BehaviourLibrary:
    path: Path
    behaviours: tuple[ReceiverBehaviour, ...]

    def get(self, behaviour_id: str) -> ReceiverBehaviour:
        for behaviour in self.behaviours:
            if behaviour.id == behaviour_id:
                return behaviour
        raise KeyError(behaviour_id)

    @property
    def ids(self) -> list[str]:
        return [b.id for b in self.behaviours]

    def candidates(
        self, feature: str, value: int, pinned: Sequence[str] = (), *, variants: bool = True
    ) -> list[ReceiverBehaviour]:
        """The behaviours of (feature, value): table 5.2's (`thesis`) and, with `variants`, the others;
        only the pinned ones if any of them are pinned (a pinned variant counts even without `variants`)."""
        found = [
            b
            for b in self.behaviours
            if b.feature == feature and b.value == value and (b.thesis or variants or b.id in pinned)
        ]
        chosen = [b for b in found if b.id in pinned]
        return chosen or found


# --- loading ---------------------------------------------------------------------------------------


def default_behaviours_path() -> Path:
    return Path(str(resources.files("behaviours").joinpath("receiver_behaviours.toml")))


def load_behaviours(path: Path | None = None) -> BehaviourLibrary:
    """Read and check a behaviours file; every problem is a UserError naming the file and entry."""
    from runtime.core.validation import read_toml

    path = Path(path) if path is not None else default_behaviours_path()
    raw = read_toml(path)
    entries = raw.get("behaviour")
    if not isinstance(entries, list) or not entries:
        raise UserError("expected [[behaviour]] entries", file=path, where="behaviour")
    behaviours = tuple(_behaviour(entry, path, f"behaviour[{i}]") for i, entry in enumerate(entries))
    _check_library(behaviours, path)
    return BehaviourLibrary(path=path, behaviours=behaviours)


_KEYS = {"id", "feature", "value", "thesis", "description", "triggers", "respond_at_attempt", "channels", "beats"}


def _behaviour(entry: Any, path: Path, where: str) -> ReceiverBehaviour:
    if not isinstance(entry, dict):
        raise UserError("a behaviour is a table", file=path, where=where)
    unknown = sorted(set(entry) - _KEYS)
    if unknown:
        raise UserError("unknown key (check the spelling)", file=path, where=f"{where}.{unknown[0]}")
    try:
        return _parse_behaviour(entry, where)
    except _EntryError as exc:
        raise UserError(exc.problem, file=path, where=exc.where) from None


class _EntryError(Exception):
    def __init__(self, problem: str, where: str) -> None:
        super().__init__(problem)
        self.problem, self.where = problem, where


def _require(entry: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in entry:
        raise _EntryError("required key is missing", f"{where}.{key}")
    value = entry[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is int):
        raise _EntryError(f"wrong type {type(value).__name__}", f"{where}.{key}")
    return value


def _parse_behaviour(entry: dict[str, Any], where: str) -> ReceiverBehaviour:
    behaviour_id = _require(entry, "id", str, where).strip()
    if not behaviour_id or not all(ch.isalnum() or ch in "-_" for ch in behaviour_id):
        raise _EntryError("an id is letters, digits, '-' and '_'", f"{where}.id")
    feature = _require(entry, "feature", str, where)
    if feature not in FEATURES:
        raise _EntryError(f"feature must be one of {', '.join(FEATURES)}, got {feature!r}", f"{where}.feature")
    value = _require(entry, "value", int, where)
    if value not in VALUES:
        raise _EntryError(f"value must be 0, 1, 2 or 3, got {value!r}", f"{where}.value")
    triggers = tuple(_require(entry, "triggers", list, where))
    task = FEATURE_TASK[feature]
    for i, trigger in enumerate(triggers):
        if ACTIONS.get(trigger, ("", 0))[0] != task:
            allowed = [a for a, (t, _) in ACTIONS.items() if t == task]
            raise _EntryError(
                f"{trigger!r} is not an action of task {task} ({', '.join(allowed)})", f"{where}.triggers[{i}]"
            )
    if not triggers:
        raise _EntryError("a behaviour needs at least one trigger", f"{where}.triggers")
    attempt = entry.get("respond_at_attempt", 1)
    if isinstance(attempt, bool) or not isinstance(attempt, int) or not 1 <= attempt <= 10:
        raise _EntryError("must be a whole number from 1 to 10", f"{where}.respond_at_attempt")
    try:
        channels = check_channels(_require(entry, "channels", str, where))
    except ValueError as exc:
        raise _EntryError(str(exc), f"{where}.channels") from None
    beats = _beats(_require(entry, "beats", list, where), task, triggers, f"{where}.beats")
    thesis = entry.get("thesis", False)
    if not isinstance(thesis, bool):
        raise _EntryError("must be true or false", f"{where}.thesis")
    return ReceiverBehaviour(
        id=behaviour_id,
        feature=feature,
        value=value,
        description=str(entry.get("description", "")),
        triggers=triggers,
        respond_at_attempt=attempt,
        channels=channels,
        beats=beats,
        thesis=thesis,
    )


def _beats(raw: list[Any], task: str, triggers: tuple[str, ...], where: str) -> tuple[tuple[dict[str, Any], ...], ...]:
    if not raw:
        raise _EntryError("a behaviour needs at least one beat", where)
    beats = []
    for i, beat in enumerate(raw):
        if not isinstance(beat, list) or not beat:
            raise _EntryError("a beat is a non-empty list of actions", f"{where}[{i}]")
        beats.append(tuple(_action(a, task, triggers, f"{where}[{i}][{j}]") for j, a in enumerate(beat)))
    return tuple(beats)


def _action(action: Any, task: str, triggers: tuple[str, ...], where: str) -> dict[str, Any]:
    if not isinstance(action, dict):
        raise _EntryError('an action is an inline table such as {look_at = "object"}', where)
    ops = ["random_gaze"] if "random_gaze" in action else [k for k in action if k in _OPS]
    if len(ops) != 1:
        raise _EntryError(f"an action has exactly one of {', '.join(_OPS)}", where)
    op = ops[0]
    extra = set(action) - {op} - _EXTRA_KEYS.get(op, set())
    if extra:
        raise _EntryError(f"unknown key {sorted(extra)[0]!r} for {op}", where)
    value = action[op]
    if op in ("look_at", "point"):
        _check_target(value, task, triggers, f"{where}.{op}")
    elif op == "say":
        if not isinstance(value, str) or not value.strip():
            raise _EntryError("say needs a non-empty text", f"{where}.say")
    elif op == "hold":
        _positive(value, f"{where}.hold")
    elif op == "leds":
        if value not in LED_PATTERNS:
            raise _EntryError(f"leds must be one of {', '.join(LED_PATTERNS)}", f"{where}.leds")
    else:
        _check_random_gaze(action, where)
    return dict(action)


def _positive(value: Any, where: str, *, low: float = 0.0, high: float = 60.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise _EntryError(f"must be a number from {low:g} to {high:g}", where)
    return float(value)


def _check_random_gaze(action: dict[str, Any], where: str) -> None:
    count = action["random_gaze"]
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 20:
        raise _EntryError("random_gaze is the number of gaze shifts, 1 to 20", f"{where}.random_gaze")
    for key, (low, high) in (("yaw", (-119.5, 119.5)), ("pitch", (-38.5, 29.5))):
        span = action.get(key, [0, 0])
        if not isinstance(span, list) or len(span) != 2:
            raise _EntryError(f"{key} is [min, max] in degrees", f"{where}.{key}")
        lo, hi = (_positive(v, f"{where}.{key}", low=low, high=high) for v in span)
        if lo > hi:
            raise _EntryError(f"{key}: min is above max", f"{where}.{key}")
    _positive(action.get("hold", 0.3), f"{where}.hold")


def _check_target(target: Any, task: str, triggers: tuple[str, ...], where: str) -> None:
    if isinstance(target, str):
        if target in SPECIAL_TARGETS:
            if SPECIAL_TARGETS[target] != task:
                raise _EntryError(f"{target} only exists in task {SPECIAL_TARGETS[target]}", where)
            if target == "$sound" and set(triggers) != {"object_sound"}:
                raise _EntryError('$sound needs a sound: use it only with triggers = ["object_sound"]', where)
            return
        if target not in PLACES:
            raise _EntryError(f"unknown place {target!r} (places: {', '.join(PLACES)}, $caller, $snack, $sound)", where)
        return
    if not isinstance(target, dict):
        raise _EntryError("a target is a place name or an inline table", where)
    if "towards" in target or "away_from" in target:
        key = "towards" if "towards" in target else "away_from"
        allowed = {key, "fraction", "pitch_offset"} if key == "towards" else {key, "yaw", "pitch"}
        if set(target) - allowed:
            raise _EntryError(f"unknown key {sorted(set(target) - allowed)[0]!r} in a {key} target", where)
        _check_target(target[key], task, triggers, f"{where}.{key}")
        for k in allowed - {key}:
            if k in target:
                _positive(target[k], f"{where}.{k}", low=-120 if k != "fraction" else 0, high=120)
        return
    if set(target) != {"yaw", "pitch"}:
        raise _EntryError("angles are {yaw = degrees, pitch = degrees}", where)
    _positive(target["yaw"], f"{where}.yaw", low=-119.5, high=119.5)
    _positive(target["pitch"], f"{where}.pitch", low=-38.5, high=29.5)


def _check_library(behaviours: tuple[ReceiverBehaviour, ...], path: Path) -> None:
    seen: set[str] = set()
    for i, behaviour in enumerate(behaviours):
        if behaviour.id in seen:
            raise UserError(f"duplicate id {behaviour.id!r}", file=path, where=f"behaviour[{i}].id")
        seen.add(behaviour.id)
    for feature in FEATURES:
        for value in VALUES:
            if not any(b.feature == feature and b.value == value for b in behaviours):
                raise UserError(f"no behaviour for {feature}={value} (every feature needs values 0-3)", file=path)


# --- performing ------------------------------------------------------------------------------------


@dataclass
class ResponseContext:
    """What a response needs to know: who called, where the sound was, which snack, the places."""

    robot: Robot
    sleep: Callable[[float], Awaitable[None]]
    places: dict[str, Angles]  # calibration: yaw (left +), pitch (down +), degrees
    snack: str = "snack_left"
    caller: str | None = None  # "familiar" | "therapist"
    sound_azimuth: float | None = None
    random_gazes: dict[str, list[Angles]] = field(default_factory=dict)
    speech: dict[str, Any] = field(default_factory=dict)

    def resolve(self, target: Any) -> Target:
        """A target as the robot is sent it: a place name, or {"yaw", "pitch"} degrees."""
        if isinstance(target, str):
            if target == "$caller":
                return self.caller or "therapist"
            if target == "$snack":
                return self.snack
            if target == "$sound":
                return _angles_dict(self.sound_azimuth or 0.0, self.places["object"][1])
            return target
        if "towards" in target:
            yaw, pitch = self.angles(self.resolve(target["towards"]))
            f = float(target.get("fraction", 1.0))
            return _angles_dict(yaw * f, pitch * f + float(target.get("pitch_offset", 0.0)))
        if "away_from" in target:
            yaw, _ = self.angles(self.resolve(target["away_from"]))
            side = -1.0 if yaw > 0 else 1.0
            return _angles_dict(side * float(target.get("yaw", 10.0)), float(target.get("pitch", 0.0)))
        return _angles_dict(float(target["yaw"]), float(target["pitch"]))

    def angles(self, target: Target) -> Angles:
        if isinstance(target, dict):
            return float(target["yaw"]), float(target["pitch"])
        return self.places.get(target, (0.0, 0.0))


def _angles_dict(yaw: float, pitch: float) -> dict[str, float]:
    return {"yaw": round(max(-119.5, min(119.5, yaw)), 1), "pitch": round(max(-38.5, min(29.5, pitch)), 1)}


def draw_random_gazes(behaviours: Sequence[ReceiverBehaviour], rng: Any) -> dict[str, list[Angles]]:
    """The angles of every random gaze shift, drawn once (so a repeated action repeats them)."""
    gazes: dict[str, list[Angles]] = {}
    for behaviour in behaviours:
        for action in behaviour.actions():
            if "random_gaze" in action:
                (y0, y1), (p0, p1) = action.get("yaw", [0, 0]), action.get("pitch", [0, 0])
                gazes.setdefault(behaviour.id, []).extend(
                    (round(float(rng.uniform(y0, y1)), 1), round(float(rng.uniform(p0, p1)), 1))
                    for _ in range(int(action["random_gaze"]))
                )
    return gazes


async def perform(behaviour: ReceiverBehaviour, ctx: ResponseContext) -> None:
    """Run a behaviour's beats one after the other, the actions of a beat at the same time."""
    gazes = iter(ctx.random_gazes.get(behaviour.id, []))
    for beat in behaviour.beats:
        await run_together([_act(action, ctx, gazes) for action in beat])


async def perform_blend(behaviours: Sequence[ReceiverBehaviour], ctx: ResponseContext) -> None:
    """Blend: the behaviours selected for one task run at the same time (§5.2.3)."""
    await run_together([perform(b, ctx) for b in behaviours])


async def _act(action: dict[str, Any], ctx: ResponseContext, gazes: Any) -> None:
    robot = ctx.robot
    if "random_gaze" in action:  # first: it has a "hold" key of its own
        for _ in range(int(action["random_gaze"])):
            yaw, pitch = next(gazes, (0.0, 0.0))
            await robot.look_at(_angles_dict(yaw, pitch))
            await ctx.sleep(float(action.get("hold", 0.3)))
    elif "look_at" in action:
        await robot.look_at(ctx.resolve(action["look_at"]))
    elif "point" in action:
        target = ctx.resolve(action["point"])
        yaw, _ = ctx.angles(target)
        await robot.run("point", target=target, arm="left" if yaw > 0 else "right")
    elif "say" in action:
        await robot.say(action["say"], **ctx.speech)
    elif "hold" in action:
        await ctx.sleep(float(action["hold"]))
    else:
        await robot.leds(action["leds"], color=action.get("color", "white"), duration_s=0.3)
