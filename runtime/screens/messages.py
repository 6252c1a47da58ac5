"""What a screen page may send, checked before anything of it reaches the bus (and the research log).

A page's message is parsed and validated in one step (pydantic's own JSON parser: nesting deeper
than it allows, `1e999`, NaN and wrong types are validation errors, never exceptions of ours):
only the known types, and for reports only the known kinds with typed, bounded fields and no
field we do not know. The backend then checks what the schema cannot: that the report's command
id was issued to that screen and that a named media file is one of the story's.

A page is also held to a message budget (`RateLimit`): what exceeds it is dropped and counted,
and the first excess is logged once per connection.
"""

from __future__ import annotations

import time
import unicodedata
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

MAX_TEXT = 500  # characters of a page's log text kept (the rest is cut)
MAX_ID = 2**31  # command ids and echo numbers are small positive whole numbers
MAX_MEDIA = 300  # characters of a media name
RATE_PER_S = 60.0  # a page's sustained message budget (a busy page sends a few a second)
BURST = 240  # and its burst (the first half second's 20 clock pings, a restore's reports)

FiniteFloat = Annotated[float, Field(allow_inf_nan=False, ge=-1e9, le=1e9)]
Media = Annotated[str, Field(min_length=1, max_length=MAX_MEDIA)]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class Ping(_Message):
    type: Literal["ping"]
    page_ms: FiniteFloat


class Echo(_Message):
    type: Literal["echo"]
    n: Annotated[int, Field(ge=0, le=MAX_ID)]


class Report(_Message):
    """What a page presented (`report()` in page.js)."""

    type: Literal["report"]
    kind: Literal[
        "image_shown", "black_shown", "clip_started", "clip_ended", "clip_stopped", "clip_unmuted", "pattern_shown"
    ]
    command_id: Annotated[int, Field(ge=1, le=MAX_ID)]
    presented_at: FiniteFloat
    latency_ms: FiniteFloat
    page_ms: FiniteFloat | None = None
    sync_rtt_ms: FiniteFloat | None = None
    restored: bool = False
    media: Media | None = None
    muted: bool | None = None
    paused: bool | None = None
    loop: bool | None = None
    pan: Annotated[float, Field(ge=-1.0, le=1.0)] | None = None
    position_s: Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=1e7)] | None = None
    sound_blocked: bool | None = None
    frame_source: Literal["video_frame", "paint"] | None = None


class Log(_Message):
    type: Literal["log"]
    level: Literal["info", "warning", "error"]
    text: Annotated[str, Field(max_length=4 * MAX_TEXT)]
    media: Media | None = None


class Loaded(_Message):
    """A preloaded medium is fetched and decoded: the page can show it at once."""

    type: Literal["loaded"]
    media: Media


PageMessage = Annotated[Ping | Echo | Report | Log | Loaded, Field(discriminator="type")]
_PAGE_MESSAGE: TypeAdapter[Ping | Echo | Report | Log | Loaded] = TypeAdapter(PageMessage)


def parse_page_message(text: str) -> Ping | Echo | Report | Log | Loaded:
    """The page's frame as one of the known messages; `InvalidPageMessage` says what is wrong."""
    try:
        return _PAGE_MESSAGE.validate_json(text)
    except ValidationError as exc:
        error = exc.errors(include_url=False, include_input=False)[0]
        where = ".".join(str(p) for p in error["loc"]) or "(message)"
        raise InvalidPageMessage(f"{where}: {error['msg']}"[:200]) from None


class InvalidPageMessage(ValueError):
    """A page's frame that is not one of the known messages."""


def report_fields(report: Report) -> dict[str, Any]:
    """The report's fields as logged: what the page sent, without the message type."""
    return report.model_dump(exclude_unset=True, exclude={"type"})


def printable(text: str) -> str:
    """`text` without control characters (ESC sequences would repaint the operator's terminal), cut."""
    kept = "".join(c if unicodedata.category(c)[0] != "C" else " " for c in text)
    return kept[:MAX_TEXT]


class RateLimit:
    """A token bucket: `allow()` spends one message of the budget (`RATE_PER_S`, bursts of `BURST`)."""

    def __init__(self, rate_per_s: float = RATE_PER_S, burst: int = BURST) -> None:
        self.rate = rate_per_s
        self.burst = float(burst)
        self._tokens = float(burst)
        self._at = time.monotonic()
        self.dropped = 0

    def allow(self) -> bool:
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._at) * self.rate)
        self._at = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        self.dropped += 1
        return False
