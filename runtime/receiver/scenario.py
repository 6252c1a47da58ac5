"""Receiver scenarios (`kind = "receiver"`): the robot plays a child for therapist training.

A receiver scenario says who sits where (the familiar person's side, the calibration), which
phrases the robot understands (table 5.1), which profile(s) the robot gets by default
(`runtime.receiver.profiles`), whether the trainee must stay blind to them, how trainee codings
are fed back, and which behaviour file to use. `read_receiver()` validates all of it — including
that every LANG×PNT combination has a compatible blend of behaviours.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, field_validator, model_validator

from behaviours.receiver_behaviours import TASK_FEATURES, VALUES, BehaviourLibrary, load_behaviours
from runtime.adossim.gbs import covers, gbs
from runtime.core.errors import UserError
from runtime.core.validation import Strict, validate
from runtime.receiver.profiles import Profile, parse_profile_spec
from runtime.robots.places import Calibration
from runtime.robots.vocabulary import check_vocabulary
from runtime.session.contracts import ScenarioFile

if TYPE_CHECKING:
    import numpy as np


def normalise_phrase(text: str) -> str:
    """What speech recognition gives, compared loosely: lower case, no punctuation, single spaces."""
    return " ".join(re.sub(r"[^\w\s]", " ", text.lower()).split())


class ReceiverSessionSection(Strict):
    title: str = Field(min_length=1)
    language: str = "English"
    speech_speed: float = Field(default=100.0, ge=50, le=200, description="percent of normal TTS speed")


class ProfileSection(Strict):
    default: str = Field(default="customisations", description="used when the operator gives no --profile")
    blind: bool = Field(default=True, description="hide the profile from the operator's screen until coded")
    same_lang_and_pnt: bool = Field(default=False, description="customisations: LANG and PNT share values")

    @field_validator("default")
    @classmethod
    def _parses(cls, value: str) -> str:
        try:
            parse_profile_spec(value)
        except UserError as exc:
            raise ValueError(exc.problem) from None
        return value


class People(Strict):
    familiar_side: Literal["left", "right"] = "left"
    side_dead_zone_deg: float = Field(default=5.0, ge=0, le=45)


class Perception(Strict):
    min_confidence: float = Field(default=0.4, ge=0, le=1)
    object_min_energy: float = Field(default=0.0, ge=0)
    episode_reset_s: float = Field(default=20.0, gt=0, le=600)
    # NAO localises voices too: a located sound is the toy only if no word follows it this soon
    # (the NAOqi backend gives a word the azimuth of a sound up to 2 s before it) ...
    voice_window_s: float = Field(default=2.0, ge=0, le=10)
    # ... and if it does not come from where a person sits (within this many degrees of their yaw).
    person_zone_deg: float = Field(default=20.0, ge=0, le=90)
    settle_s: float = Field(default=1.0, gt=0, le=30)


class Phrases(Strict):
    name: list[str] = Field(default_factory=lambda: ["NAO!"], min_length=1)
    look: list[str] = Field(default_factory=lambda: ["Look!"], min_length=1)
    look_at_that: list[str] = Field(default_factory=lambda: ["Look at THAT!"], min_length=1)
    snack: list[str] = Field(default_factory=lambda: ["Which snack do you like?"], min_length=1)

    @model_validator(mode="after")
    def _distinct(self) -> Phrases:
        seen: dict[str, str] = {}
        for action, phrases in self.by_action().items():
            for phrase in phrases:
                key = normalise_phrase(phrase)
                if not key:
                    raise ValueError(f"{action}: a phrase needs words, got {phrase!r}")
                if key in seen and seen[key] != action:
                    raise ValueError(f"the phrase {phrase!r} is listed for both {seen[key]} and {action}")
                seen[key] = action
        return self

    def by_action(self) -> dict[str, list[str]]:
        return {"name": self.name, "look": self.look, "look_at_that": self.look_at_that, "snack": self.snack}


class Snacks(Strict):
    preferred: Literal["left", "right", "random"] = "random"


class Training(Strict):
    codings: bool = True
    feedback: Literal["after_each", "at_end", "none"] = "after_each"


class SimulatedTraineeSection(Strict):
    accuracy: float = Field(default=0.75, ge=0, le=1)
    coding_delay_s: float = Field(default=2.0, ge=0, le=60)
    action_gap_s: float = Field(default=6.0, gt=0, le=60)
    repetitions: int = Field(default=2, ge=1, le=5)


class BehavioursSection(Strict):
    file: str | None = Field(default=None, description="behaviour file, relative to the scenario")
    pinned: list[str] = Field(default_factory=list)
    # false: only the 16 behaviours of table 5.2 (`thesis = true`), one per feature value, as the
    # thesis's raters saw them; true: our variants too, GBS choosing among them. A pinned
    # behaviour is used either way (pinning is asking for it).
    variants: bool = False


class ReceiverScenario(Strict):
    kind: Literal["receiver"]
    session: ReceiverSessionSection
    profile: ProfileSection = ProfileSection()
    people: People = People()
    perception: Perception = Perception()
    phrases: Phrases = Phrases()
    snacks: Snacks = Snacks()
    training: Training = Training()
    simulated_trainee: SimulatedTraineeSection = SimulatedTraineeSection()
    behaviours: BehavioursSection = BehavioursSection()
    calibration: Calibration = Calibration()


# --- the loaded program ---------------------------------------------------------------------------------


class LoadedReceiverScenario(ScenarioFile):
    """A validated receiver scenario with its behaviour library (the session runs it as a
    `runtime.receiver.program.ReceiverProgram`)."""

    kind: Literal["receiver"] = "receiver"

    scenario: ReceiverScenario

    def __init__(self, scenario: ReceiverScenario, path: Path, library: BehaviourLibrary) -> None:
        self.scenario = scenario
        self.path = path
        self.library = library

    def attachments(self) -> dict[str, Path]:
        return {"scenario": self.path, "behaviours": self.library.path}

    def clip_durations(self) -> dict[str, float]:
        return {}

    def vocabulary(self) -> list[str]:
        """The `[phrases]` as the NAOqi speech recogniser gets them, checked as it would check them."""
        entries = [
            (f"phrases.{action}[{i}]", text)
            for action, texts in self.scenario.phrases.by_action().items()
            for i, text in enumerate(texts)
        ]
        return check_vocabulary(entries, file=self.path)

    def places(self) -> dict[str, tuple[float, float]]:
        cal = self.scenario.calibration
        named = {name: (float(p.yaw), float(p.pitch)) for name, p in cal}
        return {"front": (0.0, 0.0), **named}

    def select(self, profile: Profile, rng: np.random.Generator | None = None) -> dict[str, list[Any]]:
        """GBS per task: the compatible behaviours this profile shows in NAME, JATT and SNACK."""
        pinned, variants = self.scenario.behaviours.pinned, self.scenario.behaviours.variants
        selection: dict[str, list[Any]] = {}
        for task, features in TASK_FEATURES.items():
            candidates = []
            for f in features:
                found = self.library.candidates(f, profile[f], pinned, variants=variants)
                if not found:
                    raise UserError(
                        f"no behaviour for {f}={profile[f]}"
                        + (
                            ""
                            if variants
                            else " among those of table 5.2 (thesis = true): set [behaviours] variants = true to use the others"
                        ),
                        file=self.library.path,
                    )
                candidates += found
            chosen = gbs(candidates, rng)
            if not covers(chosen, candidates):
                raise UserError(
                    f"no compatible blend of behaviours for task {task} with "
                    + ", ".join(f"{f}={profile[f]}" for f in features),
                    file=self.library.path,
                )
            selection[task] = chosen
        return selection

    def describe_lines(self) -> list[str]:
        cfg = self.scenario
        variants = len(self.library.behaviours) - sum(b.thesis for b in self.library.behaviours)
        return [
            f"{self.path}: ok — {cfg.session.title}",
            f"  behaviours: {self.library.path} ({len(self.library.behaviours)} behaviours, "
            f"{variants} beyond table 5.2, {'used' if cfg.behaviours.variants else 'not used'}; "
            f"pinned: {', '.join(cfg.behaviours.pinned) or 'none'})",
            f"  profile: {cfg.profile.default} (blind: {str(cfg.profile.blind).lower()}); "
            f"familiar person on the {cfg.people.familiar_side}",
            f"  training codings: {str(cfg.training.codings).lower()}, feedback {cfg.training.feedback}",
        ]


def read_receiver(path: Path, raw: dict[str, Any]) -> LoadedReceiverScenario:
    """The file's content, validated, with its behaviour library; every profile must be showable."""
    scenario = _with_familiar_side(validate(ReceiverScenario, raw, path), raw, path)
    behaviours_path = (path.parent / scenario.behaviours.file).resolve() if scenario.behaviours.file else None
    if behaviours_path is not None and not behaviours_path.is_file():
        raise UserError(
            f"behaviour file not found: {scenario.behaviours.file} (resolved to {behaviours_path})",
            file=path,
            where="behaviours.file",
        )
    library = load_behaviours(behaviours_path)
    for i, pinned in enumerate(scenario.behaviours.pinned):
        if pinned not in library.ids:
            raise UserError(
                f"no behaviour {pinned!r} in {library.path.name}", file=path, where=f"behaviours.pinned[{i}]"
            )
    loaded = LoadedReceiverScenario(scenario, path, library)
    loaded.vocabulary()  # refused at load time, whatever the robot: `validate` catches what NAOqi would refuse
    _check_every_blend(loaded, path)
    return loaded


def _with_familiar_side(scenario: ReceiverScenario, raw: dict[str, Any], path: Path) -> ReceiverScenario:
    """Mirror the default people places for a familiar person on the right; refuse contradictions."""
    cal = scenario.calibration
    given = set((raw.get("calibration") or {}).keys()) & {"familiar", "therapist"}
    left = scenario.people.familiar_side == "left"
    if not given and not left:
        mirrored = cal.model_copy(update={"familiar": cal.therapist, "therapist": cal.familiar})
        return scenario.model_copy(update={"calibration": mirrored})
    familiar_left = cal.familiar.yaw > 0
    if familiar_left != left:
        raise UserError(
            f"calibration.familiar.yaw is {cal.familiar.yaw:g}° (to the robot's "
            f"{'left' if familiar_left else 'right'}) but people.familiar_side is "
            f"{scenario.people.familiar_side!r}",
            file=path,
            where="people.familiar_side",
        )
    if (cal.therapist.yaw > 0) == left:
        raise UserError(
            "the therapist must sit on the other side from the familiar person (voices are told apart by their side)",
            file=path,
            where="calibration.therapist.yaw",
        )
    return scenario


def _check_every_blend(program: LoadedReceiverScenario, path: Path) -> None:
    """Every profile must be showable: each task needs a fully compatible selection."""
    for lang in VALUES:
        for pnt in VALUES:  # every SNACK blend; NAME and JATT's values come along
            profile = {"RNA": lang, "RJA": pnt, "LANG": lang, "PNT": pnt}
            try:
                program.select(profile)
            except UserError as exc:
                raise UserError(
                    exc.problem + " (check channels and pinned behaviours)", file=path, where="behaviours"
                ) from None
