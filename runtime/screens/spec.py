"""What the screens need: `--screens` parsed (`runtime.screens.factory.parse_screens`) into a
`ScreensSpec`, and a story's media as the screens show them (`StoryMedia`), so that this package
never reads story files."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"


@dataclass(frozen=True)
class StoryMedia:
    """A story's media as the screens show them: story-relative names, in the story's order."""

    files: dict[str, Path]  # every name the story uses -> its file
    parts: tuple[tuple[str, str], ...]  # (still, clip) of each part
    theme_clip: str


@dataclass(frozen=True)
class ScreenSetup:
    """What a scenario asks of its screens."""

    media: StoryMedia
    brightness: float = 0.4
    jatt_sound: str = "screen_speakers"


@dataclass(frozen=True)
class ScreensSpec:
    kind: str  # fake | browser: the backend `runtime.screens.factory` builds
    text: str  # as the operator wrote it (logged in the metadata)
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT


FAKE_SCREENS = ScreensSpec("fake", "fake")
