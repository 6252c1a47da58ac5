"""A NAOqi emulator: a standalone libqi session serving NAOqi-named services, for real tests.

`nao-session naoqi-emulator --listen tcp://127.0.0.1:PORT [--record CALLS.jsonl]` registers
ALTextToSpeech, ALAnimatedSpeech, ALMotion, ALRobotPosture, ALLeds, ALAutonomousLife, ALMemory,
ALSpeechRecognition and ALSoundLocalization with the methods and signals `runtime.robots.naoqi`
uses. Calls that take time on a NAO take the same simulated time here (speech length from the
text and its `\\rspd=` tag, motion from its keyframe times, posture changes about 2 s) and
return a future that completes when the "robot" has finished; `stopAll` and
`killTasksUsingResources` end them early, as on the robot.

Every call except `ping` (the backend's heartbeat) is written to the record file as one JSON
line: `{"t": <epoch s>, "mono": <CLOCK_MONOTONIC s>, "service": …, "method": …, "args": […]}`.
The record holds what the robot was told, including spoken text (and so a child's name): it is
a test artefact, not a session log.

Perception is raised through the extra service `NaoEmulator` (`touch(sensor)`, `word(text,
confidence)`, `sound(azimuth_deg, energy)`), which raises the ALMemory events in NAOqi's own
formats — and, like the robot, only hears words while ALSpeechRecognition is subscribed and
unpaused, and only locates sounds while ALSoundLocalization is subscribed.
"""

from __future__ import annotations

import json
import math
import re
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TextIO

from runtime.core.errors import UserError
from runtime.robots.fake import speech_duration

CONTROL_SERVICE = "NaoEmulator"
POSTURE_CHANGE_S = 2.0
POSTURE_SAME_S = 0.3
WAKE_UP_S = 1.0
POSTURES = ("Stand", "StandInit", "StandZero", "Crouch", "Sit", "SitRelax", "LyingBelly", "LyingBack")
LIFE_STATES = ("disabled", "solitary", "interactive", "safeguard")
TOUCH_KEYS = {
    "head_front": "FrontTactilTouched",
    "head_middle": "MiddleTactilTouched",
    "head_rear": "RearTactilTouched",
}
CHAINS = {
    "Head": ("HeadYaw", "HeadPitch"),
    "LArm": tuple("L" + j for j in ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll", "WristYaw", "Hand")),
    "RArm": tuple("R" + j for j in ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll", "WristYaw", "Hand")),
}
CHAINS["Arms"] = CHAINS["LArm"] + CHAINS["RArm"]
CHAINS["Body"] = CHAINS["Head"] + CHAINS["Arms"]
_RSPD = re.compile(r"\\rspd=(\d+(?:\.\d+)?)\\")
_TAG = re.compile(r"\\[a-z]+=?[^\\]*\\")


# --- the call record ------------------------------------------------------------------------------


class CallLog:
    """JSON lines of every call, flushed at once (a killed emulator leaves whole lines)."""

    def __init__(self, stream: TextIO | None) -> None:
        self._stream = stream
        self._lock = threading.Lock()
        self.count = 0

    def record(self, service: str, method: str, args: Iterable[Any]) -> None:
        line = json.dumps(
            {"t": time.time(), "mono": time.monotonic(), "service": service, "method": method, "args": list(args)},
            default=str,
        )
        with self._lock:
            self.count += 1
            if self._stream is not None:
                self._stream.write(line + "\n")
                self._stream.flush()

    def close(self) -> None:
        with self._lock:
            if self._stream is not None:
                self._stream.close()
                self._stream = None


def read_calls(path: Path) -> list[dict[str, Any]]:
    """The records of a call file (a torn last line is skipped)."""
    calls = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            calls.append(json.loads(line))
        except ValueError:
            continue
    return calls


# --- simulated durations ----------------------------------------------------------------------------


class Activities:
    """Calls in progress: each holds resources (joints, "speech", LED groups) until done or interrupted."""

    def __init__(self, time_scale: float = 1.0) -> None:
        self._lock = threading.Lock()
        self._items: dict[int, tuple[Any, frozenset[str], threading.Timer, Any]] = {}
        self._next = 0
        self.time_scale = time_scale  # < 1 makes every call faster (quick real-clock tests)

    def start(
        self, duration: float, resources: Iterable[str], value: Any = None, on_done: Callable[[], None] | None = None
    ) -> Any:
        import qi

        promise = qi.Promise()
        with self._lock:
            self._next += 1
            key = self._next
            timer = threading.Timer(max(0.0, duration) * self.time_scale, self._finish, (key, on_done))
            timer.daemon = True
            self._items[key] = (promise, frozenset(resources), timer, value)
        timer.start()
        return promise.future()

    def _finish(self, key: int, on_done: Callable[[], None] | None) -> None:
        with self._lock:
            item = self._items.pop(key, None)
        if item is not None:
            if on_done is not None:
                on_done()
            item[0].setValue(item[3])

    def interrupt(self, resources: Iterable[str] | None = None) -> int:
        """End the calls holding any of `resources` (all calls when None) now; return how many."""
        wanted = None if resources is None else frozenset(resources)
        with self._lock:
            keys = [k for k, (_, held, _, _) in self._items.items() if wanted is None or held & wanted]
            items = [self._items.pop(k) for k in keys]
        for promise, _, timer, value in items:
            timer.cancel()
            promise.setValue(value)
        return len(items)

    def busy(self) -> list[str]:
        with self._lock:
            return sorted({r for _, held, _, _ in self._items.values() for r in held})


def spoken_duration(text: str) -> float:
    """Seconds to say an ALTextToSpeech text: the `\\rspd=` tag sets the speed, other tags are silent."""
    speeds = _RSPD.findall(text)
    speed = float(speeds[-1]) if speeds else 100.0
    return speech_duration(_TAG.sub("", text), speed)


def _joints(names: Any) -> tuple[str, ...]:
    items = [names] if isinstance(names, str) else list(names)
    out: list[str] = []
    for name in items:
        out.extend(CHAINS.get(str(name), (str(name),)))
    return tuple(out)


def _max_time(times: Any) -> float:
    if isinstance(times, (int, float)):
        return float(times)
    values = [_max_time(t) for t in times] if times else [0.0]
    return max(values)


# --- NAOqi 2.8's signatures --------------------------------------------------------------------------
# Every emulated NAOqi method with the overloads NAOqi 2.8 accepts, in libqi's signature letters:
# s str, f float (an int converts, as libqi does), i int, b bool, [s] list of str, m dynamic
# (NAOqi's AL::ALValue parameters: names as a str or a list, angles as a float, a list or a list of
# lists). From the NAOqi 2.8 API reference (doc.aldebaran.com/2-8/naoqi/…: ALTextToSpeech,
# ALAnimatedSpeech, ALMotion, ALRobotPosture, ALLeds, ALAutonomousLife, ALMemory,
# ALSpeechRecognition, ALSoundLocalization) and the proxies generated from NAOqi's metaobjects
# (docs/naoqi.md has the table with the arguments' names). A call that matches none fails with
# libqi's "Arguments types did not match" RuntimeError, as on the robot. `ping` is every module's.
NAOQI_SIGNATURES: dict[str, dict[str, tuple[str, ...]]] = {
    "ALTextToSpeech": {
        "say": ("s", "ss"),
        "stopAll": ("",),
        "setLanguage": ("s",),
        "getLanguage": ("",),
        "getAvailableLanguages": ("",),
        "setVolume": ("f",),
        "setParameter": ("sf",),
    },
    "ALAnimatedSpeech": {"say": ("s", "sm"), "setBodyLanguageModeFromStr": ("s",)},
    "ALMotion": {
        "wakeUp": ("",),
        "rest": ("",),
        "robotIsWakeUp": ("",),
        "setStiffnesses": ("mm",),
        "angleInterpolation": ("mmmb",),
        "angleInterpolationWithSpeed": ("mmf",),
        "setAngles": ("mmf",),
        "getAngles": ("mb",),
        "killTasksUsingResources": ("[s]",),
        "killAll": ("",),
        "stopMove": ("",),
        "setBreathEnabled": ("sb",),
        "getBreathEnabled": ("s",),
        "setBreathConfig": ("m",),
        "getBreathConfig": ("",),
    },
    "ALRobotPosture": {"goToPosture": ("sf",), "getPosture": ("",), "getPostureList": ("",), "stopMove": ("",)},
    "ALLeds": {
        "fadeRGB": ("sif", "ssf", "sffff"),
        "fadeListRGB": ("smm",),
        "fade": ("sff",),
        "reset": ("s",),
        "on": ("s",),
        "off": ("s",),
        "listGroups": ("",),
    },
    "ALAutonomousLife": {
        "setState": ("s",),
        "getState": ("",),
        "setAutonomousAbilityEnabled": ("sb",),
        "stopAll": ("",),
    },
    "ALMemory": {
        "subscriber": ("s",),
        "raiseEvent": ("sm",),
        "insertData": ("sm",),
        "getData": ("s",),
        "declareEvent": ("s",),
    },
    "ALSpeechRecognition": {
        "pause": ("b",),
        "setLanguage": ("s",),
        "setVocabulary": ("[s]b",),
        "setAudioExpression": ("b",),
        "setVisualExpression": ("b",),
        "setParameter": ("sf",),
        "subscribe": ("s",),
        "unsubscribe": ("s",),
    },
    "ALSoundLocalization": {"setParameter": ("sf",), "subscribe": ("s",), "unsubscribe": ("s",)},
}
_SIGNATURE_PART = re.compile(r"\[s\]|[sfibm]")


def _fits(letter: str, value: Any) -> bool:
    if letter == "m":
        return True
    if letter == "[s]":
        return isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)
    if letter == "s":
        return isinstance(value, str)
    if letter == "b":
        return isinstance(value, bool | int)
    if letter == "i":
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, int | float) and not isinstance(value, bool)  # "f"


def signature_matches(signature: str, args: tuple[Any, ...] | list[Any]) -> bool:
    letters = _SIGNATURE_PART.findall(signature)
    return len(letters) == len(args) and all(_fits(letter, arg) for letter, arg in zip(letters, args, strict=True))


def check_naoqi_call(service: str, method: str, args: tuple[Any, ...]) -> None:
    """Raise as NAOqi would when no overload of `service.method` takes `args`."""
    overloads = NAOQI_SIGNATURES[service][method]
    if any(signature_matches(signature, args) for signature in overloads):
        return
    candidates = "".join(f"\n  {method}::({signature})" for signature in overloads)
    given = ", ".join(type(arg).__name__ for arg in args)
    raise RuntimeError(f"Arguments types did not match for {method}({given}):\n  Candidate(s):{candidates}")


def _checked(service: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """`fn` with its arguments checked against NAOqi's signatures first (variadic for libqi, like
    `recorded`, so that a wrong count reaches the check instead of Python's TypeError)."""

    def wrapper(self: _Service, *args: Any) -> Any:
        check_naoqi_call(service, fn.__name__, args)
        return fn(self, *args)

    wrapper.__name__ = fn.__name__
    wrapper.__doc__ = fn.__doc__
    return wrapper


# --- the robot's state and the services ------------------------------------------------------------


class EmulatedNao:
    """The emulated robot: state shared by its services, the call record and the activities."""

    def __init__(self, log: CallLog, time_scale: float = 1.0) -> None:
        self.log = log
        self.activities = Activities(time_scale)
        self.lock = threading.Lock()
        self.posture = "Crouch"
        self.awake = False
        self.life = "solitary"
        self.language = "English"
        self.breathing: dict[str, bool] = {}
        self.breath_config: Any = [["Bpm", 12.0], ["Amplitude", 0.5]]
        self.angles: dict[str, float] = {}
        self.leds: dict[str, Any] = {}
        self.stiffness_removed = 0
        self.asr_subscribers: set[str] = set()
        self.asr_paused = False
        self.vocabulary: list[str] = []
        self.sound_subscribers: set[str] = set()
        self.memory = MemoryStore()
        self.services: dict[str, Any] = {
            "ALTextToSpeech": ALTextToSpeech(self),
            "ALAnimatedSpeech": ALAnimatedSpeech(self),
            "ALMotion": ALMotion(self),
            "ALRobotPosture": ALRobotPosture(self),
            "ALLeds": ALLeds(self),
            "ALAutonomousLife": ALAutonomousLife(self),
            "ALMemory": ALMemory(self),
            "ALSpeechRecognition": ALSpeechRecognition(self),
            "ALSoundLocalization": ALSoundLocalization(self),
            CONTROL_SERVICE: NaoEmulator(self),
        }

    def state(self) -> dict[str, Any]:
        with self.lock:
            return {
                "posture": self.posture,
                "awake": self.awake,
                "life": self.life,
                "language": self.language,
                "breathing": dict(self.breathing),
                "busy": self.activities.busy(),
                "stiffness_removed": self.stiffness_removed,
                "asr_subscribers": sorted(self.asr_subscribers),
                "asr_paused": self.asr_paused,
                "vocabulary": list(self.vocabulary),
                "sound_subscribers": sorted(self.sound_subscribers),
                "calls": self.log.count,
                "memory_subscribers": self.memory.subscribed_keys(),
            }


def recorded(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Record a service method's call before running it. (No functools.wraps: libqi would bind the
    wrapped signature with a fixed arity, and NAOqi methods have optional arguments.)"""

    def wrapper(self: _Service, *args: Any) -> Any:
        self.nao.log.record(self.service_name, fn.__name__, args)
        return fn(self, *args)

    wrapper.__name__ = fn.__name__
    wrapper.__doc__ = fn.__doc__
    return wrapper


class _Service:
    service_name = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for method in NAOQI_SIGNATURES.get(cls.service_name, {}):
            setattr(cls, method, _checked(cls.service_name, cls.__dict__[method]))

    def __init__(self, nao: EmulatedNao) -> None:
        self.nao = nao

    def ping(self) -> bool:
        """Every NAOqi module answers ping() (the backend's heartbeat; not recorded)."""
        return True


class ALTextToSpeech(_Service):
    service_name = "ALTextToSpeech"

    @recorded
    def say(self, text: str, *language: str) -> Any:
        return self.nao.activities.start(spoken_duration(str(text)), {"speech"})

    @recorded
    def stopAll(self) -> None:
        self.nao.activities.interrupt({"speech"})

    @recorded
    def setLanguage(self, language: str) -> None:
        self.nao.language = str(language)

    def getLanguage(self) -> str:
        return self.nao.language

    def getAvailableLanguages(self) -> list[str]:
        return ["English", "French", "Dutch", "Portuguese"]

    @recorded
    def setVolume(self, volume: float) -> None:
        return None

    @recorded
    def setParameter(self, name: str, value: float) -> None:
        return None


class ALAnimatedSpeech(_Service):
    service_name = "ALAnimatedSpeech"

    @recorded
    def say(self, text: str, *configuration: Any) -> Any:
        return self.nao.activities.start(spoken_duration(re.sub(r"\^\w+\([^)]*\)", "", str(text))), {"speech"})

    @recorded
    def setBodyLanguageModeFromStr(self, mode: str) -> None:
        return None


class ALMotion(_Service):
    service_name = "ALMotion"

    @recorded
    def wakeUp(self) -> Any:
        was_awake = self.nao.awake
        self.nao.awake = True
        return self.nao.activities.start(0.0 if was_awake else WAKE_UP_S, CHAINS["Body"])

    @recorded
    def rest(self) -> Any:
        self.nao.awake = False
        self.nao.stiffness_removed += 1
        return self.nao.activities.start(WAKE_UP_S, CHAINS["Body"])

    def robotIsWakeUp(self) -> bool:
        return self.nao.awake

    @recorded
    def setStiffnesses(self, names: Any, stiffness: Any) -> None:
        values = stiffness if isinstance(stiffness, list) else [stiffness]
        if any(float(v) < 0.5 for v in values):
            self.nao.stiffness_removed += 1

    @recorded
    def angleInterpolation(self, names: Any, angles: Any, times: Any, is_absolute: bool) -> Any:
        joints = _joints(names)
        finals = [a[-1] if isinstance(a, list) else a for a in (angles if isinstance(angles, list) else [angles])]

        def settle() -> None:
            with self.nao.lock:
                # a client may send fewer or more angles than joints: the emulator sets those it can
                self.nao.angles.update({j: float(v) for j, v in zip(joints, finals, strict=False)})

        return self.nao.activities.start(_max_time(times), joints, on_done=settle)

    @recorded
    def angleInterpolationWithSpeed(self, names: Any, targets: Any, speed: float) -> Any:
        return self.nao.activities.start(0.5 / max(0.05, float(speed)), _joints(names))

    @recorded
    def setAngles(self, names: Any, angles: Any, speed: float) -> None:
        return None

    def getAngles(self, names: Any, use_sensors: bool) -> list[float]:
        with self.nao.lock:
            return [self.nao.angles.get(j, 0.0) for j in _joints(names)]

    @recorded
    def killTasksUsingResources(self, names: Any) -> None:
        self.nao.activities.interrupt(_joints(names))

    @recorded
    def killAll(self) -> None:
        self.nao.activities.interrupt(CHAINS["Body"])

    @recorded
    def stopMove(self) -> None:
        return None

    @recorded
    def setBreathEnabled(self, chain: str, enabled: bool) -> None:
        with self.nao.lock:
            self.nao.breathing[str(chain)] = bool(enabled)

    def getBreathEnabled(self, chain: str) -> bool:
        return self.nao.breathing.get(str(chain), False)

    @recorded
    def setBreathConfig(self, config: Any) -> None:
        self.nao.breath_config = config

    def getBreathConfig(self) -> Any:
        return self.nao.breath_config


class ALRobotPosture(_Service):
    service_name = "ALRobotPosture"

    @recorded
    def goToPosture(self, name: str, speed: float) -> Any:
        if name not in POSTURES:
            return self.nao.activities.start(0.0, (), value=False)
        duration = POSTURE_SAME_S if name == self.nao.posture else POSTURE_CHANGE_S

        def reached() -> None:
            self.nao.posture = name

        self.nao.awake = True
        return self.nao.activities.start(duration, {"posture"}, value=True, on_done=reached)

    def getPosture(self) -> str:
        return self.nao.posture

    def getPostureList(self) -> list[str]:
        return list(POSTURES)

    @recorded
    def stopMove(self) -> None:
        self.nao.activities.interrupt({"posture"})


class ALLeds(_Service):
    service_name = "ALLeds"

    @recorded
    def fadeRGB(self, name: str, *colour_and_duration: Any) -> Any:
        duration = float(colour_and_duration[-1]) if len(colour_and_duration) in (2, 4) else 0.0
        self.nao.leds[str(name)] = list(colour_and_duration[:-1])
        return self.nao.activities.start(duration, {f"leds:{name}"})

    @recorded
    def fadeListRGB(self, name: str, rgb_list: Any, time_list: Any) -> Any:
        self.nao.leds[str(name)] = [rgb_list[-1]] if rgb_list else []
        return self.nao.activities.start(_max_time(time_list), {f"leds:{name}"})

    @recorded
    def fade(self, name: str, intensity: float, duration: float) -> Any:
        return self.nao.activities.start(float(duration), {f"leds:{name}"})

    @recorded
    def reset(self, name: str) -> None:
        self.nao.activities.interrupt({r for r in self.nao.activities.busy() if r.startswith("leds:")})
        self.nao.leds.clear()

    @recorded
    def on(self, name: str) -> None:
        self.nao.leds[str(name)] = ["on"]

    @recorded
    def off(self, name: str) -> None:
        self.nao.leds[str(name)] = ["off"]

    def listGroups(self) -> list[str]:
        return ["AllLeds", "FaceLeds", "ChestLeds", "EarLeds", "FeetLeds", "BrainLeds"]


class ALAutonomousLife(_Service):
    service_name = "ALAutonomousLife"

    @recorded
    def setState(self, state: str) -> None:
        if state not in LIFE_STATES:
            raise ValueError(f"unknown autonomous life state {state!r}")
        self.nao.life = str(state)

    def getState(self) -> str:
        return self.nao.life

    @recorded
    def setAutonomousAbilityEnabled(self, ability: str, enabled: bool) -> None:
        return None

    @recorded
    def stopAll(self) -> None:
        return None


class _Subscriber:
    """What ALMemory.subscriber(key) returns: an object with a `signal` clients connect to."""

    def __init__(self) -> None:
        import qi

        self.signal = qi.Signal("(m)")


class MemoryStore:
    """ALMemory's keys and subscribers (kept apart from the service: libqi exports every method)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: dict[str, _Subscriber] = {}
        self._data: dict[str, Any] = {}

    def subscriber(self, key: str) -> _Subscriber:
        with self._lock:
            return self._subscribers.setdefault(key, _Subscriber())

    def insert(self, key: str, value: Any) -> None:
        with self._lock:
            self._data[key] = value

    def get(self, key: str) -> Any:
        with self._lock:
            return self._data[key]

    def emit(self, key: str, value: Any) -> None:
        """Store and signal an event, as NAOqi's ALMemory.raiseEvent does."""
        with self._lock:
            self._data[key] = value
            subscriber = self._subscribers.get(key)
        if subscriber is not None:
            subscriber.signal(value)

    def subscribed_keys(self) -> list[str]:
        with self._lock:
            return sorted(self._subscribers)


class ALMemory(_Service):
    service_name = "ALMemory"

    @recorded
    def subscriber(self, key: str) -> Any:
        return self.nao.memory.subscriber(str(key))

    @recorded
    def raiseEvent(self, key: str, value: Any) -> None:
        self.nao.memory.emit(str(key), value)

    @recorded
    def insertData(self, key: str, value: Any) -> None:
        self.nao.memory.insert(str(key), value)

    def getData(self, key: str) -> Any:
        return self.nao.memory.get(str(key))

    @recorded
    def declareEvent(self, key: str) -> None:
        return None


class ALSpeechRecognition(_Service):
    service_name = "ALSpeechRecognition"

    @recorded
    def pause(self, paused: bool) -> None:
        self.nao.asr_paused = bool(paused)

    @recorded
    def setLanguage(self, language: str) -> None:
        return None

    @recorded
    def setVocabulary(self, words: Any, word_spotting: bool) -> None:
        """Stricter than documented NAOqi on purpose: an empty list, a non-text entry or a repeated
        entry is refused, so a backend that sends one fails its tests."""
        if self.nao.asr_subscribers and not self.nao.asr_paused:
            raise RuntimeError("ALSpeechRecognition: the engine is running: pause it before changing the vocabulary")
        if (
            not isinstance(words, (list, tuple))
            or not words
            or not all(isinstance(w, str) and w.strip() for w in words)
        ):
            raise RuntimeError(f"ALSpeechRecognition: setVocabulary needs a non-empty list of words, got {words!r}")
        vocabulary = [w.lower() for w in words]
        if len(set(vocabulary)) != len(vocabulary):
            raise RuntimeError(f"ALSpeechRecognition: repeated entries in the vocabulary {words!r}")
        self.nao.vocabulary = vocabulary

    @recorded
    def setAudioExpression(self, enabled: bool) -> None:
        return None

    @recorded
    def setVisualExpression(self, enabled: bool) -> None:
        return None

    @recorded
    def setParameter(self, name: str, value: float) -> None:
        return None

    @recorded
    def subscribe(self, name: str) -> None:
        self.nao.asr_subscribers.add(str(name))

    @recorded
    def unsubscribe(self, name: str) -> None:
        if str(name) not in self.nao.asr_subscribers:
            raise RuntimeError(f"ALSpeechRecognition: {name} is not subscribed")
        self.nao.asr_subscribers.discard(str(name))


class ALSoundLocalization(_Service):
    service_name = "ALSoundLocalization"

    @recorded
    def setParameter(self, name: str, value: float) -> None:
        return None

    @recorded
    def subscribe(self, name: str) -> None:
        self.nao.sound_subscribers.add(str(name))

    @recorded
    def unsubscribe(self, name: str) -> None:
        if str(name) not in self.nao.sound_subscribers:
            raise RuntimeError(f"ALSoundLocalization: {name} is not subscribed")
        self.nao.sound_subscribers.discard(str(name))


class NaoEmulator(_Service):
    """Control service (not part of NAOqi): raise the world's perception events, read the state."""

    service_name = CONTROL_SERVICE

    @recorded
    def touch(self, *sensor: str) -> bool:
        key = TOUCH_KEYS.get(sensor[0] if sensor else "head_front")
        if key is None:
            raise ValueError(f"unknown sensor {sensor!r}; known: {', '.join(TOUCH_KEYS)}")
        self.nao.memory.emit(key, 1.0)
        release = threading.Timer(0.1, self.nao.memory.emit, (key, 0.0))
        release.daemon = True
        release.start()
        return True

    @recorded
    def word(self, text: str, *confidence: float) -> bool:
        """Someone says `text`; heard only while the engine listens and the word is in its vocabulary."""
        nao = self.nao
        if not nao.asr_subscribers or nao.asr_paused or str(text).lower() not in nao.vocabulary:
            return False
        nao.memory.emit("WordRecognized", [f"<...> {text} <...>", float(confidence[0]) if confidence else 0.9])
        return True

    @recorded
    def sound(self, azimuth_deg: float, *energy: float) -> bool:
        if not self.nao.sound_subscribers:
            return False
        now = time.time()
        seconds, micro = int(now), int((now % 1) * 1e6)
        located = [math.radians(float(azimuth_deg)), 0.0, 0.8, float(energy[0]) if energy else 0.5]
        self.nao.memory.emit("ALSoundLocalization/SoundLocated", [[seconds, micro], located, [0.0] * 6, [0.0] * 6])
        return True

    def state(self) -> dict[str, Any]:
        return self.nao.state()


# --- serving ------------------------------------------------------------------------------------------


def _check_listen(url: str) -> None:
    match = re.fullmatch(r"tcp://(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d{1,5})", url)
    if match is None or not 0 <= int(match.group(2)) <= 65535:
        raise UserError(f"expected tcp://HOST:PORT (port 0 picks a free one), got {url!r}", where="--listen")


def _listen_problem(url: str, qi_message: str) -> str:
    """Why libqi could not listen, as a sentence: libqi says only "an error occurred when listening
    to one of the requested endpoints:", so the address is tried with a plain socket for the reason."""
    import errno
    import socket

    host, _, port = url.removeprefix("tcp://").rpartition(":")
    host = host.strip("[]")
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
            probe.bind((host, int(port)))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            return (
                f"port {port} is already in use (another program listens there); pick another port, or 0 for a free one"
            )
        if exc.errno == errno.EADDRNOTAVAIL or isinstance(exc, socket.gaierror):
            return f"{host} is not an address of this computer; use 127.0.0.1, 0.0.0.0 or one of its addresses"
        if exc.errno == errno.EACCES:
            return f"not allowed to listen on port {port} (ports below 1024 need privileges); pick a port above 1023"
        return f"{exc.strerror or exc}."
    first = qi_message.strip().splitlines()[0].rstrip(":") if qi_message.strip() else "libqi refused the address"
    return f"{first} (libqi gave no reason)"


def _open_record(path: Path | None) -> TextIO | None:
    if path is None:
        return None
    try:
        return open(path, "w", encoding="utf-8")
    except OSError as exc:
        raise UserError(f"cannot write the call record: {exc.strerror}", file=path, where="--record") from None


def serve(
    listen: str,
    record: Path | None,
    *,
    time_scale: float = 1.0,
    ready: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Serve the emulated NAO on `listen` until `stop` is set (or SIGINT/SIGTERM)."""
    _check_listen(listen)
    import qi
    import qi.logging

    qi.logging.setLevel(qi.logging.ERROR)
    log = CallLog(_open_record(record))
    nao = EmulatedNao(log, time_scale)
    session = qi.Session()
    try:
        session.listenStandalone(listen)
    except RuntimeError as exc:
        log.close()
        raise UserError(f"cannot listen on {listen}: {_listen_problem(listen, str(exc))}", where="--listen") from None
    for name, service in nao.services.items():
        session.registerService(name, service)
    endpoint = next((e for e in session.endpoints() if e.startswith("tcp://")), listen)
    (ready or (lambda url: print(f"naoqi-emulator: listening on {url}", flush=True)))(endpoint)
    stop = stop or threading.Event()
    try:
        while not stop.wait(0.2):
            pass
    finally:
        nao.activities.interrupt()
        session.close()
        log.close()
    return 0
