"""Stories: the text the robot tells and the media the screens show (see stories/README.md)."""

from __future__ import annotations

import string
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, field_validator

from runtime.core.errors import UserError
from runtime.core.validation import Strict, file_at, read_toml, validate
from runtime.screens.spec import StoryMedia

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
        self._screen_media: StoryMedia | None = None

    def media(self, relative: str) -> Path:
        return (self.root / relative).resolve()

    def part(self, part_id: str) -> StoryPart:
        for part in self.story.parts:
            if part.id == part_id:
                return part
        raise KeyError(part_id)

    def screen_media(self) -> StoryMedia:
        """The media the screens show and serve (nothing else of the story's folder is served).
        Resolved once per loaded story: `simulate` starts thousands of sessions from one, and the
        resolving (a file-system walk per name) was 1.5 ms of each."""
        if self._screen_media is None:
            story = self.story
            names = [story.theme_clip] + [m for p in story.parts for m in (p.still, p.clip)]
            self._screen_media = StoryMedia(
                files={name: self.media(name) for name in names},
                parts=tuple((p.still, p.clip) for p in story.parts),
                theme_clip=story.theme_clip,
            )
        return self._screen_media

    def clip_durations(self) -> dict[str, float]:
        durations = {p.clip: p.clip_duration_s for p in self.story.parts}
        durations[self.story.theme_clip] = self.story.theme_duration_s
        return durations

    def check_media(self) -> None:
        """Every referenced media file exists inside the story's folder and is what it claims to be."""
        refs: list[tuple[str, str, str]] = [("theme_clip", self.story.theme_clip, "clip")]
        for i, part in enumerate(self.story.parts):
            refs += [(f"parts[{i}].still", part.still, "still"), (f"parts[{i}].clip", part.clip, "clip")]
        root = self.root.resolve()
        for where, relative, kind in refs:
            path = file_at(self.root, relative)
            if path is None:
                raise UserError(
                    f"media file not found: {relative} (looked in {self.root})", file=self.path, where=where
                )
            if not path.is_relative_to(root):
                raise UserError(
                    f"media must be inside the story's folder ({root}), not {relative}", file=self.path, where=where
                )
            problem = media_problem(path, kind)
            if problem:
                raise UserError(f"{relative}: {problem}", file=self.path, where=where)


# What the screens can show: stills and clips, recognised by their first bytes, not their names.
STILL_SIGNATURES = {
    ".png": (b"\x89PNG\r\n\x1a\n",),
    ".jpg": (b"\xff\xd8\xff",),
    ".jpeg": (b"\xff\xd8\xff",),
    ".webp": (b"RIFF",),
}
CLIP_SIGNATURES = {
    ".webm": (b"\x1a\x45\xdf\xa3",),
    ".mkv": (b"\x1a\x45\xdf\xa3",),
    ".ogv": (b"OggS",),
    ".mp4": (b"ftyp",),
    ".m4v": (b"ftyp",),
}


def media_problem(path: Path, kind: str) -> str:
    """Why `path` cannot be shown as a `kind` ("still" or "clip"), or "" when it can."""
    signatures = STILL_SIGNATURES if kind == "still" else CLIP_SIGNATURES
    expected = signatures.get(path.suffix.lower())
    if expected is None:
        return (
            f"a {kind} must be one of {', '.join(sorted(signatures))}, not {path.suffix or 'a file without extension'}"
        )
    try:
        with path.open("rb") as handle:
            head = handle.read(12)
    except OSError as exc:
        return f"cannot read it ({exc.strerror})"
    found = head[4:8] if expected == (b"ftyp",) else head
    if not any(found.startswith(sig) for sig in expected):
        return f"is not a {path.suffix.lower().lstrip('.').upper()} file (its first bytes do not match)"
    return ""


def load_story(path: Path) -> LoadedStory:
    loaded = LoadedStory(validate(Story, read_toml(path), path), path)
    loaded.check_media()
    return loaded
