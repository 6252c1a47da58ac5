"""Stories: the text the robot tells and the media the screens show (see stories/README.md)."""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator

from runtime.errors import UserError
from runtime.validation import Strict, read_toml, validate

ImitationKind = Literal["fly", "run", "cover_eyes", "look_around"]


class Greeting(Strict):
    introduction: str = Field(min_length=1)
    ask_name: str = Field(min_length=1)
    ask_again: str | None = None
    thanks: str = "Nice to meet you, {name}!"


class Farewell(Strict):
    text: str = Field(min_length=1)


class Imitation(Strict):
    prompt: str = Field(min_length=1)
    kind: ImitationKind
    praise: str = "Well done!"


class StoryPart(Strict):
    id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    character: str | None = None
    still: str = Field(min_length=1)
    clip: str = Field(min_length=1)
    clip_duration_s: float = Field(default=12.0, gt=0, le=600)
    narration: list[str] = Field(min_length=1)
    question: str | None = None
    imitation: Imitation | None = None
    after_clip: str | None = None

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
    theme_intro: str = "Let's listen to our story's song!"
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
            if not self.media(relative).is_file():
                raise UserError(f"media file not found: {relative} (looked in {self.root})", file=self.path,
                                where=where)


def load_story(path: Path) -> LoadedStory:
    loaded = LoadedStory(validate(Story, read_toml(path), path), path)
    loaded.check_media()
    return loaded
