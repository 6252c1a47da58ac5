"""Receiver scenarios (`kind = "receiver"`): the robot plays a child for therapist training.

A receiver scenario says who sits where (the familiar person's side, the calibration), which
phrases the robot understands (table 5.1), which profile(s) the robot gets by default, whether
the trainee must stay blind to them, how trainee codings are fed back, and which behaviour file
to use. `load_receiver()` validates all of it — including that every LANG×PNT combination has
a compatible blend of behaviours — and returns a `ReceiverProgram`, the object
`runtime.session.run` runs (the `Program` protocol).

Profiles (`--profile`, or the scenario's `[profile] default`):
  RNA=1,RJA=2,LANG=0,PNT=3          one robot (all four features, each 0–3)
  RNA=0,...;RNA=3,...               several robots, one after the other
  random                            one robot, each feature uniform on 0–3 (from the seed)
  customisations                    four robots, randomly permuted, that together show every
                                    one of the 16 behaviours once (thesis §5.2.6)
  sampled:MODEL.json[,total=A-B]    one robot sampled by DB-MMS from a fitted model (issue 9)
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, field_validator, model_validator

from behaviours.receiver_behaviours import FEATURES, TASK_FEATURES, VALUES, BehaviourLibrary, load_behaviours
from runtime.core.errors import UserError
from runtime.adossim.gbs import covers, gbs
from runtime.provider.scenario import Calibration, ScenarioFile
from runtime.core.validation import Strict, read_toml, validate

if TYPE_CHECKING:
    import numpy as np

    from runtime.receiver.runner import ReceiverRunner
    from runtime.session.run import SessionParts

Profile = dict[str, int]


def normalise_phrase(text: str) -> str:
    """What speech recognition gives, compared loosely: lower case, no punctuation, single spaces."""
    return " ".join(re.sub(r"[^\w\s]", " ", text.lower()).split())


class SessionSection(Strict):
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
    def _distinct(self) -> "Phrases":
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


class SimulatedTrainee(Strict):
    accuracy: float = Field(default=0.75, ge=0, le=1)
    coding_delay_s: float = Field(default=2.0, ge=0, le=60)
    action_gap_s: float = Field(default=6.0, gt=0, le=60)
    repetitions: int = Field(default=2, ge=1, le=5)


class BehavioursSection(Strict):
    file: str | None = Field(default=None, description="behaviour file, relative to the scenario")
    pinned: list[str] = Field(default_factory=list)


class ReceiverScenario(Strict):
    kind: Literal["receiver"]
    session: SessionSection
    profile: ProfileSection = ProfileSection()
    people: People = People()
    perception: Perception = Perception()
    phrases: Phrases = Phrases()
    snacks: Snacks = Snacks()
    training: Training = Training()
    simulated_trainee: SimulatedTrainee = SimulatedTrainee()
    behaviours: BehavioursSection = BehavioursSection()
    calibration: Calibration = Calibration()


# --- profiles ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ProfileSpec:
    kind: Literal["fixed", "random", "customisations", "sampled"]
    text: str
    profiles: tuple[tuple[tuple[str, int], ...], ...] = ()
    model: Path | None = None
    total: tuple[int, int] | None = None


@dataclass(frozen=True)
class ReceiverProfile:
    values: Profile
    source: str                              # fixed | random | customisations | sampled
    details: dict[str, Any] = field(default_factory=dict)

    def text(self) -> str:
        return ",".join(f"{f}={self.values[f]}" for f in FEATURES)


def parse_profile_spec(text: str, *, where: str = "--profile") -> ProfileSpec:
    spec = text.strip()
    if spec in ("random", "customisations"):
        return ProfileSpec(kind=spec, text=spec)  # type: ignore[arg-type]
    if spec.startswith("sampled:"):
        from runtime.adossim.dbmms import parse_sampled_profile

        try:
            model, total = parse_sampled_profile(spec)
        except UserError as exc:
            raise UserError(exc.problem, where=where) from None
        return ProfileSpec(kind="sampled", text=spec, model=model, total=total)
    profiles = tuple(tuple(sorted(_fixed_profile(part, where).items())) for part in spec.split(";") if part.strip())
    if not profiles:
        raise UserError("expected RNA=v,RJA=v,LANG=v,PNT=v, random, customisations or sampled:MODEL.json", where=where)
    return ProfileSpec(kind="fixed", text=spec, profiles=profiles)


def _fixed_profile(text: str, where: str) -> Profile:
    values: Profile = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        feature, sep, value = item.partition("=")
        feature = feature.strip().upper()
        if not sep or feature not in FEATURES:
            raise UserError(f"expected FEATURE=VALUE items with FEATURE in {', '.join(FEATURES)}, got {item!r} "
                            "(or: random, customisations, sampled:MODEL.json)", where=where)
        if feature in values:
            raise UserError(f"{feature} is given twice", where=where)
        if value.strip() not in ("0", "1", "2", "3"):
            raise UserError(f"the value of {feature} must be 0, 1, 2 or 3, got {value.strip()!r}", where=where)
        values[feature] = int(value)
    missing = [f for f in FEATURES if f not in values]
    if missing:
        raise UserError(f"missing {', '.join(missing)} (example: RNA=1,RJA=2,LANG=0,PNT=3)", where=where)
    return values


def customisations(rng: "np.random.Generator", *, same_lang_and_pnt: bool = False) -> list[Profile]:
    """Four profiles that together show each feature's four values once (thesis §5.2.6)."""
    columns = {f: [int(v) for v in rng.permutation(len(VALUES))] for f in FEATURES}
    if same_lang_and_pnt:
        columns["PNT"] = list(columns["LANG"])
    return [{f: columns[f][i] for f in FEATURES} for i in range(len(VALUES))]


def resolve_profiles(spec: ProfileSpec, scenario: ReceiverScenario, rng: "np.random.Generator") -> list[ReceiverProfile]:
    if spec.kind == "fixed":
        return [ReceiverProfile(dict(p), "fixed") for p in spec.profiles]
    if spec.kind == "random":
        return [ReceiverProfile({f: int(rng.integers(0, 4)) for f in FEATURES}, "random")]
    if spec.kind == "customisations":
        return [ReceiverProfile(p, "customisations")
                for p in customisations(rng, same_lang_and_pnt=scenario.profile.same_lang_and_pnt)]
    return [sample_profile(spec, int(rng.integers(0, 2**32)))]


def sample_profile(spec: ProfileSpec, seed: int) -> ReceiverProfile:
    from runtime.adossim.dbmms import format_receiver_profile, receiver_profile_from_sample

    assert spec.model is not None
    sampled = receiver_profile_from_sample(spec.model, spec.total, seed)
    details = {k: v for k, v in sampled.items() if k not in FEATURES}
    details["text"] = format_receiver_profile(sampled)
    return ReceiverProfile({f: int(sampled[f]) for f in FEATURES}, "sampled", details)


# --- the loaded program ---------------------------------------------------------------------------------

class ReceiverProgram(ScenarioFile):
    """A loaded receiver scenario (implements runtime.session.run's `Program` protocol)."""

    kind = "receiver"

    def __init__(self, scenario: ReceiverScenario, path: Path, library: BehaviourLibrary) -> None:
        self.scenario = scenario
        self.path = path
        self.library = library

    def attachments(self) -> dict[str, Path]:
        return {"scenario": self.path, "behaviours": self.library.path}

    def clip_durations(self) -> dict[str, float]:
        return {}

    def build_runner(self, parts: "SessionParts") -> "ReceiverRunner":
        from runtime.receiver.runner import ReceiverRunner

        return ReceiverRunner(self, parts)

    def places(self) -> dict[str, tuple[float, float]]:
        cal = self.scenario.calibration
        named = {name: (float(p.yaw), float(p.pitch)) for name, p in cal}
        return {"front": (0.0, 0.0), **named}

    def select(self, profile: Profile, rng: "np.random.Generator | None" = None) -> dict[str, list[Any]]:
        """GBS per task: the compatible behaviours this profile shows in NAME, JATT and SNACK."""
        pinned = self.scenario.behaviours.pinned
        selection: dict[str, list[Any]] = {}
        for task, features in TASK_FEATURES.items():
            candidates = [b for f in features for b in self.library.candidates(f, profile[f], pinned)]
            chosen = gbs(candidates, rng)
            if not covers(chosen, candidates):
                raise UserError(f"no compatible blend of behaviours for task {task} with "
                                + ", ".join(f"{f}={profile[f]}" for f in features), file=self.library.path)
            selection[task] = chosen
        return selection

    def describe_lines(self) -> list[str]:
        cfg = self.scenario
        variants = len(self.library.behaviours) - sum(b.thesis for b in self.library.behaviours)
        return [f"{self.path}: ok — {cfg.session.title}",
                f"  behaviours: {self.library.path} ({len(self.library.behaviours)} behaviours, "
                f"{variants} beyond table 5.2; pinned: {', '.join(cfg.behaviours.pinned) or 'none'})",
                f"  profile: {cfg.profile.default} (blind: {str(cfg.profile.blind).lower()}); "
                f"familiar person on the {cfg.people.familiar_side}",
                f"  training codings: {str(cfg.training.codings).lower()}, feedback {cfg.training.feedback}"]


def load_receiver(path: Path, raw: dict[str, Any] | None = None) -> ReceiverProgram:
    path = Path(path)
    raw = read_toml(path) if raw is None else raw
    scenario = _with_familiar_side(validate(ReceiverScenario, raw, path), raw, path)
    behaviours_path = (path.parent / scenario.behaviours.file).resolve() if scenario.behaviours.file else None
    if behaviours_path is not None and not behaviours_path.is_file():
        raise UserError(f"behaviour file not found: {scenario.behaviours.file} (resolved to {behaviours_path})",
                        file=path, where="behaviours.file")
    library = load_behaviours(behaviours_path)
    for i, pinned in enumerate(scenario.behaviours.pinned):
        if pinned not in library.ids:
            raise UserError(f"no behaviour {pinned!r} in {library.path.name}", file=path, where=f"behaviours.pinned[{i}]")
    program = ReceiverProgram(scenario, path, library)
    _check_phrases(program)
    _check_every_blend(program, path)
    return program


def _check_phrases(program: ReceiverProgram) -> None:
    """The `[phrases]` as the NAOqi speech recogniser would get them: refused at load time with the
    very check the NAOqi backend runs (`naoqi_robot.scenario_vocabulary`), whatever the robot, so
    `validate` and a fake-robot run catch what a NAO session would refuse."""
    from runtime.robots.naoqi import scenario_vocabulary   # no qi there: libqi is imported on connecting

    scenario_vocabulary(program)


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
        raise UserError(f"calibration.familiar.yaw is {cal.familiar.yaw:g}° (to the robot's "
                        f"{'left' if familiar_left else 'right'}) but people.familiar_side is "
                        f"{scenario.people.familiar_side!r}", file=path, where="people.familiar_side")
    if (cal.therapist.yaw > 0) == left:
        raise UserError("the therapist must sit on the other side from the familiar person "
                        "(voices are told apart by their side)", file=path, where="calibration.therapist.yaw")
    return scenario


def _check_every_blend(program: ReceiverProgram, path: Path) -> None:
    """Every profile must be showable: each task needs a fully compatible selection."""
    for lang in VALUES:
        for pnt in VALUES:  # every SNACK blend; NAME and JATT's values come along
            profile = {"RNA": lang, "RJA": pnt, "LANG": lang, "PNT": pnt}
            try:
                program.select(profile)
            except UserError as exc:
                raise UserError(exc.problem + " (check channels and pinned behaviours)", file=path,
                                where="behaviours") from None


# --- command-line options (runtime.cli.session_commands calls this) ---------------------------------------------

def profile_spec_for(program: ReceiverProgram, option: str | None) -> ProfileSpec:
    """The --profile spec, or the scenario's default (a sampled model path relative to the scenario)."""
    if option:
        return parse_profile_spec(option)
    spec = parse_profile_spec(program.scenario.profile.default, where="profile.default")
    if spec.kind == "sampled" and spec.model is not None and not spec.model.is_absolute():
        spec = ProfileSpec(kind="sampled", text=spec.text, model=(program.path.parent / spec.model).resolve(),
                           total=spec.total)
    return spec


def receiver_session_options(program: Any, args: Any) -> dict[str, Any]:
    """Check `--profile` and `--perception-script` before the session starts (errors exit 2)."""
    profile = getattr(args, "profile", None)
    script = getattr(args, "perception_script", None)
    if profile is not None and not str(profile).strip():
        raise UserError("is empty: give RNA=v,RJA=v,LANG=v,PNT=v, random, customisations or sampled:MODEL.json, "
                        "or leave --profile out for the scenario's default", where="--profile")
    if getattr(program, "kind", "storytelling") != "receiver":
        if profile or script:
            raise UserError("only receiver scenarios (kind = \"receiver\") take this option",
                            where="--profile" if profile else "--perception-script")
        return {}
    spec = profile_spec_for(program, profile)
    if spec.kind == "sampled":
        if spec.model is None or not spec.model.is_file():
            raise UserError(f"model file not found: {spec.model}", where="--profile")
        sample_profile(spec, seed=0)  # a dry run: a bad model or an unreachable total fails here, not mid-session
    if script is not None:
        from runtime.receiver.runner import load_perception_script

        load_perception_script(script)
        robot = str(getattr(args, "robot", "fake"))
        if robot != "fake" and not robot.startswith("fake+"):
            raise UserError("a perception script feeds the fake robot: use --robot fake or fake+tcp://HOST:PORT",
                            where="--perception-script")
    return {"profile": profile, "perception_script": script}
