"""The speech-recognition vocabulary: the phrases people say that the robot must recognise.

A receiver scenario's `[phrases]` (what the therapist says, thesis table 5.1) become the
vocabulary; `check_vocabulary` refuses at load time what the NAOqi recogniser would refuse, so
`validate` and a fake-robot run catch what a NAO session would.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from runtime.core.errors import UserError

# The speech-recognition vocabulary is built from the scenario: a receiver scenario's `[phrases]`
# (what the therapist says, table 5.1). Scenarios without phrases (storytelling: the wizard, not
# the robot, hears the child) get table 5.1's default phrases, so the engine always has words.
FALLBACK_VOCABULARY = ("nao", "look", "look at that", "which snack do you like")
MAX_PHRASE_WORDS = 8  # word spotting is for short phrases; longer ones are never matched whole
MAX_PHRASE_CHARS = 60
MAX_VOCABULARY = 50  # a handful of actions; hundreds of entries would be a mistake in the file


def recogniser_phrase(text: str) -> str:
    """A phrase as ALSpeechRecognition gets it: lower case, punctuation gone, single spaces
    (apostrophes and hyphens inside a word stay: "don't", "ice-cream")."""
    words = (w.strip("'-") for w in re.sub(r"[^\w\s'-]", " ", text.lower()).split())
    return " ".join(w for w in words if w)


def _phrase_problem(text: Any) -> str:
    """Why a phrase cannot go into the recogniser's vocabulary ('' when it can)."""
    if not isinstance(text, str):
        return f"a phrase is text, got {text!r}"
    phrase = recogniser_phrase(text)
    if not phrase:
        return f"{text!r} has no words for the speech recogniser"
    if re.search(r"[\d_]", phrase):
        return f"{text!r}: write numbers and symbols as the words people say (the recogniser matches words)"
    words = len(phrase.split())
    if words > MAX_PHRASE_WORDS or len(phrase) > MAX_PHRASE_CHARS:
        return (
            f"{text!r} is too long for word spotting ({words} words; at most {MAX_PHRASE_WORDS} words "
            f"and {MAX_PHRASE_CHARS} characters)"
        )
    return ""


def check_vocabulary(
    entries: Sequence[tuple[str, Any]], *, file: Path | None = None, where: str = "phrases"
) -> list[str]:
    """(place, phrase) pairs → the vocabulary for setVocabulary, in order, without repeats.

    An empty or absurd vocabulary is the user's mistake, named by file and place."""
    if not entries:
        raise UserError("the speech-recognition vocabulary is empty: list at least one phrase", file=file, where=where)
    vocabulary: list[str] = []
    for place, text in entries:
        problem = _phrase_problem(text)
        if problem:
            raise UserError(problem, file=file, where=place)
        if recogniser_phrase(text) not in vocabulary:
            vocabulary.append(recogniser_phrase(text))
    if len(vocabulary) > MAX_VOCABULARY:
        raise UserError(
            f"{len(vocabulary)} different phrases for the speech recogniser: at most {MAX_VOCABULARY}",
            file=file,
            where=where,
        )
    return vocabulary
