"""The contracts between the session and a scenario kind (storytelling, receiver).

A scenario kind loads its file into a `Program`; the session (`runtime.session.run`) connects the
robot and the screens, then asks the program for its `Runner` and runs it. The session knows no
kind: everything it needs of one is declared here, typed, so that no part of the session has to
find out what an object is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

from runtime.robots.spec import FAKE_ROBOT, RobotSpec
from runtime.screens.spec import FAKE_SCREENS, ScreensSpec

if TYPE_CHECKING:  # types only: loading a scenario (`validate`) must not start up the engine
    import numpy as np

    from runtime.core.bus import EventBus
    from runtime.core.security import CurveKeys
    from runtime.robots.places import Calibration
    from runtime.robots.port import Robot
    from runtime.screens.port import Screens
    from runtime.screens.spec import ScreenSetup
    from runtime.session.wizard_control import Key

ScenarioKind = Literal["storytelling", "receiver"]
Outcome = Literal["finished", "aborted"]
WizardKind = Literal["keyboard", "simulated", "web", "keyboard,web"]
ClockKind = Literal["real", "virtual"]


@dataclass(frozen=True)
class KindOptions:
    """The command line's options that only one scenario kind takes (checked by `Program.check`)."""

    sim_child: str | None = None  # storytelling: the simulated child's profile
    profile: str | None = None  # receiver: the robot's simulated-child profile
    perception_script: Path | None = None  # receiver: timed perception events for the fake robot


class Runner(Protocol):
    """Runs one session of a kind, from its first step to its end, and takes the wizard's inputs."""

    keymap: tuple[Key, ...]  # the wizard console's keys for this kind

    async def run(self) -> Outcome: ...

    def wizard_input(
        self, action: str, *, source: str = "keyboard", key: str | None = None, value: int | None = None
    ) -> bool:
        """One wizard input; logged on `/wizard` with whether it was accepted."""
        ...

    def on_link(self, up: bool, detail: str = "") -> None:
        """The robot link went down (`up` False: pause) or came back."""
        ...

    def request_pause(self, reason: str) -> None:
        """Pause as the wizard's pause does (robot stopped, the interrupted trial restarts on resume)."""
        ...

    def attach_simulated_wizard(self, parts: SessionParts) -> None:
        """Replace the person at the keys by a simulated one (simulated child, trainee, operator)."""
        ...


class Program(Protocol):
    """A loaded scenario of any kind: what the session needs to know to run it."""

    @property
    def kind(self) -> ScenarioKind: ...

    @property
    def path(self) -> Path: ...

    @property
    def title(self) -> str: ...

    @property
    def calibration(self) -> Calibration: ...

    @property
    def language(self) -> str: ...

    def attachments(self) -> dict[str, Path]:
        """Files stored in the log, by label (the metadata names them `<label>_path`)."""
        ...

    def clip_durations(self) -> dict[str, float]: ...

    def vocabulary(self) -> list[str]:
        """The phrases the robot's speech recognition listens for (checked)."""
        ...

    def screen_setup(self) -> ScreenSetup | None:
        """What the screens show; None for a kind without screens."""
        ...

    def curve_keys(self) -> CurveKeys | None:
        """The CURVE keys the scenario names for its ZeroMQ links, if any."""
        ...

    def describe_lines(self) -> list[str]:
        """What `validate` prints about the scenario."""
        ...

    def coder_grace_s(self) -> float | None:
        """How long after a trial ended an independent coder's tap still counts for it (`--coder web`);
        None for a kind without such coding."""
        ...

    def check(self, options: KindOptions, robot: RobotSpec) -> None:
        """Refuse (UserError) the options this kind does not take or cannot honour, before anything starts."""
        ...

    def build_runner(self, parts: SessionParts) -> Runner: ...


class _SessionSettings(Protocol):
    @property
    def title(self) -> str: ...

    @property
    def language(self) -> str: ...


class _ScenarioSettings(Protocol):
    @property
    def session(self) -> _SessionSettings: ...

    @property
    def calibration(self) -> Calibration: ...


class ScenarioFile:
    """What every loaded scenario kind reads the same way from its file's `[session]` and
    `[calibration]` (a base of the kinds' loaded scenarios, for the `Program` properties)."""

    scenario: _ScenarioSettings
    path: Path

    @property
    def title(self) -> str:
        return self.scenario.session.title

    @property
    def calibration(self) -> Calibration:
        return self.scenario.calibration

    @property
    def language(self) -> str:
        return self.scenario.session.language


@dataclass(frozen=True)
class PanelSpec:
    """The web panels a session serves (`--wizard web[:[HOST:]PORT]`, `--coder web`): on the browser
    screens' server when those are on, else on a server of their own at `host:port`."""

    wizard: bool
    coder: bool
    host: str = "127.0.0.1"
    port: int = 8766


@dataclass
class SessionOptions:
    program: Program
    robot: RobotSpec = FAKE_ROBOT
    wizard: WizardKind = "keyboard"
    sim_child: dict[str, int] = field(default_factory=lambda: {"JATT": 2, "NAME": 2})
    child_model: Path | None = None  # the simulated child's response model (a `fit` file); None: table 3.3's basic
    child_name: str | None = None  # None: the robot says "friend" and nothing is redacted
    participant: int = 1
    seed: int | None = None
    clock: ClockKind = "real"
    log_dir: Path = Path("logs")
    log_child_name: bool = False
    record: bool = True
    screens: ScreensSpec = FAKE_SCREENS
    panels: PanelSpec | None = None  # --wizard web / --coder web: the pages served for them
    rerun: str = "off"  # off | spawn | connect[=ADDR] | save=PATH
    console: bool = True
    curve_keys: str | None = None
    profile: str | None = None  # receiver scenarios: --profile
    perception_script: Path | None = None  # receiver scenarios: --perception-script (fake robot)
    # The simulated wizard resumes after a fault pause once the link is back (the command line
    # turns this on; tests that drive resume themselves leave it off).
    auto_resume: bool = False
    # Called once the runner exists, before the session starts: scripted wizards in tests,
    # tools that watch a session in-process. Not used by the command line.
    on_start: Callable[[SessionParts, Runner], None] | None = None


@dataclass
class SessionParts:
    """What a scenario's runner gets to work with (see `Program.build_runner`)."""

    bus: EventBus
    robot: Robot
    screens: Screens
    rng: np.random.Generator  # the session's own stream (plans, counterbalancing)
    child_rng: np.random.Generator  # the simulated child's / operator's stream
    options: SessionOptions
