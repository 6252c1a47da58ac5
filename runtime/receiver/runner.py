"""The receiver runner: the robot responds as a child with a chosen profile (thesis chapter 5).

Per robot customisation (one profile) the runner

1. selects the behaviours the profile shows in each task (GBS over behavioural channels,
   `ReceiverProgram.select`), the preferred snack and the random gaze shifts — once, so the
   same action always gives the same response;
2. idles: looks ahead and breathes (weight shifts);
3. perceives: every `/robot/event` of kind word/touch/sound (published by the session for each
   backend event) is *recognised* as an action of table 5.1 — phrases by speech recognition,
   the familiar person told from the therapist by the side the voice comes from, head touch,
   the object by its sound — and *decided* on: respond now, or ignore (logged on `/receiver`
   with the reason);
4. responds: the selected behaviours of that task run through the Robot facade (SNACK blends
   LANG and PNT at the same time), then the robot goes back to its idle;
5. ends when the perception script and the responses are done (scripted runs), when the
   simulated therapist has performed every task, or when the operator ends it (key e);
6. asks the trainee's codings (keys 0–3, one per feature) and logs their accuracy on
   `/training` (runtime.receiver.training).

Task episodes: the attempts of a task are counted from its first action; a response, an action
of another task or `perception.episode_reset_s` without an action of the task start a new count.

Robot link faults (docs/receiver.md, "When the robot link fails"): a lost link, or a robot command
failing with `RobotLinkError` (whichever comes first), pauses the session with the reason; the
response under way is logged `response_interrupted` with its reason, never `response_done`, and
the worker lives on. While paused, perceived actions are logged as ignored. Once the link is back
(the Robot facade has stopped the robot again) the operator resumes (the simulated operator in
simulated runs); the robot goes back to its idle and responds to the next actions. A cut
response is not replayed.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO, TypeVar

import numpy as np

from behaviours.receiver_behaviours import (
    FEATURES,
    ReceiverBehaviour,
    ResponseContext,
    draw_random_gazes,
    perform_blend,
)
from runtime.core.events import PHASE, RECEIVER, ROBOT_EVENT, SESSION, TRAINING, WIZARD, WIZARD_PROMPT, Event
from runtime.receiver.brain import Decision, ReceiverBrain, Recogniser
from runtime.receiver.profiles import ReceiverProfile, profile_spec_for, resolve_profiles
from runtime.receiver.scenario import LoadedReceiverScenario
from runtime.receiver.scripts import load_perception_script
from runtime.receiver.training import FEATURE_NAMES, SimulatedTrainee, TrainingLog, feedback_text
from runtime.robots.perception import PERCEPTION_KINDS
from runtime.robots.port import RobotLinkError
from runtime.session.contracts import Outcome, SessionParts
from runtime.session.wizard_control import (
    AbortConfirmation,
    Key,
    SimulatedOperator,
    common_input,
    input_record,
)

WIZARD_ACTIONS = ("code", "undo", "end", "skip", "pause", "resume", "abort", "confirm_abort", "cancel_abort", "mark")
POLL_S = 0.1
T = TypeVar("T")
# What the simulated therapist does in each task: the levels of table 5.1, lowest first.
THERAPIST_SCALES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("NAME", ("name_therapist", "name_familiar", "touch")),
    ("JATT", ("look", "look_at_that", "object_sound")),
    ("SNACK", ("snack",)),
)


# --- the runner ------------------------------------------------------------------------------------------------


@dataclass
class Customisation:
    index: int
    of: int
    profile: ReceiverProfile
    selection: dict[str, list[ReceiverBehaviour]]
    snack: str
    gazes: dict[str, list[tuple[float, float]]]
    brain: ReceiverBrain

    def record(self, blind: bool) -> dict[str, Any]:
        return {
            "kind": "customisation",
            "customisation": self.index,
            "of": self.of,
            "profile": self.profile.values,
            "source": self.profile.source,
            "details": _jsonable(self.profile.details),
            "selection": {task: [b.id for b in bs] for task, bs in self.selection.items()},
            "preferred_snack": self.snack,
            "random_gazes": self.gazes,
            "blind": blind,
        }


def _source(data: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in data.items() if k in ("kind", "text", "azimuth_deg", "sensor", "energy")}


def _jsonable(value: Any) -> Any:
    """numpy scalars and tuples (e.g. in a sampled profile's details) as plain JSON values."""
    return json.loads(json.dumps(value, default=lambda v: v.item() if hasattr(v, "item") else str(v)))


@dataclass
class _Response:
    decision: Decision
    t: float


class _Aborted(Exception):
    pass


class _CodingInputs:
    """Trainee key presses for one robot's codings; accepts no more than there are features to code."""

    def __init__(self, features: int) -> None:
        self.queue: asyncio.Queue[int | str] = asyncio.Queue()
        self.features = features
        self.slots = features  # features not coded yet, minus codes already queued

    def code(self, value: int) -> tuple[bool, str]:
        if self.slots <= 0:
            return False, "every feature is coded"
        self.slots -= 1
        self.queue.put_nowait(value)
        return True, ""

    def undo(self) -> tuple[bool, str]:
        if self.slots >= self.features:
            return False, "nothing to undo"
        self.slots += 1
        self.queue.put_nowait("undo")
        return True, ""


def receiver_keymap() -> tuple[Key, ...]:
    return (
        Key("e", "e", "end", "end this robot: the trainee codes what they saw", title="End robot"),
        *(Key(str(v), str(v), "code", f"coding: value {v}", v) for v in range(4)),
        Key("backspace", "BACKSPACE", "undo", "coding: go back one feature", title="Back"),
        Key("p", "p", "pause", "pause (the robot stops and ignores actions)"),
        Key("r", "r", "resume", "resume"),
        Key("a", "a", "abort", "abort the session (then y to confirm, n to cancel)"),
        Key("y", "y", "confirm_abort", "confirm the abort"),
        Key("n", "n", "cancel_abort", "cancel the abort"),
        Key("m", "m", "mark", "annotation mark in the log"),
    )


class ReceiverRunner:
    """Runs a receiver scenario (the `Runner` protocol of runtime.session.run)."""

    def __init__(self, program: LoadedReceiverScenario, parts: SessionParts) -> None:
        self.program = program
        self.cfg = program.scenario
        self.bus = parts.bus
        self.clock = parts.bus.clock
        self.robot = parts.robot
        self.rng: np.random.Generator = parts.rng
        self.options = parts.options
        self.spec = profile_spec_for(self.cfg.profile.default, program.path.parent, self.options.profile)
        script_path = self.options.perception_script
        self.script = load_perception_script(script_path) if script_path else None
        self.script_path = Path(script_path) if script_path else None
        self.recogniser = Recogniser(program)
        self.training = TrainingLog(self.bus)
        self.places = program.places()
        self.current: Customisation | None = None
        self.simulated = False
        self.link_up = True
        self.keymap = receiver_keymap()
        self.responses = 0
        self.profiles_seen: dict[int, dict[str, int]] = {}
        self._queue: asyncio.Queue[_Response] = asyncio.Queue()
        self._response_task: asyncio.Task[None] | None = None
        self._codings: _CodingInputs | None = None
        self._held_sound: tuple[dict[str, Any], float, asyncio.TimerHandle] | None = None
        self._end = asyncio.Event()
        self._stop = asyncio.Event()  # abort confirmed: leave now
        self._abort_confirmation = AbortConfirmation("press y to confirm, n to cancel", self._confirm_abort)
        self._paused = False
        self._pause_reason = ""
        self._resumed = asyncio.Event()  # set while not paused
        self._resumed.set()
        self._robot_task: asyncio.Task[bool] | None = None  # stand/idle of the session's own flow
        self._responding = False  # a robot's responses are being taken (its worker runs)
        self._last_activity = 0.0
        self._tasks: set[asyncio.Task[Any]] = set()
        self.bus.subscribe(self)
        if self.options.console and self.options.wizard in ("simulated", "web"):
            self.bus.subscribe(ReceiverConsole())

    # --- the session ----------------------------------------------------------------------------------
    async def run(self) -> Outcome:
        self.bus.publish(
            SESSION,
            {
                "kind": "start",
                "receiver": True,
                "profile_spec": self.spec.text,
                "perception_script": str(self.script_path) if self.script_path else None,
            },
        )
        if self.script is not None:
            self.bus.publish(RECEIVER, {"kind": "script", "path": str(self.script_path), "events": len(self.script)})
        try:
            await self._robot_step(lambda: self.robot.posture("Stand"))
            profiles = resolve_profiles(self.spec, self.rng, same_lang_and_pnt=self.cfg.profile.same_lang_and_pnt)
            for index, profile in enumerate(profiles, 1):
                await self._customisation(index, len(profiles), profile)
        except _Aborted:
            return "aborted"
        finally:
            await self._cancel_tasks()
            self._finish_training()
        return "finished"

    async def _customisation(self, index: int, of: int, profile: ReceiverProfile) -> None:
        self.current = self._prepare(index, of, profile)
        self.profiles_seen[index] = dict(profile.values)
        self._end.clear()
        started = self.bus.publish(RECEIVER, self.current.record(self.cfg.profile.blind)).t
        announcement = self._announcement(self.current)
        self.bus.publish(PHASE, {"phase": f"robot {index}"})
        self.bus.publish(SESSION, {"kind": "customisation", "reason": announcement})
        self.bus.publish(
            WIZARD_PROMPT,
            {
                "kind": "customisation",
                "customisation": index,
                "text": f"{announcement} — NAME, JATT, SNACK in any order; e = done",
            },
        )
        await self._robot_step(self._idle)
        worker = self._spawn(self._worker())
        self._responding = True
        # Script times count from the session's start for the first robot, from each later robot's start.
        driver = self._spawn(self._drive(0.0 if index == 1 else started))
        ended = self._spawn(self._end.wait())
        try:
            await self._until(driver, ended, worker)  # a worker that died of a bug ends the session
        finally:
            driver.cancel()
            ended.cancel()
            self._responding = False
            await self._wait_responses_or_stop(worker)
            self.current = None
        await self._settle()
        if self.cfg.training.codings:
            self.bus.publish(PHASE, {"phase": f"coding robot {index}"})
            await self._collect_codings(index, profile)

    def _prepare(self, index: int, of: int, profile: ReceiverProfile) -> Customisation:
        selection = self.program.select(profile.values, self.rng)
        preferred = self.cfg.snacks.preferred
        side = preferred if preferred != "random" else ("left" if self.rng.random() < 0.5 else "right")
        chosen = [b for bs in selection.values() for b in bs]
        return Customisation(
            index,
            of,
            profile,
            selection,
            f"snack_{side}",
            draw_random_gazes(chosen, self.rng),
            ReceiverBrain(selection, self.cfg.perception.episode_reset_s),
        )

    def _announcement(self, c: Customisation) -> str:
        head = f"robot {c.index} of {c.of}"
        if self.cfg.profile.blind:
            return f"{head} (profile hidden from the trainee; it is in the log)"
        shown = c.profile.details.get("text") or c.profile.text()
        return f"{head}: {shown}"

    async def _drive(self, script_start: float) -> None:
        """What happens during a customisation: the script, the simulated therapist, or the operator."""
        if self.script is not None:
            await self._play_script(script_start)
            await self._wait_quiet()
            self._end.set()
        elif self.simulated and self._can_inject():
            await self._simulated_therapist()
            self._end.set()
        else:
            await asyncio.Event().wait()  # until the operator presses e (or aborts)

    async def _until(self, *waits: asyncio.Future[Any]) -> None:
        """Wait for the first of `waits`; raise _Aborted if the operator confirms an abort first."""
        stop = self._spawn(self._stop.wait())
        try:
            done, _ = await asyncio.wait({*waits, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
        if self._stop.is_set():
            raise _Aborted
        for future in done:
            if not future.cancelled() and (error := future.exception()) is not None:
                raise error

    async def _until_resumed(self) -> None:
        """Return at once unless paused; else when the operator resumes (_Aborted on an abort)."""
        while self._paused:
            resumed = self._spawn(self._resumed.wait())
            try:
                await self._until(resumed)
            finally:
                resumed.cancel()

    def _start_robot_task(self, step: Callable[[], Awaitable[Any]]) -> asyncio.Task[bool]:
        """A robot step of the session's own flow (stand up, idle) as a task a pause cancels, so the
        robot does not go on to breathe while paused. True if it ran to its end; a link problem
        pauses the session (False)."""

        async def guarded() -> bool:
            try:
                await step()
                return True
            except RobotLinkError as exc:
                self.request_pause(f"robot link problem: {exc}")
                return False

        self._robot_task = self._spawn(guarded())
        return self._robot_task

    async def _robot_step(self, step: Callable[[], Awaitable[Any]]) -> None:
        """Run `step` when not paused; tried again after the resume if a pause or link problem cut it."""
        while True:
            await self._until_resumed()
            task = self._start_robot_task(step)
            await asyncio.wait({task})
            if not task.cancelled() and task.result() and not self._paused:
                return

    async def _settle(self) -> None:
        """Back to the idle after a robot, unless paused (the next robot's start waits for the resume)."""
        if not self._paused:
            await asyncio.wait({self._start_robot_task(self._idle)})

    async def _wait_responses_or_stop(self, worker: asyncio.Task[None]) -> None:
        """Let the response under way finish (unless aborting), then stop the worker."""
        if not self._stop.is_set():
            while self._response_task is not None and not self._stop.is_set():
                await self.clock.sleep(POLL_S)
        worker.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await worker
        while not self._queue.empty():
            self._queue.get_nowait()

    def _spawn(self, coro: Coroutine[Any, Any, T]) -> asyncio.Task[T]:
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _cancel_tasks(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    # --- idle and responses -------------------------------------------------------------------------------
    async def _idle(self, *, leds: bool = False) -> None:
        await self.robot.look_at("front")
        if leds:
            await self.robot.leds("on", color="white", duration_s=0.3)
        await self.robot.breathing(True)

    async def _worker(self) -> None:
        while True:
            response = await self._queue.get()
            if self._robot_task is not None:  # the idle after a resume first, then the response
                await asyncio.wait({self._robot_task})
            if self._paused:  # paused while waiting: the queue was cleared, drop it too
                continue
            self._response_task = asyncio.create_task(self._respond(response))
            try:
                await self._response_task
            except asyncio.CancelledError:
                if (task := asyncio.current_task()) is not None and task.cancelling():
                    self._response_task.cancel()
                    raise
            except RobotLinkError as exc:  # a command failed before (or without) a link_lost event
                self.request_pause(f"robot link problem: {exc}")
            finally:
                self._response_task = None
                self._last_activity = self.clock.now()

    async def _respond(self, response: _Response) -> None:
        assert self.current is not None
        decision, c = response.decision, self.current
        self.responses += 1
        number = self.responses
        info = {
            "response": number,
            "task": decision.perceived.task,
            "action": decision.perceived.action,
            "level": decision.perceived.level,
            "attempt": decision.attempt,
            "behaviours": [b.id for b in decision.behaviours],
            "values": {b.feature: b.value for b in decision.behaviours},
            "customisation": c.index,
            "perceived_at": response.t,
        }
        self.bus.publish(RECEIVER, {"kind": "response_started", **info})
        ctx = ResponseContext(
            robot=self.robot,
            sleep=self.clock.sleep,
            places=self.places,
            snack=c.snack,
            caller=decision.perceived.speaker,
            sound_azimuth=decision.perceived.azimuth,
            random_gazes=c.gazes,
            speech={"speed": self.cfg.session.speech_speed},
        )
        try:
            await self.robot.breathing(False)
            await perform_blend(decision.behaviours, ctx)
            await self._idle(leds=any(b.uses_leds for b in decision.behaviours))
        except asyncio.CancelledError:
            self._cut(info, self._cut_reason())
            raise
        except RobotLinkError as exc:
            self._cut(info, f"robot link problem: {exc}")
            raise
        self.bus.publish(RECEIVER, {"kind": "response_done", **info})

    def _cut_reason(self) -> str:
        if self._stop.is_set():
            return "session aborted"
        if self._paused:
            return f"paused: {self._pause_reason}"
        return "session ended"

    def _cut(self, info: dict[str, Any], reason: str) -> None:
        """Log a response that did not run to its end; on a fault, tell the operator it does not count."""
        self.bus.publish(RECEIVER, {"kind": "response_interrupted", **info, "reason": reason})
        if "link" in reason:
            self.bus.publish(
                SESSION,
                {
                    "kind": "warning",
                    "reason": f"response {info['response']} ({info['task']}) "
                    f"was cut ({reason}); after the resume, perform the action again",
                },
            )

    @property
    def busy(self) -> bool:
        return self._response_task is not None or not self._queue.empty() or self._held_sound is not None

    async def _wait_quiet(self) -> None:
        """Until no response is running or queued and nothing was perceived for `settle_s`."""
        settle = self.cfg.perception.settle_s
        while True:
            quiet = self.clock.now() - self._last_activity
            if not self.busy and quiet >= settle:
                return
            await self.clock.sleep(POLL_S if self.busy else max(POLL_S / 10, settle - quiet))

    # --- perception ----------------------------------------------------------------------------------------
    def on_event(self, event: Event) -> None:
        if event.topic == ROBOT_EVENT and event.data.get("kind") in PERCEPTION_KINDS:
            asyncio.get_running_loop().call_soon(self._perceive, dict(event.data), event.t)

    def _perceive(self, data: dict[str, Any], t: float) -> None:
        self._last_activity = self.clock.now()
        if data.get("kind") == "word":
            self._voice_heard()
        elif (
            data.get("kind") == "sound"
            and self.cfg.perception.voice_window_s > 0
            and self.recogniser.recognise(data)[0] is not None  # not plainly a voice or too weak: wait
        ):
            self._hold_sound(data, t)
            return
        self._decide(data, t)

    def _hold_sound(self, data: dict[str, Any], t: float) -> None:
        """Keep a located sound back until we know it was not someone's voice (a word follows)."""
        if self._held_sound is not None:  # a second sound: the first was not followed by a word
            self._release_sound()
        handle = asyncio.get_running_loop().call_later(self.cfg.perception.voice_window_s, self._release_sound)
        self._held_sound = (data, t, handle)

    def _release_sound(self) -> None:
        if self._held_sound is None:
            return
        data, t, handle = self._held_sound
        handle.cancel()
        self._held_sound = None
        self._last_activity = self.clock.now()
        self._decide(data, t)

    def _voice_heard(self) -> None:
        if self._held_sound is None:
            return
        data, t, handle = self._held_sound
        handle.cancel()
        self._held_sound = None
        self.bus.publish(
            RECEIVER,
            {
                "kind": "unrecognised",
                "perceived": _source(data),
                "t_perceived": t,
                "reason": "the voice of the word that followed, not the object",
            },
        )

    def _decide(self, data: dict[str, Any], t: float) -> None:
        source = _source(data)
        if self.current is None or self._paused:
            reason = "paused" if self._paused else "no robot customisation running (coding or between robots)"
            self.bus.publish(RECEIVER, {"kind": "ignored", "perceived": source, "reason": reason, "t_perceived": t})
            return
        perceived, why = self.recogniser.recognise(data)
        if perceived is None:
            self.bus.publish(RECEIVER, {"kind": "unrecognised", "perceived": source, "reason": why, "t_perceived": t})
            return
        decision = self.current.brain.decide(perceived, t)
        self.bus.publish(
            RECEIVER,
            {
                "kind": "action",
                "task": perceived.task,
                "action": perceived.action,
                "level": perceived.level,
                "attempt": decision.attempt,
                "speaker": perceived.speaker,
                "azimuth_deg": perceived.azimuth,
                "responds": bool(decision.behaviours),
                "behaviours": [b.id for b in decision.behaviours],
                "reason": decision.reason,
                "customisation": self.current.index,
                "t_perceived": t,
            },
        )
        if decision.behaviours:
            self._queue.put_nowait(_Response(decision, t))

    # --- perception scripts and the simulated therapist ---------------------------------------------------------
    def _can_inject(self) -> bool:
        return self.robot.backend.perception_input is not None

    async def inject(self, event: dict[str, Any]) -> None:
        """Hand a perception event to the fake robot (in-process, or over ZeroMQ)."""
        backend = self.robot.backend
        perception = backend.perception_input
        if perception is None:
            raise RuntimeError(f"the {backend.name} robot cannot take injected perception events")
        self._last_activity = self.clock.now()
        if not self.link_up or not perception.link_up:
            self._not_delivered(event, "the robot link is down: not injected")
            return
        self.bus.publish(RECEIVER, {"kind": "injected", "event": event})
        try:
            await perception.inject_perception(event)
        except (TimeoutError, RobotLinkError) as exc:  # the robot froze or went away meanwhile
            self._not_delivered(event, f"the robot did not confirm the injection ({exc or 'no answer'})")

    def _not_delivered(self, event: dict[str, Any], reason: str) -> None:
        source = _source({"kind": event.get("event", event.get("kind")), **event})
        self.bus.publish(
            RECEIVER, {"kind": "ignored", "perceived": source, "reason": reason, "t_perceived": self.clock.now()}
        )

    async def _play_script(self, start: float) -> None:
        assert self.script is not None
        for item in self.script:
            await self.clock.sleep_until(start + item.t)
            await self.inject(item.event)

    async def _simulated_therapist(self) -> None:
        """Each task's action scale, lowest level first, each level repeated, until the robot responds."""
        gap, reps = self.cfg.simulated_trainee.action_gap_s, self.cfg.simulated_trainee.repetitions
        for _task, actions in THERAPIST_SCALES:
            responded = False
            for action in actions:
                for _ in range(reps):
                    await self._until_resumed()  # a therapist waits for the operator's resume too
                    before = self.responses
                    await self.inject(self.perception_for(action))
                    await self.clock.sleep(gap)
                    await self._wait_quiet()
                    if self.responses > before:
                        responded = True
                        break
                if responded:
                    break
        await self._wait_quiet()

    def perception_for(self, action: str) -> dict[str, Any]:
        """The perception event a therapist's action of table 5.1 produces on the robot."""
        phrases = self.cfg.phrases
        cal = self.cfg.calibration
        words = {
            "name_therapist": (phrases.name[0], cal.therapist.yaw),
            "name_familiar": (phrases.name[0], cal.familiar.yaw),
            "look": (phrases.look[0], cal.therapist.yaw),
            "look_at_that": (phrases.look_at_that[0], cal.therapist.yaw),
            "snack": (phrases.snack[0], cal.therapist.yaw),
        }
        if action in words:
            text, azimuth = words[action]
            return {"event": "word", "text": text, "azimuth_deg": azimuth, "confidence": 0.9}
        if action == "touch":
            return {"event": "touch", "sensor": "head_middle"}
        return {"event": "sound", "azimuth_deg": cal.object.yaw, "energy": 0.8}

    # --- codings ---------------------------------------------------------------------------------------------------
    async def _collect_codings(self, index: int, profile: ReceiverProfile) -> None:
        """One value per feature; keys typed ahead of the prompts are kept (a bounded queue)."""
        self._codings = _CodingInputs(len(FEATURES))
        coded: dict[str, int] = {}
        i = 0
        try:
            while i < len(FEATURES):
                feature = FEATURES[i]
                self.bus.publish(
                    WIZARD_PROMPT,
                    {
                        "kind": "coding",
                        "feature": feature,
                        "customisation": index,
                        "text": f"robot {index}: code {feature} ({FEATURE_NAMES[feature]}): "
                        f"0, 1, 2 or 3 (BACKSPACE: back)",
                    },
                )
                answer = await self._next_coding(self._codings)
                if answer == "undo":
                    i = max(0, i - 1)
                    continue
                coded[feature] = int(answer)
                i += 1
        finally:
            self._codings = None
        result = self.training.record(index, profile.values, coded)
        if self.cfg.training.feedback == "after_each":
            self.bus.publish(WIZARD_PROMPT, {"kind": "feedback", "text": feedback_text(result), "customisation": index})

    async def _next_coding(self, inputs: _CodingInputs) -> int | str:
        getter = self._spawn(inputs.queue.get())
        try:
            await self._until(getter)
        finally:
            getter.cancel()
        return getter.result()

    def _finish_training(self) -> None:
        summary = self.training.publish_summary()
        if summary is not None and self.cfg.training.feedback != "none":
            from runtime.receiver.training import training_report

            text = training_report(self.training_events())
            self.bus.publish(WIZARD_PROMPT, {"kind": "feedback", "text": str(text)})

    def training_events(self) -> list[Event]:
        return [Event(TRAINING, 0.0, c) for c in self.training.codings]

    # --- operator and link --------------------------------------------------------------------------------------------
    def wizard_input(
        self, action: str, *, source: str = "keyboard", key: str | None = None, value: int | None = None
    ) -> bool:
        accepted, reason = self._handle(action, value)
        context = {"customisation": self.current.index} if self.current is not None else {}
        self.bus.publish(
            WIZARD, input_record(action, accepted, source=source, key=key, value=value, reason=reason, **context)
        )
        return accepted

    def _handle(self, action: str, value: int | None) -> tuple[bool, str]:
        common = common_input(
            action,
            known=WIZARD_ACTIONS,
            abort=self._abort_confirmation,
            paused=self._paused,
            link_up=self.link_up,
            pause=lambda: self.request_pause("operator"),
            resume=self._resume,
        )
        if common is not None:
            return common
        if action in ("end", "skip"):
            if self.current is None:
                return False, "no robot customisation is running"
            self._end.set()
            return True, ""
        if self._codings is None:
            return False, "no coding is asked for now"
        if action == "undo":
            return self._codings.undo()
        if value not in (0, 1, 2, 3):
            return False, "a coding is 0, 1, 2 or 3"
        return self._codings.code(value)

    def _confirm_abort(self) -> None:
        self._stop.set()
        if self._response_task is not None:
            self._response_task.cancel()

    def _resume(self) -> None:
        self._paused = False
        self._resumed.set()
        self.bus.publish(SESSION, {"kind": "resume"})
        if self._responding:  # else the next robot's start goes to the idle itself
            self._start_robot_task(self._idle)

    def request_pause(self, reason: str) -> None:
        if self._paused:
            return
        self._paused = True
        self._pause_reason = reason
        self._resumed.clear()
        self.bus.publish(SESSION, {"kind": "pause", "reason": reason})
        if self._robot_task is not None:
            self._robot_task.cancel()
        while not self._queue.empty():
            self._queue.get_nowait()
        if self._response_task is not None:
            self._response_task.cancel()
        if self.link_up:
            self._spawn(self._stop_robot())

    async def _stop_robot(self) -> None:
        with contextlib.suppress(Exception):
            await self.robot.stop()

    def on_link(self, up: bool, detail: str = "") -> None:
        if up == self.link_up:
            return
        self.link_up = up
        self.bus.publish(SESSION, {"kind": "link_restored" if up else "link_lost", "reason": detail})
        if not up:
            self.request_pause(f"robot link lost {detail}".strip())

    def attach_simulated_wizard(self, parts: SessionParts) -> None:
        """`--wizard simulated`: a simulated therapist acts (without a script) and a simulated trainee codes;
        with `auto_resume` (the command line), a simulated operator resumes after a fault once the link is back."""
        self.simulated = True
        trainee = self.cfg.simulated_trainee
        self.bus.subscribe(
            SimulatedTrainee(
                accuracy=trainee.accuracy,
                delay_s=trainee.coding_delay_s,
                press=self.wizard_input,
                profile_of=self.profiles_seen.__getitem__,
                rng=parts.child_rng,
            )
        )
        if parts.options.auto_resume:
            self.bus.subscribe(SimulatedOperator(self.wizard_input))


class ReceiverConsole:
    """Plain lines for simulated runs: what the robot perceived and did, and the trainee's feedback."""

    def __init__(self, stream: TextIO = sys.stdout) -> None:
        self._stream = stream

    def on_event(self, event: Event) -> None:
        d = event.data
        if event.topic == RECEIVER and d.get("kind") == "action":
            verdict = "responds: " + ", ".join(d["behaviours"]) if d["responds"] else f"ignored ({d['reason']})"
            text = f"{d['task']} level {d['level']} {d['action'].replace('_', ' ')} #{d['attempt']}: {verdict}"
        elif event.topic == RECEIVER and d.get("kind") == "unrecognised":
            text = f"{_perceived_text(d['perceived'])}: not an action ({d['reason']})"
        elif event.topic == WIZARD_PROMPT and d.get("kind") == "feedback":
            text = str(d["text"])
        else:
            return
        print(f"[{event.t:8.2f}] {text}", file=self._stream, flush=True)


def _perceived_text(perceived: dict[str, Any]) -> str:
    """'word "bla" from -55°', 'sound at 12° (energy 2)', 'touch head_front': what the robot perceived."""
    kind = str(perceived.get("kind"))
    if kind == "word":
        where = f" from {perceived['azimuth_deg']:g}°" if "azimuth_deg" in perceived else ""
        return f"word {json.dumps(str(perceived.get('text', '')), ensure_ascii=False)}{where}"
    if kind == "sound":
        return f"sound at {perceived.get('azimuth_deg', 0):g}° (energy {perceived.get('energy', 1):g})"
    return f"{kind} {perceived.get('sensor', '')}".strip()
