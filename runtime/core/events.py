"""Events: everything that happens in a session is an `Event` on a topic.

An event carries the session-clock time `t` (seconds since the session started, monotonic), a
sequence number given by the bus, the topic and a JSON-serialisable payload. The topics and
their JSON schemas below are the log contract: the MCAP recorder writes one channel per topic
with its schema, and analysis, replay and rerun read them back.
"""

from __future__ import annotations

from typing import Any, NamedTuple

SCHEMA_PREFIX = "nao_session"  # a topic's schema is named SCHEMA_PREFIX + the topic with dots: nao_session.session

# --- topics -------------------------------------------------------------------------------
SESSION = "/session"  # start, pause, resume, abort, end, link problems
PHASE = "/phase"  # greeting, assessment, theme, main, farewell
STORY = "/story"  # narration segments, questions, imitation prompts
TASK_TRIAL = "/task/trial"  # one per executed (or aborted) trial
TASK_INSTANCE = "/task/instance"  # one per finished task instance
TASK_PROGRESS = "/task/progress"  # trial started, action done, trial ended (drives console and simulated child)
TASK_BELIEF = "/task/belief"  # mode adaptive: the belief about the child after each trial outcome, and the re-plan
PROFILE = "/profile"  # the assessed profile after assessment; again with IMIT once the imitation prompts are coded
WIZARD = "/wizard"  # every wizard input, accepted or not
WIZARD_PROMPT = "/wizard/prompt"  # what the session waits for from the wizard (name answer, coding, confirmation)
CODER = "/coder"  # the independent coder's taps (never drive the robot), attributed to a trial or imitation
ROBOT_COMMAND = "/robot/command"  # every command sent to the robot
ROBOT_EVENT = "/robot/event"  # completion, perception, link state
SCREEN_COMMAND = "/screen/command"
SCREEN_EVENT = "/screen/event"
RECEIVER = "/receiver"  # receiver-task decisions (robot as a simulated child)
TRAINING = "/training"  # trainee codings and their accuracy

_NUM = {"type": "number"}
_STR = {"type": "string"}
_NULLABLE_INT = {"type": ["integer", "null"]}
_LEVELS = {"type": "array", "items": {"type": "integer", "minimum": 1}}


def _obj(required: dict[str, Any], **optional: Any) -> dict[str, Any]:
    props = dict(required)
    props.update(optional)
    return {"type": "object", "properties": props, "required": sorted(required), "additionalProperties": True}


# The provider session's two tasks (thesis ch. 2) and the child feature each one assesses.
TASKS: tuple[str, ...] = ("JATT", "NAME")
FEATURE_OF_TASK: dict[str, str] = {"JATT": "RJA", "NAME": "RNA"}
# Trials in one task instance (the horizon T): the study has 4; beyond 50 is a mistake (scenarios, `plan`).
MAX_HORIZON = 50
# The level logged for an assessment instance without any success (a profile sample, thesis §2.1.4).
NO_SUCCESS = 5


def model_profile(feature: int) -> int:
    """The child-profile predictor of eq. 3.14 for an assessed feature: the feature clipped to 1..4.

    The one rule for an assessed 5 (`NO_SUCCESS` in every assessment instance, §2.1.4), used alike
    by the planner (mode Optimal) and by `fit`: §3.5.2 categorises the child's response into "one
    of four discrete levels 1–4", so 5 is the least responsive of them, 4 (Therapy mode does the
    same: f ≥ 4 gives ⟨4, 4, 4, 4⟩). Here, not in `runtime.planning`, so that readers of logs
    need not import numpy.
    """
    return min(max(feature, 1), NO_SUCCESS - 1)


TASK_KEYS = {
    "task": {"enum": list(TASKS)},
    "phase": {"enum": ["assessment", "main"]},
    "index": {"type": "integer", "minimum": 1},
}

SCHEMAS: dict[str, dict[str, Any]] = {
    SESSION: _obj(
        {
            "kind": {
                "enum": [
                    "start",
                    "pause",
                    "resume",
                    "abort",
                    "end",
                    "link_lost",
                    "link_restored",
                    "error",
                    "warning",
                    "screen_lost",
                    "screen_restored",
                    "customisation",
                ]
            }
        },
        reason=_STR,
    ),
    PHASE: _obj({"phase": _STR}, mode=_STR),
    STORY: _obj(
        {"part": _STR, "kind": {"enum": ["narration", "question", "imitation", "greeting", "farewell"]}}, text=_STR
    ),
    TASK_TRIAL: _obj(
        {
            **TASK_KEYS,
            "trial": {"type": "integer", "minimum": 1},
            "level": {"type": "integer", "minimum": 1},
            "outcome": {"enum": ["success", "timeout", "aborted"]},
            "t_start": _NUM,
            "t_end": _NUM,
        },
        mode=_STR,
        screen=_STR,
        action_done=_NUM,
        success_at=_NUM,
    ),
    TASK_INSTANCE: _obj(
        {
            **TASK_KEYS,
            "mode": {"enum": ["assess", "therapy", "explore", "optimal", "adaptive"]},
            "screen": {"enum": ["left", "right"]},
            "plan": _LEVELS,
            "executed": _LEVELS,
            "success_trial": _NULLABLE_INT,
            "success_level": _NULLABLE_INT,
        },
        skipped={"type": "boolean"},
    ),
    TASK_PROGRESS: _obj(
        {**TASK_KEYS, "kind": {"enum": ["instance_started", "trial_started", "action_done", "trial_ended", "paused"]}},
        trial={"type": "integer"},
        level={"type": "integer"},
        deadline=_NUM,
    ),
    # After every trial outcome of a task, in a session with mode adaptive (whatever the instance's
    # mode: every outcome is evidence): the posterior's mean and standard deviation of the child's
    # profile θ and action weight b, the predictive success probability p of each level, and for
    # an adaptive instance with trials left the re-planned rest of its sequence (`plan`).
    TASK_BELIEF: _obj(
        {
            **TASK_KEYS,
            "trial": {"type": "integer", "minimum": 1},
            "level": {"type": "integer", "minimum": 1},
            "outcome": {"enum": ["success", "timeout"]},
            "observations": {"type": "integer", "minimum": 1},
            "profile_mean": _NUM,
            "profile_sd": _NUM,
            "action_weight_mean": _NUM,
            "action_weight_sd": _NUM,
            "p": {"type": "array", "items": _NUM},
        },
        mode=_STR,
        plan=_LEVELS,
    ),
    WIZARD_PROMPT: _obj({"kind": _STR}),
    PROFILE: _obj(
        {"RJA": {"type": "integer"}, "RNA": {"type": "integer"}, "samples": {"type": "object"}},
        IMIT=_NULLABLE_INT,  # eq. 2.1 over the coded imitation prompts (§2.4.2); null: none coded
        imitation=_obj({"prompts": {"type": "integer"}, "given": {"type": "integer"}, "coded": {"type": "integer"}}),
    ),
    WIZARD: _obj({"action": _STR, "accepted": {"type": "boolean"}}, key=_STR, source=_STR, reason=_STR),
    # attributed: running (the trial or imitation prompt of that moment), grace (one that ended at
    # most the scenario's `[timing] coder_grace_s` before: `late_s` after its end), none (nothing to
    # code then). A success names the task instance and trial; an imitation code names the part.
    CODER: _obj(
        {"action": {"enum": ["success", "imitation"]}, "attributed": {"enum": ["running", "grace", "none"]}},
        value={"type": "integer", "minimum": 1, "maximum": 3},
        task={"enum": list(TASKS)},
        phase={"enum": ["assessment", "main"]},
        index={"type": "integer", "minimum": 1},
        trial={"type": "integer", "minimum": 1},
        part=_STR,
        imitation=_STR,
        late_s=_NUM,
        page=_STR,
    ),
    ROBOT_COMMAND: _obj({"op": _STR, "id": {"type": "integer"}}, args={"type": "object"}),
    # kind: done | interrupted | failed | cancelled | unconfirmed (a stop the robot did not confirm:
    # link down, no answer, cancelled first; `reason` says which) for a command `id`; touch | word |
    # sound | link_lost | link_restored | warning from the backend.
    ROBOT_EVENT: _obj({"kind": _STR}, op=_STR, id={"type": "integer"}, reason=_STR),
    SCREEN_COMMAND: _obj(
        {"screen": {"enum": ["left", "right"]}, "op": _STR, "id": {"type": "integer"}}, args={"type": "object"}
    ),
    SCREEN_EVENT: _obj({"screen": {"enum": ["left", "right"]}, "kind": _STR}, presented_at=_NUM, latency_ms=_NUM),
    RECEIVER: _obj({"kind": _STR}),
    TRAINING: _obj({"kind": _STR}),
}


class Event(NamedTuple):
    """One thing that happened. `t` is on the session clock, in seconds.

    Immutable like a frozen dataclass, and made in a third of its time (a tuple built in C against
    five `object.__setattr__` calls): a simulated session publishes about 1,200 of them."""

    topic: str
    t: float
    data: dict[str, Any]
    seq: int = 0
    wall: float = 0.0  # seconds since the epoch when it happened (for the wall-clock timeline)
