"""The NAOqi emulator is as strict as NAOqi 2.8: each emulated method has the robot's overloads
(argument count and types, NAOQI_SIGNATURES, from the public API reference), a call that fits
none fails through libqi as on the robot, and every call the backend makes in a whole session
fits NAOqi's signatures — checked here with the test's own reading of the table, not with what
the backend itself sends or the emulator's checker."""
from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

import pytest

from runtime.robots import naoqi_emulator
from runtime.robots.naoqi_emulator import NAOQI_SIGNATURES, EmulatedNao, CallLog

# What a NAOqi 2.8 argument of each letter may be (libqi converts an int to a float; a bool is
# accepted where libqi takes an int or a bool).
LETTER_TYPES: dict[str, tuple[type, ...]] = {"s": (str,), "f": (int, float), "i": (int,), "b": (bool, int)}


def fits(signature: str, args: list[Any]) -> bool:
    letters: list[str] = []
    rest = signature
    while rest:
        letters.append("[s]" if rest.startswith("[s]") else rest[0])
        rest = rest[3:] if rest.startswith("[s]") else rest[1:]
    if len(letters) != len(args):
        return False
    for letter, arg in zip(letters, args, strict=True):
        if letter == "m":
            continue
        if letter == "[s]":
            if not (isinstance(arg, list) and all(isinstance(x, str) for x in arg)):
                return False
        elif not isinstance(arg, LETTER_TYPES[letter]) or (letter in "fi" and isinstance(arg, bool)):
            return False
    return True


def test_the_table_covers_exactly_the_emulated_naoqi_methods() -> None:
    nao = EmulatedNao(CallLog(None))
    for name, service in nao.services.items():
        if name == naoqi_emulator.CONTROL_SERVICE:
            assert name not in NAOQI_SIGNATURES  # the emulator's own control service is no NAOqi module
            continue
        public = {m for m, _ in inspect.getmembers(type(service), inspect.isfunction)
                  if not m.startswith("_") and m != "ping"}
        assert public == set(NAOQI_SIGNATURES[name]), name


# (service, method, args) a NAOqi 2.8 robot accepts, and ones it refuses.
GOOD = [
    ("ALTextToSpeech", "say", ["hello"]), ("ALTextToSpeech", "say", ["hello", "English"]),
    ("ALTextToSpeech", "setParameter", ["speed", 90]), ("ALTextToSpeech", "setVolume", [0.5]),
    ("ALAnimatedSpeech", "say", ["hi", {"bodyLanguageMode": "contextual"}]),
    ("ALMotion", "setBreathEnabled", ["Body", False]), ("ALMotion", "killTasksUsingResources", [["HeadYaw"]]),
    ("ALMotion", "angleInterpolation", ["HeadYaw", [0.1], [0.5], True]),
    ("ALRobotPosture", "goToPosture", ["Stand", 0.5]),
    ("ALLeds", "fadeRGB", ["FaceLeds", 0xFFFFFF, 0.1]), ("ALLeds", "fadeRGB", ["FaceLeds", "white", 0.1]),
    ("ALLeds", "fadeRGB", ["FaceLeds", 1.0, 1.0, 1.0, 0.1]), ("ALLeds", "reset", ["AllLeds"]),
    ("ALSpeechRecognition", "setVocabulary", [["yes", "no"], False]),
]
BAD = [
    ("ALTextToSpeech", "say", []), ("ALTextToSpeech", "say", [123]), ("ALTextToSpeech", "say", ["a", "b", "c"]),
    ("ALTextToSpeech", "setParameter", ["speed", "fast"]), ("ALTextToSpeech", "setVolume", [True]),
    ("ALMotion", "setBreathEnabled", ["Body"]), ("ALMotion", "angleInterpolation", ["HeadYaw", [0.1], [0.5]]),
    ("ALMotion", "killTasksUsingResources", ["HeadYaw"]), ("ALMotion", "stopMove", [1]),
    ("ALRobotPosture", "goToPosture", ["Stand"]), ("ALRobotPosture", "goToPosture", ["Stand", "fast"]),
    ("ALLeds", "fadeRGB", ["FaceLeds", "white"]), ("ALLeds", "fadeRGB", ["FaceLeds", 1.0, 1.0, 0.1]),
    ("ALLeds", "fadeListRGB", ["FaceLeds", [0xFFFFFF]]),
    ("ALSpeechRecognition", "setVocabulary", [["yes", 2], False]), ("ALSpeechRecognition", "pause", ["yes"]),
    ("ALAutonomousLife", "setState", [0]),
]


@pytest.mark.parametrize(("service", "method", "args"), GOOD)
def test_the_reference_reading_takes_what_a_robot_takes(service: str, method: str, args: list[Any]) -> None:
    assert any(fits(sig, args) for sig in NAOQI_SIGNATURES[service][method])


@pytest.mark.parametrize(("service", "method", "args"), BAD)
def test_the_reference_reading_refuses_what_a_robot_refuses(service: str, method: str, args: list[Any]) -> None:
    assert not any(fits(sig, args) for sig in NAOQI_SIGNATURES[service][method])


@pytest.fixture(scope="module")
def robot(tmp_path_factory: pytest.TempPathFactory) -> Any:
    pytest.importorskip("qi")
    import qi

    from test_naoqi import Emulator

    emu = Emulator(tmp_path_factory.mktemp("sig") / "calls.jsonl").start()
    session = qi.Session()
    session.connect(f"tcp://127.0.0.1:{emu.port}")
    try:
        yield session
    finally:
        session.close()
        emu.stop()


@pytest.mark.naoqi
@pytest.mark.parametrize(("service", "method", "args"), BAD)
def test_a_wrong_call_fails_through_libqi_as_on_the_robot(robot: Any, service: str, method: str,
                                                          args: list[Any]) -> None:
    with pytest.raises(RuntimeError, match=f"Arguments types did not match for {method}"):
        getattr(robot.service(service), method)(*args)


@pytest.mark.naoqi
@pytest.mark.parametrize(("service", "method", "args"),
                         [g for g in GOOD if g[1] not in ("say", "goToPosture", "angleInterpolation")])
def test_a_right_call_goes_through(robot: Any, service: str, method: str, args: list[Any]) -> None:
    getattr(robot.service(service), method)(*args)  # no error


@pytest.mark.naoqi
def test_every_call_of_a_whole_session_fits_naoqi_2_8(tmp_path: Path) -> None:
    """A whole smoke session (every level of both tasks, the safe stops, set-up and shut-down)
    through the real backend and libqi: each call in the emulator's record fits an overload."""
    pytest.importorskip("qi")
    from test_naoqi import Emulator
    from conftest import SCENARIOS, nao_session

    emu = Emulator(tmp_path / "calls.jsonl").start()
    try:
        done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot", emu.url,
                           "--seed", "9", "--log-dir", str(tmp_path), "--quiet", timeout=300)
        assert done.returncode == 0, done.stderr
        calls = emu.calls()
    finally:
        emu.stop()
    assert len(calls) > 50
    seen = set()
    for call in calls:
        if call["service"] == naoqi_emulator.CONTROL_SERVICE:
            continue
        overloads = NAOQI_SIGNATURES[call["service"]][call["method"]]
        assert any(fits(sig, call["args"]) for sig in overloads), call
        seen.add((call["service"], call["method"]))
    # the calls that make the action scales and the stops were among them
    assert {("ALTextToSpeech", "say"), ("ALMotion", "angleInterpolation"), ("ALLeds", "fadeListRGB"),
            ("ALTextToSpeech", "stopAll"), ("ALMotion", "killTasksUsingResources")} <= seen
