"""What the robot perceives and how it decides (thesis §5.2.4): perception events recognised as
the therapist's actions of table 5.1, and the task episodes that say when a behaviour responds.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from behaviours.receiver_behaviours import ACTIONS, ReceiverBehaviour
from runtime.receiver.scenario import LoadedReceiverScenario, normalise_phrase


@dataclass(frozen=True)
class Perceived:
    action: str  # a key of behaviours.receiver_behaviours.ACTIONS
    task: str
    level: int
    speaker: str | None = None  # familiar | therapist (voices)
    azimuth: float | None = None
    text: str | None = None


class Recogniser:
    """Turns robot perception events into the therapist's actions of table 5.1."""

    def __init__(self, program: LoadedReceiverScenario) -> None:
        cfg = program.scenario
        self._perception = cfg.perception
        self._familiar_left = cfg.people.familiar_side == "left"
        self._dead_zone = cfg.people.side_dead_zone_deg
        self._phrases = {
            normalise_phrase(p): action for action, phrases in cfg.phrases.by_action().items() for p in phrases
        }
        self._people = {"familiar person": cfg.calibration.familiar.yaw, "therapist": cfg.calibration.therapist.yaw}

    def speaker(self, azimuth: float | None) -> str:
        """familiar or therapist, from the voice's side; unclear sides count as the therapist."""
        if azimuth is None or abs(azimuth) <= self._dead_zone:
            return "therapist"
        return "familiar" if (azimuth > 0) == self._familiar_left else "therapist"

    def recognise(self, data: dict[str, Any]) -> tuple[Perceived | None, str]:
        kind = data.get("kind")
        if kind == "touch":
            return self._perceived("touch", speaker="therapist"), ""
        if kind == "sound":
            energy = float(data.get("energy", 1.0))
            if energy < self._perception.object_min_energy:
                return None, f"sound too weak for the object (energy {energy:g})"
            located = float(data.get("azimuth_deg", 0.0))
            for person, yaw in self._people.items():
                if abs(located - yaw) <= self._perception.person_zone_deg:
                    return None, f"a voice from the {person}'s place ({located:g}°), not the object"
            return self._perceived("object_sound", azimuth=located), ""
        text = str(data.get("text", ""))
        confidence = float(data.get("confidence", 1.0))
        if confidence < self._perception.min_confidence:
            return None, f"speech recognised with low confidence ({confidence:g})"
        phrase = self._phrases.get(normalise_phrase(text))
        if phrase is None:
            return None, f"not a phrase of table 5.1: {text!r}"
        raw_azimuth = data.get("azimuth_deg")
        azimuth = float(raw_azimuth) if raw_azimuth is not None else None
        speaker = self.speaker(azimuth)
        action = {"name": f"name_{speaker}", "look": "look", "look_at_that": "look_at_that", "snack": "snack"}[phrase]
        return self._perceived(action, speaker=speaker, azimuth=azimuth, text=text), ""

    @staticmethod
    def _perceived(action: str, **kw: Any) -> Perceived:
        task, level = ACTIONS[action]
        return Perceived(action=action, task=task, level=level, **kw)


# --- deciding: task episodes -----------------------------------------------------------------------------------


@dataclass
class Decision:
    perceived: Perceived
    attempt: int
    behaviours: list[ReceiverBehaviour]
    reason: str = ""


@dataclass
class _Episode:
    counts: Counter[str] = field(default_factory=Counter)
    last_t: float = 0.0


class ReceiverBrain:
    """Which perceived actions the selected behaviours respond to (deterministic)."""

    def __init__(self, selection: dict[str, list[ReceiverBehaviour]], reset_after_s: float) -> None:
        self.selection = selection
        self.reset_after_s = reset_after_s
        self._episodes: dict[str, _Episode] = {}

    def decide(self, p: Perceived, t: float) -> Decision:
        for task in list(self._episodes):
            episode = self._episodes[task]
            if task != p.task or t - episode.last_t > self.reset_after_s:
                del self._episodes[task]
        episode = self._episodes.setdefault(p.task, _Episode())
        episode.counts[p.action] += 1
        episode.last_t = t
        responders: list[tuple[ReceiverBehaviour, int]] = []
        waiting: list[tuple[ReceiverBehaviour, int]] = []
        for behaviour in self.selection[p.task]:
            if p.action not in behaviour.triggers:
                continue
            attempts = sum(episode.counts[a] for a in behaviour.triggers)
            (responders if attempts >= behaviour.respond_at_attempt else waiting).append((behaviour, attempts))
        attempt = episode.counts[p.action]
        if responders:
            del self._episodes[p.task]
            return Decision(p, attempt, [b for b, _ in responders])
        return Decision(p, attempt, [], self._why_not(p, waiting))

    def _why_not(self, p: Perceived, waiting: list[tuple[ReceiverBehaviour, int]]) -> str:
        if waiting:
            behaviour, attempts = waiting[0]
            return f"{behaviour.id} responds at attempt {behaviour.respond_at_attempt} (this is {attempts})"
        ids = ", ".join(b.id for b in self.selection[p.task])
        return f"{ids} ignores {p.action.replace('_', ' ')}"
