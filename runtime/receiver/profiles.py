"""The robot's simulated-child profiles (thesis §5.2.6): the four features RNA, RJA, LANG, PNT, 0–3.

`--profile` (or the scenario's `[profile] default`) names them:
  RNA=1,RJA=2,LANG=0,PNT=3          one robot (all four features, each 0–3)
  RNA=0,...;RNA=3,...               several robots, one after the other
  random                            one robot, each feature uniform on 0–3 (from the seed)
  customisations                    four robots, randomly permuted, that together show every
                                    one of the 16 behaviours once (thesis §5.2.6)
  sampled:MODEL.json[,total=A-B]    one robot sampled by DB-MMS from a fitted model
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from behaviours.receiver_behaviours import FEATURES, VALUES
from runtime.core.errors import UserError

if TYPE_CHECKING:
    import numpy as np

Profile = dict[str, int]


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
    source: str  # fixed | random | customisations | sampled
    details: dict[str, Any] = field(default_factory=dict)

    def text(self) -> str:
        return ",".join(f"{f}={self.values[f]}" for f in FEATURES)


def parse_profile_spec(text: str, *, where: str = "--profile") -> ProfileSpec:
    spec = text.strip()
    if spec == "random":
        return ProfileSpec(kind="random", text=spec)
    if spec == "customisations":
        return ProfileSpec(kind="customisations", text=spec)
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
            raise UserError(
                f"expected FEATURE=VALUE items with FEATURE in {', '.join(FEATURES)}, got {item!r} "
                "(or: random, customisations, sampled:MODEL.json)",
                where=where,
            )
        if feature in values:
            raise UserError(f"{feature} is given twice", where=where)
        if value.strip() not in ("0", "1", "2", "3"):
            raise UserError(f"the value of {feature} must be 0, 1, 2 or 3, got {value.strip()!r}", where=where)
        values[feature] = int(value)
    missing = [f for f in FEATURES if f not in values]
    if missing:
        raise UserError(f"missing {', '.join(missing)} (example: RNA=1,RJA=2,LANG=0,PNT=3)", where=where)
    return values


def customisations(rng: np.random.Generator, *, same_lang_and_pnt: bool = False) -> list[Profile]:
    """Four profiles that together show each feature's four values once (thesis §5.2.6)."""
    columns = {f: [int(v) for v in rng.permutation(len(VALUES))] for f in FEATURES}
    if same_lang_and_pnt:
        columns["PNT"] = list(columns["LANG"])
    return [{f: columns[f][i] for f in FEATURES} for i in range(len(VALUES))]


def resolve_profiles(
    spec: ProfileSpec, rng: np.random.Generator, *, same_lang_and_pnt: bool = False
) -> list[ReceiverProfile]:
    if spec.kind == "fixed":
        return [ReceiverProfile(dict(p), "fixed") for p in spec.profiles]
    if spec.kind == "random":
        return [ReceiverProfile({f: int(rng.integers(0, 4)) for f in FEATURES}, "random")]
    if spec.kind == "customisations":
        return [ReceiverProfile(p, "customisations") for p in customisations(rng, same_lang_and_pnt=same_lang_and_pnt)]
    return [sample_profile(spec, int(rng.integers(0, 2**32)))]


def sample_profile(spec: ProfileSpec, seed: int) -> ReceiverProfile:
    from runtime.adossim.dbmms import format_receiver_profile, receiver_profile_from_sample

    assert spec.model is not None
    sampled = receiver_profile_from_sample(spec.model, spec.total, seed)
    details = {k: v for k, v in sampled.items() if k not in FEATURES}
    details["text"] = format_receiver_profile(sampled)
    return ReceiverProfile({f: int(sampled[f]) for f in FEATURES}, "sampled", details)


def profile_spec_for(default: str, folder: Path, option: str | None) -> ProfileSpec:
    """The --profile spec, or the scenario's `[profile] default` (a sampled model's path relative to
    the scenario's `folder`)."""
    if option:
        return parse_profile_spec(option)
    spec = parse_profile_spec(default, where="profile.default")
    if spec.kind == "sampled" and spec.model is not None and not spec.model.is_absolute():
        spec = ProfileSpec(kind="sampled", text=spec.text, model=(folder / spec.model).resolve(), total=spec.total)
    return spec
