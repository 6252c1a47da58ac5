"""Stories: the text the robot tells and the media the screens show (see stories/README.md)."""
from __future__ import annotations

import string
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, field_validator

from runtime.errors import UserError
from runtime.validation import Strict, file_at, read_toml, validate

ImitationKind = Literal["fly", "run", "cover_eyes", "look_around"]
PLACEHOLDERS = {"name"}


def _check_placeholders(text: str) -> str:
    """Spoken text may use {name} only (write {{ and }} for literal braces)."""
    try:
        fields = {f for _, f, _, _ in string.Formatter().parse(text) if f is not None}
    except ValueError as exc:
        raise ValueError(f"bad placeholder in {text!r}: {exc} (write {{{{ and }}}} for literal braces)") from None
    unknown = fields - PLACEHOLDERS
    if unknown:
        raise ValueError(f"unknown placeholder {{{sorted(unknown)[0]}}} in {text!r}: only {{name}} is replaced")
    return text


SpeechText = Annotated[str, Field(min_length=1), AfterValidator(_check_placeholders)]


class Greeting(Strict):
    introduction: SpeechText
    ask_name: SpeechText
    ask_again: SpeechText | None = None
    thanks: SpeechText = "Nice to meet you, {name}!"


class Farewell(Strict):
    text: SpeechText


class Imitation(Strict):
    prompt: SpeechText
    kind: ImitationKind
    praise: SpeechText = "Well done!"


class StoryPart(Strict):
    id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    character: str | None = None
    still: str = Field(min_length=1)
    clip: str = Field(min_length=1)
    clip_duration_s: float = Field(default=12.0, gt=0, le=600)
    narration: list[SpeechText] = Field(min_length=1)
    question: SpeechText | None = None
    imitation: Imitation | None = None

    @field_validator("narration")
    @classmethod
    def _no_empty_lines(cls, lines: list[str]) -> list[str]:
        for i, line in enumerate(lines):
            if not line.strip():
                raise ValueError(f"narration line {i + 1} is empty")
        return lines


class Story(Strict):
    title: str = Field(min_length=1)
    language: str = "English"
    theme_clip: str = Field(min_length=1)
    theme_duration_s: float = Field(default=15.0, gt=0, le=600)
    theme_intro: SpeechText = "Let's listen to our story's song!"
    greeting: Greeting
    farewell: Farewell
    parts: list[StoryPart] = Field(min_length=1)

    @field_validator("parts")
    @classmethod
    def _unique_ids(cls, parts: list[StoryPart]) -> list[StoryPart]:
        seen: set[str] = set()
        for part in parts:
            if part.id in seen:
                raise ValueError(f"part id {part.id!r} is used twice")
            seen.add(part.id)
        return parts


class LoadedStory:
    """A validated story with its folder, so media paths resolve."""

    def __init__(self, story: Story, path: Path) -> None:
        self.story = story
        self.path = path
        self.root = path.parent

    def media(self, relative: str) -> Path:
        return (self.root / relative).resolve()

    def part(self, part_id: str) -> StoryPart:
        for part in self.story.parts:
            if part.id == part_id:
                return part
        raise KeyError(part_id)

    def clip_durations(self) -> dict[str, float]:
        durations = {p.clip: p.clip_duration_s for p in self.story.parts}
        durations[self.story.theme_clip] = self.story.theme_duration_s
        return durations

    def check_media(self) -> None:
        """Every referenced media file must exist."""
        refs: list[tuple[str, str]] = [("theme_clip", self.story.theme_clip)]
        for i, part in enumerate(self.story.parts):
            refs += [(f"parts[{i}].still", part.still), (f"parts[{i}].clip", part.clip)]
        for where, relative in refs:
            if file_at(self.root, relative) is None:
                raise UserError(f"media file not found: {relative} (looked in {self.root})", file=self.path,
                                where=where)


def load_story(path: Path) -> LoadedStory:
    loaded = LoadedStory(validate(Story, read_toml(path), path), path)
    loaded.check_media()
    return loaded
