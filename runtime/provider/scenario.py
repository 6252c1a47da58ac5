"""Scenario files: the study's protocol as data (see docs/scenarios.md and scenarios/*.toml).

A scenario names its story, the timing of trials, the phases with their modes, the
preconditions, the screens and the robot's calibration (where the screens, the child and the
people are, in the robot's frame). `read_storytelling()` validates all of it, including the story
and its media, and raises `UserError` naming the file and key for any problem.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from runtime.core.errors import UserError
from runtime.core.events import MAX_HORIZON
from runtime.core.paths import is_folder
from runtime.core.validation import Strict, file_at, validate
from runtime.provider.story import LoadedStory, load_story
from runtime.robots.places import Calibration
from runtime.session.contracts import ScenarioFile

MainMode = Literal["therapy", "explore", "optimal", "adaptive"]


class StorytellingSessionSection(Strict):
    title: str = Field(min_length=1)
    story: str = Field(min_length=1, description="path of the story file, relative to the scenario")
    language: str = "English"
    speech_speed: float = Field(default=100.0, ge=50, le=200, description="percent of normal TTS speed")
    robot_name: str = "NAO"


class Timing(Strict):
    trial_timeout_s: float = Field(default=3.5, gt=0, le=60)
    horizon: int = Field(default=4, ge=1, le=MAX_HORIZON)
    name_task_after_s: float = Field(default=5.0, ge=0, le=60)
    clip_end: Literal["hold", "loop"] = "hold"
    black_between_parts_s: float = Field(default=1.0, ge=0, le=10)
    ask_name_again_after_s: float = Field(default=6.0, gt=0, le=60)
    imitation_coding_window_s: float = Field(default=8.0, gt=0, le=120)
    # The independent coder's tap just after a trial ended (the wizard's success ends it at once)
    # still counts for that trial within this window (`--coder web`, docs/web-panels.md).
    coder_grace_s: float = Field(default=1.5, ge=0, le=10)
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


def _default_modes() -> list[MainMode]:
    return ["therapy", "explore"]


class Main(Strict):
    parts: int = Field(default=8, ge=0, le=100, description="how many story parts after the assessment")
    modes: list[MainMode] = Field(default_factory=_default_modes, min_length=1)
    first_mode: Literal["counterbalanced"] | MainMode = "counterbalanced"
    max_same_screen_in_a_row: int = Field(default=2, ge=1)
    params: str | None = Field(default=None, description="planning parameter file for modes 'optimal' and 'adaptive'")
    reward: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _first_mode_in_modes(self) -> Main:
        if self.first_mode != "counterbalanced" and self.first_mode not in self.modes:
            raise ValueError(f"first_mode {self.first_mode!r} is not one of modes {self.modes}")
        return self


class Theme(Strict):
    before_main: bool = True
    at_farewell: bool = True


class ScreensSection(Strict):
    brightness: float = Field(default=0.4, gt=0, le=1)
    jatt_sound: Literal["screen_speakers", "panned"] = "screen_speakers"


class Security(Strict):
    curve_keys: str | None = Field(
        default=None, min_length=1, description="CURVE key directory for ZeroMQ links, relative to the scenario"
    )


class Scenario(Strict):
    kind: Literal["storytelling"] = "storytelling"
    session: StorytellingSessionSection
    timing: Timing = Timing()
    preconditions: Preconditions = Preconditions()
    greeting: Greeting = Greeting()
    assessment: Assessment = Assessment()
    main: Main = Main()
    theme: Theme = Theme()
    screens: ScreensSection = ScreensSection()
    calibration: Calibration = Calibration()
    security: Security = Security()


class LoadedScenario(ScenarioFile):
    """A validated storytelling scenario with its story (the session runs it as a
    `runtime.provider.program.StorytellingProgram`)."""

    kind: Literal["storytelling"] = "storytelling"

    scenario: Scenario

    def __init__(self, scenario: Scenario, path: Path, story: LoadedStory) -> None:
        self.scenario = scenario
        self.path = path
        self.story = story

    def resolve(self, relative: str) -> Path:
        return (self.path.parent / relative).resolve()

    def attachments(self) -> dict[str, Path]:
        """Files stored in the log, by label (the metadata names them `<label>_path`)."""
        return {"scenario": self.path, "story": self.story.path}

    def clip_durations(self) -> dict[str, float]:
        return self.story.clip_durations()


def read_storytelling(path: Path, raw: dict[str, Any]) -> tuple[Scenario, LoadedStory]:
    """The file's content, validated, and its story with every media file checked."""
    _refuse_a_story(raw, path)
    scenario = validate(Scenario, raw, path)
    story_path = file_at(path.parent, scenario.session.story)
    if story_path is None and is_folder(path.parent / scenario.session.story):
        raise UserError(
            f"{scenario.session.story} is a folder: name its story file (e.g. "
            f"{Path(scenario.session.story) / 'story.toml'})",
            file=path,
            where="session.story",
        )
    if story_path is None:
        raise UserError(
            f"story file not found: {scenario.session.story} "
            f"(resolved to {path.parent.resolve() / scenario.session.story})",
            file=path,
            where="session.story",
        )
    story = load_story(story_path)
    needed = scenario.assessment.parts + scenario.main.parts
    if needed > len(story.story.parts):
        raise UserError(
            f"the phases need {needed} story parts (assessment.parts + main.parts) "
            f"but the story has {len(story.story.parts)}",
            file=path,
            where="main.parts",
        )
    return scenario, story


STORY_KEYS = ("theme_clip", "greeting", "farewell", "parts")


def _refuse_a_story(raw: dict[str, Any], path: Path) -> None:
    """A story file given where a scenario is expected gets told so, not eleven unknown keys."""
    if "session" in raw:
        return
    found = [key for key in STORY_KEYS if key in raw]
    if len(found) >= 2:
        listed = ", ".join(f"[[{k}]]" if k == "parts" else f"[{k}]" if isinstance(raw[k], dict) else k for k in found)
        raise UserError(
            f"this is a story file, not a scenario (it has {listed}); give a scenario, whose "
            '[session] story = "…" names this story',
            file=path,
        )
