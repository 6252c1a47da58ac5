"""The NAOqi backend of the robot port: drives a physical NAO (or the emulator) through libqi.

`NaoqiRobot.from_url("naoqi://HOST[:PORT]", calibration=..., vocabulary=...)` builds it; `connect()` opens a
`qi.Session`, fetches the services, disables autonomous life, wakes the motors and subscribes
to perception. Each primitive of `runtime.robots.port` maps onto NAOqi calls (docs/naoqi.md):

  say        ALTextToSpeech.say (speed as an inline `\\rspd=` tag)
  look_at    ALMotion.angleInterpolation on HeadYaw/HeadPitch (angles from the calibration)
  point      ALMotion.angleInterpolation on one arm: raise towards the place, hold, lower
  wave       ALMotion.angleInterpolation on one arm (keyframes)
  gesture    ALMotion.angleInterpolation on one arm (storyteller keyframes)
  leds       ALLeds.fadeListRGB / fadeRGB on FaceLeds and ChestLeds
  breathing  ALMotion.setBreathEnabled("Legs", ...) (weight shift, 30 per minute)
  posture    ALRobotPosture.goToPosture
  stop       ALTextToSpeech.stopAll + ALMotion.killTasksUsingResources(head, arms) + ...
             (returns "unconfirmed" with the reason unless the robot answered every stop call)

Speech recognition listens for the scenario's phrases (`Program.vocabulary()`: a receiver
scenario's `[phrases]`, else table 5.1's defaults), checked when the backend is built.

Every call uses `_async=True`; the qi future is bridged into asyncio with
`call_soon_threadsafe` and guarded by a timeout, so a primitive completes when the robot has
finished. A heartbeat (`ALMemory.ping`) detects a robot that froze without closing the
connection; on link loss the backend emits `link_lost`, fails running commands with
`RobotLinkError`, and reconnects with back-off on a *new* session (old proxies stay dead),
fetching the services and connecting the signals again before it emits `link_restored`.
Stiffness is never removed: the backend never calls `rest()` or `setStiffnesses`.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import re
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

from runtime.robots.fake import speech_duration
from runtime.robots.places import Calibration
from runtime.robots.port import RobotLinkError
from runtime.robots.spec import NAOQI_PORT, parse_naoqi_url
from runtime.robots.vocabulary import FALLBACK_VOCABULARY, check_vocabulary

DEFAULT_PORT = NAOQI_PORT
CONNECT_TIMEOUT_S = 5.0
SETUP_TIMEOUT_S = 5.0
HEARTBEAT_S = 0.5
HEARTBEAT_TIMEOUT_S = 1.5
HEARTBEAT_MISSES = 2  # consecutive unanswered heartbeats that mean "frozen" (one Wi-Fi hiccup is not)
BACKOFF_S = (0.2, 0.4, 0.8, 1.6, 3.0)
CALL_MARGIN_S = 3.0  # a primitive may take this much longer than planned before it counts as lost
SAFE_STOP_CALL_S = 1.0
TASK_STOP_S = 2.0  # close() waits this long for the heartbeat and a reconnection to stop
SUBSCRIBER = "nao_session"

REQUIRED_SERVICES = ("ALTextToSpeech", "ALMotion", "ALRobotPosture", "ALLeds", "ALMemory", "ALAutonomousLife")
PERCEPTION_SERVICES = ("ALSpeechRecognition", "ALSoundLocalization")

HEAD = ("HeadYaw", "HeadPitch")
ARM_JOINTS = ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll", "WristYaw", "Hand")
# Joints whose sign flips between the left and the right arm (NAO is mirror-symmetric).
_MIRRORED = (False, True, True, True, True, False)
HEAD_YAW_DEG = (-119.5, 119.5)
HEAD_PITCH_DEG = (-38.5, 29.5)
LSHOULDER_ROLL_DEG = (-18.0, 76.0)  # the right arm's range is the mirror image

POSTURES = ("Stand", "StandInit", "StandZero", "Crouch", "Sit", "SitRelax", "LyingBelly", "LyingBack")
POSTURE_SPEED = 0.6
POSTURE_TIMEOUT_S = 15.0
BREATH_CHAIN = "Legs"
BREATH_CONFIG = [["Bpm", 30.0], ["Amplitude", 0.3]]
LED_GROUPS = ("FaceLeds", "ChestLeds")
BLINK_PERIOD_S = 0.5
COLOURS = {
    "white": 0xFFFFFF,
    "red": 0xFF0000,
    "green": 0x00FF00,
    "blue": 0x0000FF,
    "yellow": 0xFFFF00,
    "cyan": 0x00FFFF,
    "magenta": 0xFF00FF,
    "orange": 0xFF8000,
    "black": 0x000000,
}

TOUCH_KEYS = {
    "FrontTactilTouched": "head_front",
    "MiddleTactilTouched": "head_middle",
    "RearTactilTouched": "head_rear",
}
WORD_KEY = "WordRecognized"
SOUND_KEY = "ALSoundLocalization/SoundLocated"
SOUND_FOR_WORD_S = 2.0  # a word takes the azimuth of a sound located this recently

# --- arm motions as keyframes ----------------------------------------------------------------------
# A pose is the six arm joints in radians, in the *left* arm's convention; `_mirror` gives the
# right arm's. Values follow NAO's StandInit arm and the H25 joint ranges (docs/naoqi.md).
Pose = tuple[float, float, float, float, float, float]
REST: Pose = (1.40, 0.20, -1.20, -0.50, 0.0, 0.25)
RAISE_S, LOWER_S, POINT_HOLD_S = 0.6, 0.6, 0.4


def _pose(pitch: float, roll: float, elbow_yaw: float, elbow_roll: float, wrist: float, hand: float) -> Pose:
    return (pitch, roll, elbow_yaw, elbow_roll, wrist, hand)


WAVE: list[tuple[float, Pose]] = [
    (0.5, _pose(-1.0, 0.30, -1.30, -1.20, 0.0, 1.0)),
    (0.8, _pose(-1.0, 0.30, -1.30, -0.40, 0.0, 1.0)),
    (1.1, _pose(-1.0, 0.30, -1.30, -1.20, 0.0, 1.0)),
    (1.4, _pose(-1.0, 0.30, -1.30, -0.40, 0.0, 1.0)),
    (1.7, _pose(-1.0, 0.30, -1.30, -1.20, 0.0, 1.0)),
    (2.2, REST),
]
GESTURES: dict[str, list[tuple[float, Pose]]] = {
    "explain": [
        (0.5, _pose(0.60, 0.15, -1.60, -1.10, -0.8, 0.8)),
        (1.0, _pose(0.50, 0.25, -1.40, -0.90, -1.2, 0.9)),
        (1.5, REST),
    ],
    "open_hand": [
        (0.5, _pose(0.40, 0.45, -1.80, -0.60, -1.4, 1.0)),
        (1.0, _pose(0.40, 0.55, -1.80, -0.50, -1.4, 1.0)),
        (1.5, REST),
    ],
    "present": [
        (0.6, _pose(0.30, 0.70, -1.50, -0.35, -1.0, 1.0)),
        (1.0, _pose(0.35, 0.75, -1.50, -0.30, -1.0, 1.0)),
        (1.5, REST),
    ],
    "enumerate": [
        (0.4, _pose(0.70, 0.10, -1.40, -1.30, 0.0, 0.6)),
        (0.8, _pose(0.80, 0.10, -1.40, -1.00, 0.0, 0.6)),
        (1.1, _pose(0.70, 0.10, -1.40, -1.30, 0.0, 0.6)),
        (1.5, REST),
    ],
}


def _mirror(pose: Pose) -> Pose:
    return _pose(*(-v if flip else v for v, flip in zip(pose, _MIRRORED, strict=True)))


def arm_call(
    side: str, keyframes: Sequence[tuple[float, Pose]]
) -> tuple[list[str], list[list[float]], list[list[float]]]:
    """angleInterpolation arguments (names, angleLists, timeLists) for one arm's keyframes."""
    prefix = "L" if side == "left" else "R"
    poses = [pose if prefix == "L" else _mirror(pose) for _, pose in keyframes]
    times = [round(t, 3) for t, _ in keyframes]
    names = [prefix + joint for joint in ARM_JOINTS]
    angles = [[round(pose[j], 4) for pose in poses] for j in range(len(ARM_JOINTS))]
    return names, angles, [list(times) for _ in names]


def _clamp(value: float, bounds: tuple[float, float]) -> float:
    return max(bounds[0], min(bounds[1], value))


def point_keyframes(yaw_deg: float, pitch_deg: float, side: str, hold_s: float) -> list[tuple[float, Pose]]:
    """Raise one straight arm towards (yaw, pitch) in the robot frame, hold it, lower it."""
    roll_deg = yaw_deg if side == "left" else -yaw_deg
    roll = math.radians(_clamp(roll_deg, LSHOULDER_ROLL_DEG))
    pitch = math.radians(_clamp(pitch_deg, (-60.0, 60.0)))
    aim = _pose(pitch, roll, -1.40, -0.035, 0.0, 0.0)
    hold = max(0.0, hold_s)
    return [(RAISE_S, aim), (RAISE_S + hold, aim), (RAISE_S + hold + LOWER_S, REST)]


def head_angles(yaw_deg: float, pitch_deg: float) -> tuple[float, float]:
    """HeadYaw and HeadPitch in radians, clamped to NAO's range (pitch positive down, as HeadPitch)."""
    return (
        round(math.radians(_clamp(yaw_deg, HEAD_YAW_DEG)), 4),
        round(math.radians(_clamp(pitch_deg, HEAD_PITCH_DEG)), 4),
    )


def gaze_duration(distance_deg: float) -> float:
    """Seconds for a head turn of `distance_deg` (about 120 °/s, at least 0.2 s)."""
    return round(min(1.2, max(0.2, 0.15 + distance_deg / 120.0)), 3)


def blink_lists(colour: int, duration_s: float) -> tuple[list[int], list[float]]:
    """fadeListRGB lists: off/on fades every half period, ending on `colour`."""
    cycles = max(1, round(duration_s / BLINK_PERIOD_S))
    rgb = [0x000000, colour] * cycles
    times = [round(BLINK_PERIOD_S / 2 * (i + 1), 3) for i in range(len(rgb))]
    return rgb, times


def speech_text(text: str, speed: float) -> str:
    """The text for ALTextToSpeech: backslashes removed (no tag injection), speed as a `\\rspd=` tag."""
    clean = text.replace("\\", " ")
    percent = round(_clamp(speed, (50.0, 200.0)))
    return clean if percent == 100 else f"\\rspd={percent}\\{clean}"


# --- perception values ----------------------------------------------------------------------------


def touch_event(key: str, value: Any) -> dict[str, Any] | None:
    """A head-touch ALMemory value (1.0 press, 0.0 release) → a touch event on the press."""
    try:
        pressed = float(value) > 0.5
    except (TypeError, ValueError):
        return None
    return {"kind": "touch", "sensor": TOUCH_KEYS[key]} if pressed else None


def word_event(value: Any) -> dict[str, Any] | None:
    """WordRecognized `[word, confidence, ...]` (word spotting wraps it in `<...>`) → a word event."""
    if not isinstance(value, (list, tuple)) or len(value) < 2:
        return None
    text = re.sub(r"<\.\.\.>", " ", str(value[0])).strip()
    text = " ".join(text.split())
    try:
        confidence = float(value[1])
    except (TypeError, ValueError):
        return None
    if not text or not math.isfinite(confidence):
        return None
    return {"kind": "word", "text": text, "confidence": _clamp(confidence, (0.0, 1.0))}


def sound_event(value: Any) -> dict[str, Any] | None:
    """SoundLocated `[[s, us], [azimuth, elevation, confidence, energy], ...]` → a sound event."""
    try:
        located = value[1]
        azimuth = math.degrees(float(located[0]))
        energy = float(located[3]) if len(located) > 3 else float(located[2])
    except (TypeError, ValueError, IndexError):
        return None
    if not (math.isfinite(azimuth) and math.isfinite(energy)):
        return None
    azimuth = (azimuth + 180.0) % 360.0 - 180.0
    return {"kind": "sound", "azimuth_deg": round(azimuth, 2), "energy": max(0.0, energy)}


# --- the link: one qi session and its proxies ---------------------------------------------------


@dataclass
class _Link:
    session: Any
    services: dict[str, Any] = field(default_factory=dict)
    signals: list[tuple[Any, Any, Any]] = field(default_factory=list)  # (signal, link id, owner kept alive)
    alive: bool = True

    def disconnect_signals(self) -> None:
        """Drop our callbacks first, so that libqi never calls into a finalizing interpreter."""
        for signal, link_id, _owner in self.signals:
            with contextlib.suppress(Exception):
                signal.disconnect(link_id, _async=True)
        self.signals.clear()


class _QiError(Exception):
    """A qi future that failed; the text is libqi's (first line kept)."""


def _close_in_background(session: Any) -> threading.Thread:
    """Close a qi session without blocking the loop (a frozen peer can make close() hang)."""

    def close() -> None:
        with contextlib.suppress(Exception):
            session.close()

    thread = threading.Thread(target=close, name="qi-close", daemon=True)
    thread.start()
    return thread


async def _join(threads: Sequence[threading.Thread], timeout: float) -> None:
    """Wait (without blocking the loop) for closing threads: libqi aborts the process if the
    interpreter exits while a session is still closing."""
    deadline = time.monotonic() + timeout
    # Polled: a thread's end is not awaitable (and joining it would block the loop).
    while any(t.is_alive() for t in threads) and time.monotonic() < deadline:  # noqa: ASYNC110
        await asyncio.sleep(0.01)


async def _close_and_wait(link: _Link, timeout: float) -> None:
    link.alive = False
    link.disconnect_signals()
    await _join([_close_in_background(link.session)], timeout)


class NaoqiRobot:
    """The robot port on NAOqi (a physical NAO, or `nao-session naoqi-emulator`)."""

    name = "naoqi"
    perception_input = None  # NAO perceives for itself: nothing is injected into its world

    def __init__(
        self,
        host: str,
        port: int = DEFAULT_PORT,
        *,
        calibration: Calibration | None = None,
        language: str = "English",
        connect_timeout_s: float = CONNECT_TIMEOUT_S,
        heartbeat_s: float = HEARTBEAT_S,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
        heartbeat_misses: int = HEARTBEAT_MISSES,
        backoff_s: Sequence[float] = BACKOFF_S,
        vocabulary: Sequence[str] = FALLBACK_VOCABULARY,
        perception: bool = True,
    ) -> None:
        self.host, self.port = host, port
        self.url = f"tcp://[{host}]:{port}" if ":" in host else f"tcp://{host}:{port}"
        self.address = f"naoqi://{host}:{port}"
        self.calibration = calibration if calibration is not None else Calibration()
        self.language = language
        self.connect_timeout_s = connect_timeout_s
        self.heartbeat_s = heartbeat_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.heartbeat_misses = max(1, heartbeat_misses)
        self.backoff_s = tuple(backoff_s) or BACKOFF_S
        self.vocabulary = check_vocabulary(
            [(f"vocabulary[{i}]", w) for i, w in enumerate(vocabulary)], where="vocabulary"
        )
        self.perception = perception
        self.link_up = False
        self.reconnects = 0
        self._link: _Link | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._events: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self._pending: set[asyncio.Future[Any]] = set()
        self._tasks: list[asyncio.Task[Any]] = []
        self._reconnecting: asyncio.Task[None] | None = None
        self._closed = False
        self._closing: list[threading.Thread] = []
        self._stop_epoch = 0
        self._head: tuple[float, float] | None = (0.0, 0.0)  # last commanded HeadYaw, HeadPitch (rad)
        self._last_sound: tuple[float, float] | None = None  # (monotonic time, azimuth)

    @classmethod
    def from_url(cls, url: str, **options: Any) -> NaoqiRobot:
        """Build from `naoqi://HOST[:PORT]`; `options` as the constructor's (the session passes the
        scenario's calibration, speech language and speech-recognition vocabulary)."""
        host, port = parse_naoqi_url(url)
        return cls(host, port, **options)

    # --- connection ------------------------------------------------------------------------------
    async def connect(self) -> None:
        """Connect and set the robot up; raise RobotLinkError naming the address if it cannot."""
        self._loop = asyncio.get_running_loop()
        try:
            link = await self._open_link()
        except RobotLinkError as exc:
            detail = str(exc).replace(f" on the NAO at {self.address}", "")
            raise RobotLinkError(
                f"cannot reach the NAO at {self.address} ({detail}); check the address, the "
                f"network and that NAOqi runs on the robot"
            ) from None
        self._link, self.link_up = link, True
        self._tasks.append(asyncio.create_task(self._heartbeat(), name="naoqi-heartbeat"))

    async def _open_link(self) -> _Link:
        import qi
        import qi.logging

        qi.logging.setLevel(qi.logging.ERROR)  # libqi logs to stdout; keep the console for the session
        session = qi.Session()
        link = _Link(session)
        try:
            await self._await(session.connect(self.url, _async=True), self.connect_timeout_s, "connect")
            await self._fetch_services(link)
            link_id = session.disconnected.connect(
                lambda reason: self._from_qi(self._on_disconnected, link, str(reason))
            )
            link.signals.append((session.disconnected, link_id, session))
            await self._setup(link)
        except (RobotLinkError, RuntimeError) as exc:
            await _close_and_wait(link, 2.0)
            raise RobotLinkError(_first_line(exc)) from None
        except asyncio.CancelledError:  # close() during a reconnection attempt
            link.alive = False
            link.disconnect_signals()
            self._closing.append(_close_in_background(session))
            raise
        return link

    async def _fetch_services(self, link: _Link) -> None:
        wanted = REQUIRED_SERVICES + (PERCEPTION_SERVICES if self.perception else ())
        results = await asyncio.gather(
            *(
                self._await(link.session.service(name, _async=True), self.connect_timeout_s, f"service {name}")
                for name in wanted
            ),
            return_exceptions=True,
        )
        for name, result in zip(wanted, results, strict=True):  # gather: one result per service
            if isinstance(result, BaseException):
                if name in REQUIRED_SERVICES:
                    raise RobotLinkError(f"service {name} is not available: {result}")
                self._emit({"kind": "warning", "reason": f"{name} is not available: perception without it"})
            else:
                link.services[name] = result

    async def _setup(self, link: _Link) -> None:
        """Autonomous life off, motors awake, language, breathing configured, perception on."""
        life = await self._call(link, "ALAutonomousLife", "getState", timeout=SETUP_TIMEOUT_S)
        if life != "disabled":
            await self._call(link, "ALAutonomousLife", "setState", "disabled", timeout=SETUP_TIMEOUT_S + 10)
        if not await self._call(link, "ALMotion", "robotIsWakeUp", timeout=SETUP_TIMEOUT_S):
            await self._call(link, "ALMotion", "wakeUp", timeout=SETUP_TIMEOUT_S + 10)
        await asyncio.gather(
            self._call(link, "ALTextToSpeech", "setLanguage", self.language, timeout=SETUP_TIMEOUT_S),
            self._call(link, "ALMotion", "setBreathConfig", BREATH_CONFIG, timeout=SETUP_TIMEOUT_S),
            self._call(link, "ALMotion", "setBreathEnabled", BREATH_CHAIN, False, timeout=SETUP_TIMEOUT_S),
        )
        if self.perception:
            await self._setup_perception(link)

    async def _setup_perception(self, link: _Link) -> None:
        keys: dict[str, Callable[[Any], dict[str, Any] | None]] = {
            key: functools.partial(touch_event, key) for key in TOUCH_KEYS
        }
        keys[WORD_KEY] = word_event
        keys[SOUND_KEY] = sound_event
        for key, convert in keys.items():
            subscriber = await self._call(link, "ALMemory", "subscriber", key, timeout=SETUP_TIMEOUT_S)
            callback = self._perception_callback(link, convert)
            link_id = await self._await(
                subscriber.signal.connect(callback, _async=True), SETUP_TIMEOUT_S, f"signal {key}"
            )
            link.signals.append((subscriber.signal, link_id, subscriber))
        if "ALSpeechRecognition" in link.services:
            await self._guarded_setup(
                link,
                "ALSpeechRecognition",
                [
                    ("pause", True),
                    ("setLanguage", self.language),
                    ("setVocabulary", self.vocabulary, True),
                    ("setAudioExpression", False),
                    ("setVisualExpression", False),
                    ("pause", False),
                    ("subscribe", SUBSCRIBER),
                ],
            )
        if "ALSoundLocalization" in link.services:
            await self._guarded_setup(
                link, "ALSoundLocalization", [("setParameter", "EnergyComputation", 1.0), ("subscribe", SUBSCRIBER)]
            )

    async def _guarded_setup(self, link: _Link, service: str, calls: list[tuple[Any, ...]]) -> None:
        """Perception set-up: a robot-side refusal degrades perception, it does not end the session."""
        try:
            for method, *args in calls:
                await self._call(link, service, method, *args, timeout=SETUP_TIMEOUT_S)
        except RobotLinkError as exc:
            if not link.alive:
                raise
            self._emit({"kind": "warning", "reason": f"{service} set-up failed: {exc}"})

    def _perception_callback(
        self, link: _Link, convert: Callable[[Any], dict[str, Any] | None]
    ) -> Callable[[Any], None]:
        def on_value(value: Any) -> None:  # runs on a libqi thread
            event = convert(value)
            if event is not None and link.alive:
                self._from_qi(self._on_perception, event)

        return on_value

    def _on_perception(self, event: dict[str, Any]) -> None:
        now = time.monotonic()
        if event["kind"] == "sound":
            self._last_sound = (now, event["azimuth_deg"])
        elif event["kind"] == "word" and self._last_sound and now - self._last_sound[0] <= SOUND_FOR_WORD_S:
            event["azimuth_deg"] = self._last_sound[1]
        self._emit(event)

    # --- link supervision --------------------------------------------------------------------------
    def _from_qi(self, fn: Callable[..., None], *args: Any) -> None:
        """Hand a libqi-thread callback to the loop (never touch loop objects from that thread)."""
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: the session is over
            loop.call_soon_threadsafe(fn, *args)

    def _emit(self, event: dict[str, Any]) -> None:
        self._events.put_nowait(event)

    def _on_disconnected(self, link: _Link, reason: str) -> None:
        self._link_down(link, f"disconnected: {reason}")

    def _link_down(self, link: _Link, reason: str) -> None:
        if link is not self._link or not link.alive or self._closed:
            return
        link.alive = False
        self.link_up = False
        self._link = None
        error = RobotLinkError(f"link to the NAO at {self.address} lost ({reason})")
        for future in list(self._pending):
            if not future.done():
                future.set_exception(error)
        self._pending.clear()
        link.disconnect_signals()
        self._closing = [t for t in self._closing if t.is_alive()] + [_close_in_background(link.session)]
        self._emit({"kind": "link_lost", "address": self.address, "reason": reason})
        self._reconnecting = asyncio.get_running_loop().create_task(self._reconnect(), name="naoqi-reconnect")

    async def _reconnect(self) -> None:
        attempt = 0
        while not self._closed:
            await asyncio.sleep(self.backoff_s[min(attempt, len(self.backoff_s) - 1)])
            attempt += 1
            try:
                link = await self._open_link()
            except RobotLinkError:
                continue
            if self._is_closed():  # close() may have run while the link was opening
                await _close_and_wait(link, 2.0)
                return
            self._link, self.link_up = link, True
            self.reconnects += 1
            self._head = None  # where the head points after the outage is unknown
            self._emit({"kind": "link_restored", "address": self.address, "attempts": attempt})
            return

    def _is_closed(self) -> bool:
        """Whether close() has run; a call, so that it is read afresh after an await (mypy keeps an
        attribute's narrowing across awaits)."""
        return self._closed

    async def _heartbeat(self) -> None:
        """A frozen robot keeps its TCP connection open: only a call that stops answering shows it."""
        misses = 0
        while not self._closed:
            await asyncio.sleep(self.heartbeat_s)
            link = self._link
            if link is None or not link.alive:
                misses = 0
                continue
            try:
                await self._call(link, "ALMemory", "ping", timeout=self.heartbeat_timeout_s)
                misses = 0
            except RobotLinkError as exc:
                misses += 1
                if link.alive and misses >= self.heartbeat_misses:
                    self._link_down(link, f"no heartbeat answer {misses} times in a row ({exc})")

    # --- qi calls -----------------------------------------------------------------------------------
    def _bridge(self, qfuture: Any) -> asyncio.Future[Any]:
        loop = self._loop
        assert loop is not None
        future: asyncio.Future[Any] = loop.create_future()

        def settle(ok: bool, value: Any) -> None:
            if future.done():
                return
            if ok:
                future.set_result(value)
            else:
                future.set_exception(_QiError(value))

        def on_done(qf: Any) -> None:  # runs on a libqi thread
            try:
                if qf.hasError(0):
                    outcome = (False, qf.error(0))
                elif qf.isCanceled():
                    outcome = (False, "cancelled")
                else:
                    outcome = (True, qf.value(0))
            except RuntimeError as exc:
                outcome = (False, str(exc))
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle, *outcome)

        qfuture.addCallback(on_done)
        return future

    async def _await(self, qfuture: Any, timeout: float, what: str) -> Any:
        """The qi future's value, bounded by `timeout`.

        Not `asyncio.wait_for`: on Python 3.11 it returns the result, swallowing the
        cancellation, when the task is cancelled in the loop iteration where the future settles.
        The heartbeat then survived `close()`, which awaited it forever. Awaiting the future
        itself never loses a cancellation; the timeout fails the future instead.
        """
        future = self._bridge(qfuture)
        self._pending.add(future)
        expiry = future.get_loop().call_later(timeout, _expire, future, timeout)
        try:
            return await future
        except TimeoutError:
            raise RobotLinkError(f"{what} did not finish within {timeout:.1f} s on the NAO at {self.address}") from None
        except _QiError as exc:
            raise RobotLinkError(f"{what} failed on the NAO at {self.address}: {_first_line(exc)}") from None
        finally:
            expiry.cancel()
            self._pending.discard(future)

    def _send(self, link: _Link | None, service: str, method: str, *args: Any) -> Any:
        """Issue one call now (calls reach the robot in the order they are sent); return its qi future."""
        if link is None or not link.alive:
            raise RobotLinkError(f"link to the NAO at {self.address} is down")
        try:
            return getattr(link.services[service], method)(*args, _async=True)
        except RuntimeError as exc:
            raise RobotLinkError(
                f"{service}.{method} failed on the NAO at {self.address}: {_first_line(exc)}"
            ) from None

    async def _call(self, link: _Link | None, service: str, method: str, *args: Any, timeout: float) -> Any:
        return await self._await(self._send(link, service, method, *args), timeout, f"{service}.{method}")

    def _fire(self, service: str, method: str, *args: Any) -> None:
        """A call whose answer nobody waits for (interrupting a cancelled primitive)."""
        link = self._link
        if link is None or not link.alive:
            return
        with contextlib.suppress(Exception):
            getattr(link.services[service], method)(*args, _async=True)

    # --- primitives ---------------------------------------------------------------------------------
    async def execute(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        if op == "stop":
            return await self.safe_stop()
        handler = self._HANDLERS.get(op)
        if handler is None:
            raise ValueError(f"unknown op {op!r}")
        link = self._link
        if link is None or not self.link_up:
            raise RobotLinkError(f"link to the NAO at {self.address} is down")
        epoch = self._stop_epoch
        started = time.monotonic()
        result = await handler(self, link, args)
        result.setdefault("duration", round(time.monotonic() - started, 3))
        if self._stop_epoch != epoch:
            result["status"] = "interrupted"
        result.setdefault("status", "done")
        return result

    async def _interruptible(self, call: Any, on_cancel: tuple[Any, ...]) -> Any:
        """Await a robot call; if the session cancels it, tell the robot to stop that part."""
        try:
            return await call
        except asyncio.CancelledError:
            self._fire(*on_cancel)
            raise

    async def _say(self, link: _Link, args: dict[str, Any]) -> dict[str, Any]:
        text = str(args.get("text", ""))
        speed = float(args.get("speed", 100.0))
        planned = speech_duration(text, speed)
        call = self._call(link, "ALTextToSpeech", "say", speech_text(text, speed), timeout=planned * 2 + CALL_MARGIN_S)
        await self._interruptible(call, ("ALTextToSpeech", "stopAll"))
        return {}

    def place(self, target: Any) -> tuple[float, float]:
        """(yaw, pitch) degrees of a named place (calibration) or of {"yaw", "pitch"}."""
        if isinstance(target, dict):
            return float(target.get("yaw", 0.0)), float(target.get("pitch", 0.0))
        if target == "front":
            return 0.0, 0.0
        spot = getattr(self.calibration, str(target), None)
        if spot is None or not hasattr(spot, "yaw"):
            raise ValueError(f"unknown place {target!r} (not in the scenario's calibration)")
        return float(spot.yaw), float(spot.pitch)

    async def _look_at(self, link: _Link, args: dict[str, Any]) -> dict[str, Any]:
        yaw, pitch = self.place(args.get("target", "front"))
        angles = head_angles(yaw, pitch)
        head = self._head
        distance = 90.0 if head is None else math.degrees(math.hypot(angles[0] - head[0], angles[1] - head[1]))
        duration = gaze_duration(distance)
        call = self._call(
            link,
            "ALMotion",
            "angleInterpolation",
            list(HEAD),
            list(angles),
            [duration, duration],
            True,
            timeout=duration + CALL_MARGIN_S,
        )
        self._head = angles
        await self._interruptible(call, ("ALMotion", "killTasksUsingResources", list(HEAD)))
        return {}

    async def _arm(self, link: _Link, side: str, keyframes: Sequence[tuple[float, Pose]]) -> dict[str, Any]:
        names, angles, times = arm_call(side, keyframes)
        call = self._call(
            link, "ALMotion", "angleInterpolation", names, angles, times, True, timeout=max(times[0]) + CALL_MARGIN_S
        )
        await self._interruptible(call, ("ALMotion", "killTasksUsingResources", names))
        return {"arm": side}

    async def _point(self, link: _Link, args: dict[str, Any]) -> dict[str, Any]:
        yaw, pitch = self.place(args.get("target", "front"))
        side = str(args.get("arm", "auto"))
        if side not in ("left", "right"):
            side = "left" if yaw >= 0 else "right"
        return await self._arm(link, side, point_keyframes(yaw, pitch, side, float(args.get("hold_s", POINT_HOLD_S))))

    async def _wave(self, link: _Link, args: dict[str, Any]) -> dict[str, Any]:
        return await self._arm(link, _side(args.get("arm", "right")), WAVE)

    async def _gesture(self, link: _Link, args: dict[str, Any]) -> dict[str, Any]:
        name = str(args.get("name", "explain"))
        if name not in GESTURES:
            raise ValueError(f"unknown gesture {name!r} (known: {', '.join(GESTURES)})")
        return await self._arm(link, _side(args.get("side", "right")), GESTURES[name])

    async def _leds(self, link: _Link, args: dict[str, Any]) -> dict[str, Any]:
        pattern = str(args.get("pattern", "on"))
        colour_name = str(args.get("color", "white"))
        if colour_name not in COLOURS:
            raise ValueError(f"unknown LED colour {colour_name!r} (known: {', '.join(COLOURS)})")
        colour = COLOURS[colour_name]
        args_of: tuple[object, ...]
        if pattern == "blink":
            rgb, times = blink_lists(colour, float(args.get("duration_s", 1.0)))
            method, args_of, timeout = "fadeListRGB", (rgb, times), times[-1] + CALL_MARGIN_S
        elif pattern in ("on", "off"):
            method, args_of, timeout = "fadeRGB", (colour if pattern == "on" else 0x000000, 0.1), CALL_MARGIN_S
        else:
            raise ValueError(f"unknown LED pattern {pattern!r} (blink, on, off)")
        sent = [self._send(link, "ALLeds", method, group, *args_of) for group in LED_GROUPS]  # both at once
        await asyncio.gather(*(self._await(f, timeout, f"ALLeds.{method}") for f in sent))
        return {}

    async def _breathing(self, link: _Link, args: dict[str, Any]) -> dict[str, Any]:
        await self._call(
            link, "ALMotion", "setBreathEnabled", BREATH_CHAIN, bool(args.get("enabled", False)), timeout=CALL_MARGIN_S
        )
        return {}

    async def _posture(self, link: _Link, args: dict[str, Any]) -> dict[str, Any]:
        name = str(args.get("name", "Stand"))
        if name not in POSTURES:
            raise ValueError(f"unknown posture {name!r} (known: {', '.join(POSTURES)})")
        reached = await self._call(
            link, "ALRobotPosture", "goToPosture", name, POSTURE_SPEED, timeout=POSTURE_TIMEOUT_S
        )
        if not reached:
            return {"status": "failed", "error": f"the robot did not reach the posture {name}"}
        return {}

    _HANDLERS: ClassVar[dict[str, Callable[[NaoqiRobot, _Link, dict[str, Any]], Awaitable[dict[str, Any]]]]] = {
        "say": _say,
        "look_at": _look_at,
        "point": _point,
        "wave": _wave,
        "gesture": _gesture,
        "leds": _leds,
        "breathing": _breathing,
        "posture": _posture,
    }

    # --- stopping and closing --------------------------------------------------------------------
    async def safe_stop(self) -> dict[str, Any]:
        """Speech and head/arm motion stopped, breathing off, LEDs neutral. Never raises (except
        CancelledError); says whether the robot answered every stop call (runtime.robots.port.StopOutcome).

        Stiffness stays on (the robot may stand on a table) and a posture transition already
        under way is left to finish, because stopping it half-way could unbalance the robot.
        """
        self._stop_epoch += 1
        link = self._link
        if link is None or not link.alive:
            return {"status": "unconfirmed", "reason": f"link to the NAO at {self.address} is down"}
        stops = [
            ("ALTextToSpeech", "stopAll"),
            ("ALMotion", "killTasksUsingResources", list(HEAD) + [p + j for p in "LR" for j in ARM_JOINTS]),
            ("ALMotion", "setBreathEnabled", BREATH_CHAIN, False),
            ("ALMotion", "stopMove"),
            ("ALLeds", "reset", "AllLeds"),
        ]
        results = await asyncio.gather(*(self._stop_call(link, call) for call in stops))
        failures = list(dict.fromkeys(r for r in results if r))  # each reason once, in order
        if failures and _went_down(link):  # the link went down while stopping: that is the reason
            return {"status": "unconfirmed", "reason": f"link to the NAO at {self.address} is down"}
        if failures:
            return {"status": "unconfirmed", "reason": "; ".join(failures)}
        return {"status": "done"}

    async def _stop_call(self, link: _Link, call: tuple[Any, ...]) -> str:
        """One call of the safe stop: '' when the robot answered, else why not."""
        try:
            await self._call(link, *call, timeout=SAFE_STOP_CALL_S)
        except Exception as exc:  # RobotLinkError, or a proxy broken by the disconnection
            return _first_line(exc)
        return ""

    async def events(self) -> AsyncIterator[dict[str, Any]]:
        while True:
            yield await self._events.get()

    async def close(self) -> None:
        """Stop supervising, release perception, close the session (the robot keeps standing)."""
        self._closed = True
        tasks = [t for t in (*self._tasks, self._reconnecting) if t is not None]
        for task in tasks:
            task.cancel()
        if tasks:  # bounded: a task that ignored its cancellation must not hold the session open
            await asyncio.wait(tasks, timeout=TASK_STOP_S)
        for task in tasks:
            if task.done() and not task.cancelled():
                task.exception()  # retrieved: a supervisor's failure at close is not news
        self._tasks.clear()
        link, self._link = self._link, None
        self.link_up = False
        await _join(self._closing, 2.0)
        if link is None or not link.alive:
            return
        releases = [(name, "unsubscribe", SUBSCRIBER) for name in PERCEPTION_SERVICES if name in link.services]
        with contextlib.suppress(Exception):
            await asyncio.gather(
                *(self._call(link, *call, timeout=SAFE_STOP_CALL_S) for call in releases), return_exceptions=True
            )
        await _close_and_wait(link, 2.0)


def _expire(future: asyncio.Future[Any], timeout: float) -> None:
    if not future.done():
        future.set_exception(TimeoutError(f"no answer within {timeout:.1f} s"))


def _went_down(link: _Link) -> bool:
    """Whether the link is down now (a function: mypy would keep an earlier check's narrowing
    across the awaits in between)."""
    return not link.alive


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _side(value: Any) -> str:
    return "left" if value == "left" else "right"
