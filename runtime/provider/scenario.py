"""Scenario files: the study's protocol as data (see docs/scenarios.md and scenarios/*.toml).

A scenario names its story, the timing of trials, the phases with their modes, the
preconditions, the screens and the robot's calibration (where the screens, the child and the
people are, in the robot's frame). `load_scenario()` validates all of it, including the story
and its media, and raises `UserError` naming the file and key for any problem.
"""
from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, model_validator

from runtime.core.errors import UserError
from runtime.core.events import TASKS
from runtime.provider.story import LoadedStory, load_story
from runtime.core.validation import Strict, file_at, read_toml, validate

if TYPE_CHECKING:
    from behaviours.action_scales import ActionScale
    from runtime.provider.modes import OptimalPlanner
    from runtime.provider.runner import SessionRunner
    from runtime.session.run import SessionParts

DEFAULT_CHILD_NAME = "friend"  # what the robot calls a child whose name was not given
Mode = Literal["assess", "therapy", "explore", "optimal"]
MainMode = Literal["therapy", "explore", "optimal"]


class SessionSection(Strict):
    title: str = Field(min_length=1)
    story: str = Field(min_length=1, description="path of the story file, relative to the scenario")
    language: str = "English"
    speech_speed: float = Field(default=100.0, ge=50, le=200, description="percent of normal TTS speed")
    robot_name: str = "NAO"


class Timing(Strict):
    trial_timeout_s: float = Field(default=3.5, gt=0, le=60)
    horizon: int = Field(default=4, ge=1, le=50)
    name_task_after_s: float = Field(default=5.0, ge=0, le=60)
    clip_end: Literal["hold", "loop"] = "hold"
    black_between_parts_s: float = Field(default=1.0, ge=0, le=10)
    ask_name_again_after_s: float = Field(default=6.0, gt=0, le=60)
    imitation_coding_window_s: float = Field(default=8.0, gt=0, le=120)
    pause_between_lines_s: float = Field(default=0.4, ge=0, le=10)
    narration_lines: int | None = Field(default=None, ge=1, description="tell at most this many lines per part")


class Preconditions(Strict):
    wizard_confirms: bool = False
    confirm_timeout_s: float | None = Field(default=None, gt=0)


class Greeting(Strict):
    enabled: bool = True


class Assessment(Strict):
    parts: int = Field(default=4, ge=1, le=50, description="how many story parts, from the first")
    mode: Literal["assess"] = "assess"
    first_screen: Literal["counterbalanced", "left", "right"] = "counterbalanced"


class Main(Strict):
    parts: int = Field(default=8, ge=0, le=100, description="how many story parts after the assessment")
    modes: list[MainMode] = Field(default_factory=lambda: ["therapy", "explore"], min_length=1)
    first_mode: Literal["counterbalanced"] | MainMode = "counterbalanced"
    max_same_screen_in_a_row: int = Field(default=2, ge=1)
    params: str | None = Field(default=None, description="planning parameter file for mode 'optimal'")
    reward: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _first_mode_in_modes(self) -> "Main":
        if self.first_mode != "counterbalanced" and self.first_mode not in self.modes:
            raise ValueError(f"first_mode {self.first_mode!r} is not one of modes {self.modes}")
        return self


class Theme(Strict):
    before_main: bool = True
    at_farewell: bool = True


class ScreensSection(Strict):
    brightness: float = Field(default=0.4, gt=0, le=1)
    jatt_sound: Literal["screen_speakers", "panned"] = "screen_speakers"


class Place(Strict):
    yaw: float = Field(ge=-119.5, le=119.5, description="degrees, positive to the robot's left")
    pitch: float = Field(default=0.0, ge=-38.5, le=29.5, description="degrees, positive down")
    distance_m: float = Field(default=1.0, gt=0, le=10)


def _place(yaw: float, pitch: float, distance: float = 1.0) -> Place:
    return Place(yaw=yaw, pitch=pitch, distance_m=distance)


class Calibration(Strict):
    """Where things are in the robot's frame; defaults follow the study's layout (fig. 2.1)."""

    child: Place = _place(0, 5, 0.6)
    screen_left: Place = _place(35, 0, 1.2)
    screen_right: Place = _place(-35, 0, 1.2)
    familiar: Place = _place(55, -10, 1.5)
    therapist: Place = _place(-55, -10, 1.5)
    object: Place = _place(0, 20, 0.5)
    snack_left: Place = _place(20, 25, 0.4)
    snack_right: Place = _place(-20, 25, 0.4)


class Security(Strict):
    curve_keys: str | None = Field(default=None, min_length=1,
                                   description="CURVE key directory for ZeroMQ links, relative to the scenario")


class Scenario(Strict):
    kind: Literal["storytelling"] = "storytelling"
    session: SessionSection
    timing: Timing = Timing()
    preconditions: Preconditions = Preconditions()
    greeting: Greeting = Greeting()
    assessment: Assessment = Assessment()
    main: Main = Main()
    theme: Theme = Theme()
    screens: ScreensSection = ScreensSection()
    calibration: Calibration = Calibration()
    security: Security = Security()


class ScenarioFile:
    """What every loaded scenario kind shares: its file, its session title, its calibration."""

    scenario: "Scenario | Any"
    path: Path

    @property
    def title(self) -> str:
        return str(self.scenario.session.title)

    @property
    def calibration(self) -> Calibration:
        return self.scenario.calibration  # type: ignore[no-any-return]


class LoadedScenario(ScenarioFile):
    def __init__(self, scenario: Scenario, path: Path, story: LoadedStory) -> None:
        self.scenario = scenario
        self.path = path
        self.story = story

    def resolve(self, relative: str) -> Path:
        return (self.path.parent / relative).resolve()

    # --- the rest of what runtime.session.run needs of any scenario kind (the `Program` protocol) ----
    def attachments(self) -> dict[str, Path]:
        """Files stored in the log, by label (the metadata names them `<label>_path`)."""
        return {"scenario": self.path, "story": self.story.path}

    def clip_durations(self) -> dict[str, float]:
        return self.story.clip_durations()

    def build_runner(self, parts: "SessionParts") -> "SessionRunner":
        from runtime.provider.runner import SessionRunner

        options = parts.options
        return SessionRunner(scenario=self, bus=parts.bus, robot=parts.robot, screens=parts.screens,
                             scales=self._action_scales, rng=parts.rng, participant=options.participant,
                             child_name=options.child_name or DEFAULT_CHILD_NAME, optimal=self._optimal_planner)

    # Both are made once per loaded scenario and shared by its sessions (`simulate` runs many):
    # the scales are read-only data, and the planner's answers depend only on its arguments.
    @cached_property
    def _action_scales(self) -> "dict[str, ActionScale]":
        from behaviours.action_scales import load_action_scales

        return load_action_scales()

    @cached_property
    def _optimal_planner(self) -> "OptimalPlanner | None":
        main = self.scenario.main
        if "optimal" not in main.modes:
            return None
        from runtime.planning import oassistme as planning

        params = planning.load_params(self.resolve(main.params) if main.params else None)
        reward = main.reward if main.reward is not None else params.reward
        plans: dict[tuple[str, int, int], tuple[int, ...]] = {}  # planning costs 0.5-2 ms a call

        def plan(task: str, profile: int, horizon: int) -> list[int]:
            key = (task, profile, horizon)
            if key not in plans:
                plans[key] = tuple(planning.plan(params.task(task), profile, horizon, reward).sequence)
            return list(plans[key])

        return plan


def load_scenario(path: Path) -> LoadedScenario:
    path = Path(path)
    raw = read_toml(path)
    kind = raw.get("kind", "storytelling") if isinstance(raw, dict) else None
    if kind == "receiver":  # the reversed tasks (robot as a simulated child): runtime.receiver.scenario
        from runtime.receiver.scenario import load_receiver

        return load_receiver(path, raw)  # type: ignore[return-value]
    if kind != "storytelling":
        raise UserError(f"unknown scenario kind {kind!r}: expected 'storytelling' or 'receiver'",
                        file=path, where="kind")
    _refuse_a_story(raw, path)
    scenario = validate(Scenario, raw, path)
    story_path = file_at(path.parent, scenario.session.story)
    if story_path is None:
        raise UserError(f"story file not found: {scenario.session.story} "
                        f"(resolved to {path.parent.resolve() / scenario.session.story})", file=path, where="session.story")
    story = load_story(story_path)
    needed = scenario.assessment.parts + scenario.main.parts
    if needed > len(story.story.parts):
        raise UserError(f"the phases need {needed} story parts (assessment.parts + main.parts) "
                        f"but the story has {len(story.story.parts)}", file=path, where="main.parts")
    loaded = LoadedScenario(scenario, path, story)
    check_params(loaded)
    return loaded


STORY_KEYS = ("theme_clip", "greeting", "farewell", "parts")


def _refuse_a_story(raw: dict[str, Any], path: Path) -> None:
    """A story file given where a scenario is expected gets told so, not eleven unknown keys."""
    if "session" in raw:
        return
    found = [key for key in STORY_KEYS if key in raw]
    if len(found) >= 2:
        listed = ", ".join(f"[[{k}]]" if k == "parts" else f"[{k}]" if isinstance(raw[k], dict) else k
                           for k in found)
        raise UserError(f"this is a story file, not a scenario (it has {listed}); give a scenario, whose "
                        "[session] story = \"…\" names this story", file=path)


def check_params(loaded: LoadedScenario) -> None:
    """`[main] params` is loaded exactly as a session loads it (and planned with once per task), so
    `validate` catches what `run` would only find at the first task in mode 'optimal'."""
    relative = loaded.scenario.main.params
    if relative is None:
        return
    params_path = file_at(loaded.path.parent, relative)
    if params_path is None:
        raise UserError(f"parameter file not found: {relative}", file=loaded.path, where="main.params")
    from runtime.planning import oassistme as planning

    try:
        planner = loaded._optimal_planner
        if planner is None:  # mode 'optimal' is not used, but the file it names must still be right
            planning.load_params(params_path)
            return
        for task in PLANNED_TASKS:
            planner(task, 1, loaded.scenario.timing.horizon)
    except UserError as exc:
        if exc.file is not None:
            raise
        raise UserError(f"{exc.problem} (mode 'optimal' plans {' and '.join(PLANNED_TASKS)} with the "
                        "'basic' model)", file=params_path) from None


PLANNED_TASKS = TASKS
