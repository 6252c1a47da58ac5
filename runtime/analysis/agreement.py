"""Inter-rater agreement between the wizard and the independent coder (thesis §2.4.1): Cohen's κ.

§2.4.1: per task instance, each rater's value is the index in the action sequence (the trial) at
which the success occurred, 5 when there was none; when the wizard had a success the coder did
not code, the coder's value is 0. The coder's value for an instance is the trial of their first
`/coder` success tap attributed to it (runtime/session/coder.py says how taps are attributed).
Instances the wizard skipped are left out (nobody coded a response there).

The same for the imitation codes (1 satisfactory, 2 below average, 3 poor): per imitation prompt,
the wizard's code against the coder's first imitation tap attributed to that part; a prompt one
of them did not code has the value 0 on that side (our choice, docs/web-panels.md).

κ = (p_o − p_e) / (1 − p_e), p_o the observed agreement, p_e the chance agreement from the two
raters' marginals; undefined (None) when p_e = 1 (both raters gave one and the same value always).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from runtime.core.events import CODER, NO_SUCCESS, STORY, TASK_INSTANCE, Event

NOT_CODED = 0  # the coder's value when the wizard had a success they did not code (§2.4.1)


@dataclass(frozen=True)
class Agreement:
    """Cohen's κ over (wizard, coder) pairs, with what it is made of."""

    pairs: tuple[tuple[int, int], ...]

    @property
    def n(self) -> int:
        return len(self.pairs)

    @property
    def labels(self) -> list[int]:
        return sorted({v for pair in self.pairs for v in pair})

    @property
    def observed(self) -> float | None:
        return sum(w == c for w, c in self.pairs) / self.n if self.n else None

    @property
    def chance(self) -> float | None:
        if not self.n:
            return None
        wizard, coder = Counter(w for w, _ in self.pairs), Counter(c for _, c in self.pairs)
        return sum(wizard[v] * coder[v] for v in self.labels) / (self.n * self.n)

    @property
    def kappa(self) -> float | None:
        observed, chance = self.observed, self.chance
        if observed is None or chance is None or chance >= 1.0:
            return None
        return (observed - chance) / (1.0 - chance)

    def confusion(self) -> list[list[int]]:
        """Rows: the wizard's value, columns: the coder's, both in `labels` order."""
        counts = Counter(self.pairs)
        return [[counts[(w, c)] for c in self.labels] for w in self.labels]

    def as_dict(self) -> dict[str, Any]:
        return {
            "kappa": self.kappa,
            "n": self.n,
            "observed": self.observed,
            "chance": self.chance,
            "labels": self.labels,
            "confusion": self.confusion(),
        }

    def lines(self, title: str) -> list[str]:
        if not self.n:
            return [f"{title}: no pairs"]
        kappa = "undefined (one value only)" if self.kappa is None else f"{self.kappa:.3f}"
        assert self.observed is not None and self.chance is not None
        lines = [
            f"{title}: κ = {kappa}, n = {self.n}, observed {self.observed:.3f}, chance {self.chance:.3f}",
            "  wizard \\ coder " + " ".join(f"{v:>4}" for v in self.labels),
        ]
        lines += [
            f"  {w:>14} " + " ".join(f"{k:>4}" for k in row)
            for w, row in zip(self.labels, self.confusion(), strict=True)
        ]
        return lines


def _key(data: dict[str, Any]) -> tuple[str, str, int]:
    return str(data["task"]), str(data["phase"]), int(data["index"])


def success_pairs(events: Iterable[Event]) -> list[tuple[int, int]]:
    """Per task instance (not skipped), (the wizard's success trial or 5, the coder's)."""
    events = list(events)
    coded: dict[tuple[str, str, int], int] = {}
    for event in events:
        data = event.data
        if event.topic == CODER and data["action"] == "success" and data["attributed"] != "none":
            coded.setdefault(_key(data), int(data["trial"]))
    pairs: list[tuple[int, int]] = []
    for event in events:
        data = event.data
        if event.topic != TASK_INSTANCE or data.get("skipped"):
            continue
        wizard = data["success_trial"] or NO_SUCCESS
        coder = coded.get(_key(data), NOT_CODED if data["success_trial"] else NO_SUCCESS)
        pairs.append((int(wizard), coder))
    return pairs


def imitation_pairs(events: Iterable[Event]) -> list[tuple[int, int]]:
    """Per imitation prompt, (the wizard's code, the coder's), 0 for a side that did not code it."""
    events = list(events)
    coded: dict[str, int] = {}
    for event in events:
        data = event.data
        if event.topic == CODER and data["action"] == "imitation" and data["attributed"] != "none":
            coded.setdefault(str(data["part"]), int(data["value"]))
    return [
        (int(e.data.get("coding") or NOT_CODED), coded.get(str(e.data["part"]), NOT_CODED))
        for e in events
        if e.topic == STORY and e.data["kind"] == "imitation" and "coding" in e.data
    ]


def has_coder(events: Sequence[Event]) -> bool:
    return any(e.topic == CODER for e in events)


def agreement_report(events: Sequence[Event]) -> dict[str, Agreement]:
    """The two agreements of one log (or of several logs' events taken together)."""
    return {"success": Agreement(tuple(success_pairs(events))), "imitation": Agreement(tuple(imitation_pairs(events)))}


def combined(agreements: Iterable[Agreement]) -> Agreement:
    """One agreement over the pairs of several logs (each log's pairs made on its own)."""
    return Agreement(tuple(pair for agreement in agreements for pair in agreement.pairs))
