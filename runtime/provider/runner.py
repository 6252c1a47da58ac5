"""The scenario runner: an asyncio state machine that executes a whole provider session.

The session is a list of *steps* declared up front as data (greeting, one step per story part,
the theme song, the farewell), each belonging to a phase. The runner executes them in order;
each step runs as its own task, which the runner owns:

* **pause** (wizard key, or the robot link lost): the step's task is cancelled, the robot is
  stopped, the running trial is logged as `aborted`; on resume the step runs again from its
  checkpoint — a story part resumes at the line it was telling, a task instance at the start of
  the interrupted trial.
* **skip**: the step's task is cancelled and the session moves on (a skipped task instance is
  logged with `skipped: true`).
* **abort** (confirmed by the wizard), Ctrl-C, SIGTERM, an error: the session ends; the caller
  (`runtime.session.run`) then makes the robot still and silent and the screens black.

A trial (SPEC §2): the action starts; a success counts from that moment; when the action has
finished executing, the timeout (3.5 s) runs; success or timeout ends the trial, and a success
ends the instance. The callback order on every trial is fixed: `trial_started` → (`action_done`)
→ `/task/trial` → `trial_ended`.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from behaviours.action_scales import ActionContext, ActionScale
from behaviours.storytelling import tell_line
from runtime.core.bus import EventBus
from runtime.core.concurrency import run_then
from runtime.core.events import (
    FEATURE_OF_TASK,
    NO_SUCCESS,
    PHASE,
    PROFILE,
    SESSION,
    STORY,
    TASK_BELIEF,
    TASK_INSTANCE,
    TASK_PROGRESS,
    TASK_TRIAL,
    WIZARD,
    WIZARD_PROMPT,
)
from runtime.provider.assessment import estimate_feature
from runtime.provider.counterbalance import assessment_screens, first_screen, main_screens, mode_order
from runtime.provider.modes import Learner, OptimalPlanner, plan_for
from runtime.provider.scenario import LoadedScenario
from runtime.provider.story import StoryPart
from runtime.robots.port import Robot, RobotLinkError
from runtime.screens.port import Screens
from runtime.session.contracts import Outcome, SessionParts
from runtime.session.wizard_control import (
    AbortConfirmation,
    Key,
    SimulatedOperator,
    common_input,
    input_record,
)

# The storytelling wizard's keys (README, "The wizard console").
KEYMAP: tuple[Key, ...] = (
    Key("space", "SPACE", "success", "the child showed the goal behaviour"),
    Key("p", "p", "pause", "pause (robot stops; the trial restarts on resume)"),
    Key("r", "r", "resume", "resume after a pause"),
    Key("s", "s", "skip", "skip the current story part or task"),
    Key("a", "a", "abort", "abort the session (then y to confirm, n to cancel)"),
    Key("y", "y", "confirm_abort", "confirm the abort"),
    Key("n", "n", "cancel_abort", "cancel the abort"),
    Key("c", "c", "child_answered", "greeting: the child answered its name"),
    Key("o", "o", "parent_answered", "greeting: the parent answered"),
    Key("1", "1", "imitation", "imitation: satisfactory", 1),
    Key("2", "2", "imitation", "imitation: below average", 2),
    Key("3", "3", "imitation", "imitation: poor", 3),
    Key("m", "m", "mark", "annotation mark in the log"),
    Key("enter", "ENTER", "confirm", "confirm a precondition (child looks at robot / screen)"),
)

WIZARD_ACTIONS = (
    "success",
    "pause",
    "resume",
    "skip",
    "abort",
    "confirm_abort",
    "cancel_abort",
    "child_answered",
    "parent_answered",
    "imitation",
    "mark",
    "confirm",
)


@dataclass
class TaskInstance:
    task: str
    phase: str
    index: int
    mode: str
    screen: str
    part: StoryPart
    plan: list[int] = field(default_factory=list)  # what runs: mode adaptive re-plans its rest after each failure
    first_plan: list[int] = field(default_factory=list)  # the plan at the instance's start (logged as `plan`)
    executed: list[int] = field(default_factory=list)
    next_trial: int = 0
    success_trial: int | None = None
    finished: bool = False
    pending_action: asyncio.Task[None] | None = None

    @property
    def keys(self) -> dict[str, Any]:
        return {"task": self.task, "phase": self.phase, "index": self.index}


def _settle(future: asyncio.Future[None]) -> None:
    if not future.done():  # (cancelled when its awaiter was)
        future.set_result(None)


@dataclass
class ActiveTrial:
    instance: TaskInstance
    trial: int
    level: int
    t_start: float
    success: asyncio.Future[float]
    # Done when the runner has something to look at: a success, the action finished, the timeout.
    # Whoever causes it wakes the runner directly (no waiter on two futures, one loop pass less).
    turn: asyncio.Future[None]

    def succeed(self, t: float) -> None:
        if not self.success.done():
            self.success.set_result(t)
        self.wake()

    def wake(self) -> None:
        _settle(self.turn)


@dataclass
class Step:
    phase: str
    name: str
    run: Callable[[], Coroutine[Any, Any, None]]
    instances: list[TaskInstance] = field(default_factory=list)


def _being_cancelled() -> bool:
    """Whether the current task itself has been asked to stop (not just something it awaited)."""
    task = asyncio.current_task()
    return task is not None and task.cancelling() > 0


class SessionAborted(Exception):
    """The wizard confirmed an abort."""


class StorytellingRunner:
    """The storytelling session's state machine (the `Runner` contract of `runtime.session`)."""

    keymap = KEYMAP

    def __init__(
        self,
        *,
        scenario: LoadedScenario,
        bus: EventBus,
        robot: Robot,
        screens: Screens,
        scales: dict[str, ActionScale],
        rng: np.random.Generator,
        participant: int,
        child_name: str,
        optimal: OptimalPlanner | None = None,
        learner: Learner | None = None,
    ) -> None:
        self.loaded = scenario
        self.cfg = scenario.scenario
        self.story = scenario.story
        self.bus = bus
        self.clock = bus.clock
        self.robot = robot
        self.screens = screens
        self.scales = scales
        self.rng = rng
        self.participant = participant
        self.child_name = child_name
        self.optimal = optimal
        self.learner = learner  # mode adaptive: the belief about the child, fed every trial outcome
        self.samples: dict[str, list[int]] = {"JATT": [], "NAME": []}
        self.profile: dict[str, int] = {}
        self._assessment_record: dict[str, Any] | None = None  # the /profile of the assessment, once estimated
        # Imitation (§2.4.2): the code of each prompt given (None: left uncoded), by story part.
        self.imitation_codes: dict[str, int | None] = {}
        self._imitation_done = False  # every prompt given has its code (or its window passed)
        self._imitation_logged = False  # a /profile record carries IMIT
        self.instances: list[TaskInstance] = []
        self.phase = "start"
        self.trial: ActiveTrial | None = None
        self._step_task: asyncio.Task[None] | None = None
        self._paused = asyncio.Event()
        self._resumed = asyncio.Event()
        self._pause_reason = ""
        self._skip = False
        self._abort = False
        self._abort_confirmation = AbortConfirmation("press the abort key again (or y) to confirm", self._confirm_abort)
        self.link_up = True
        self._waiting: dict[str, asyncio.Future[Any]] = {}
        self._steps = self._build_steps()
        self._speech = {"speed": self.cfg.session.speech_speed}

    # --- the steps of a session ------------------------------------------------------------------
    def _build_steps(self) -> list[Step]:
        cfg, parts = self.cfg, self.story.story.parts
        steps: list[Step] = []
        if cfg.greeting.enabled:
            steps.append(Step("greeting", "greeting", self._greeting))
        n_assess, n_main = cfg.assessment.parts, cfg.main.parts
        first = (
            first_screen(self.participant)
            if cfg.assessment.first_screen == "counterbalanced"
            else cfg.assessment.first_screen
        )
        self.counterbalancing: dict[str, Any] = {"first_screen": first}
        for i, (part, screen) in enumerate(zip(parts[:n_assess], assessment_screens(n_assess, first), strict=True)):
            steps.append(self._part_step("assessment", i + 1, part, "assess", screen))
        if cfg.theme.before_main and n_main:
            steps.append(Step("theme", "theme", self._theme))
        screens = main_screens(n_main, self.rng, cfg.main.max_same_screen_in_a_row)
        modes = mode_order(list(cfg.main.modes), n_main, self.participant, cfg.main.first_mode)
        self.counterbalancing.update(
            first_mode=mode_order(list(cfg.main.modes), 1, self.participant, cfg.main.first_mode)[0],
            # which of the two was the scenario's own choice rather than the participant's number
            fixed=[
                k
                for k, v in (("first_screen", cfg.assessment.first_screen), ("first_mode", cfg.main.first_mode))
                if v != "counterbalanced"
            ],
        )
        for i, part in enumerate(parts[n_assess : n_assess + n_main]):
            steps.append(self._part_step("main", i + 1, part, modes[i], screens[i]))
        steps.append(Step("farewell", "farewell", self._farewell))
        played = parts[: n_assess + n_main]
        self._imitation_parts = [p.id for p in played if p.imitation is not None]
        return steps

    def _part_step(self, phase: str, index: int, part: StoryPart, mode: str, screen: str) -> Step:
        jatt = TaskInstance("JATT", phase, index, mode, screen, part)
        name = TaskInstance("NAME", phase, index, mode, screen, part)
        self.instances += [jatt, name]
        progress = {"line": 0, "imitation": 0, "question": 0}

        async def run() -> None:
            await self._story_part(part, progress)
            await self._jatt(jatt)
            await self._name(name)

        return Step(phase, f"{phase} part {index} ({part.id})", run, [jatt, name])

    # --- running -------------------------------------------------------------------------------------
    async def run(self) -> Outcome:
        """Run every step; return "finished" or "aborted" (errors propagate)."""
        self.bus.publish(
            SESSION,
            {
                "kind": "start",
                "participant": self.participant,
                "steps": [s.name for s in self._steps],
                "counterbalancing": self.counterbalancing,
            },
        )
        # Preparing the robot and screens is a step like the others: a robot fault there pauses too.
        prepare = Step(self.phase, "prepare the robot and the screens", self._prepare)
        try:
            for step in (prepare, *self._steps):
                await self._run_step(step)
        except SessionAborted:
            return "aborted"
        finally:
            # Prompts given but the last one never reached (abort, skip, Ctrl-C): the feature of
            # the prompts that were, so a shortened session still logs what was coded.
            if self.imitation_codes and not self._imitation_logged:
                self._publish_imitation(at_end=True)
        return "finished"

    async def _prepare(self) -> None:
        await self.robot.posture("Stand")
        parts = self.story.story.parts
        if parts:  # the greeting waits until both pages can show the first part at once (no load left)
            await self.screens.wait_first_media([parts[0].still, parts[0].clip])
        await self._show_still_both(self._first_part_still())

    def _first_part_still(self) -> str | None:
        parts = self.story.story.parts
        return parts[0].still if parts else None

    async def _run_step(self, step: Step) -> None:
        if step.phase != self.phase:
            if self.phase == "assessment":
                self._estimate_profile()
            self.phase = step.phase
            self.bus.publish(PHASE, {"phase": step.phase})
        while True:
            if self._abort:
                raise SessionAborted
            ended: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._step_task = asyncio.create_task(
                run_then(step.run(), functools.partial(_settle, ended)), name=step.name
            )
            try:
                # As `await asyncio.shield(step task)`, one loop pass sooner: woken from the step's
                # last step, so the step's failure (or pause cancellation) is set when read here,
                # and cancelling this task leaves the step running until decided below.
                await ended
                self._step_task.result()
                if self._paused.is_set():  # paused just as the step ended: hold before the next one
                    await self._hold_while_paused()
                return
            except asyncio.CancelledError:
                if _being_cancelled():  # Ctrl-C, SIGTERM: stop the step and leave
                    self._step_task.cancel()
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await self._step_task
                    raise
            except RobotLinkError as exc:
                self.request_pause(f"robot link problem: {exc}")
            if self._abort:
                raise SessionAborted
            if self._skip:
                self._skip = False
                self._log_skipped(step)
                return
            if self._paused.is_set():
                await self._hold_while_paused()

    def _log_skipped(self, step: Step) -> None:
        for inst in step.instances:
            if not inst.finished:
                self._finish_instance(inst, skipped=True)

    async def _hold_while_paused(self) -> None:
        """Robot still and silent while paused; resume when the wizard says so."""
        await self.robot.stop()
        await self._resumed.wait()
        self._resumed.clear()
        self._paused.clear()
        if not self._abort:
            self.bus.publish(SESSION, {"kind": "resume"})

    def attach_simulated_wizard(self, parts: SessionParts) -> None:
        """`--wizard simulated`: the simulated child presses the wizard's keys."""
        from runtime.provider.simulated_child import SimulatedChild, load_child_model

        model_file = parts.options.child_model
        self.bus.subscribe(
            SimulatedChild(
                self.bus,
                self.wizard_input,
                profile=parts.options.sim_child,
                rng=parts.child_rng,
                timeout_s=self.cfg.timing.trial_timeout_s,
                model=load_child_model(model_file) if model_file is not None else None,
            ),
            SimulatedChild.TOPICS,
        )
        if parts.options.auto_resume:
            self.bus.subscribe(SimulatedOperator(self.wizard_input))

    # --- wizard input ----------------------------------------------------------------------------------
    def wizard_input(
        self, action: str, *, source: str = "keyboard", key: str | None = None, value: int | None = None
    ) -> bool:
        """Every wizard input arrives here; it is logged with whether it was accepted."""
        accepted, reason = self._handle(action, value)
        context = {"task": self.trial.instance.task, "trial": self.trial.trial} if self.trial is not None else {}
        self.bus.publish(
            WIZARD, input_record(action, accepted, source=source, key=key, value=value, reason=reason, **context)
        )
        return accepted

    def _handle(self, action: str, value: int | None) -> tuple[bool, str]:
        common = common_input(
            action,
            known=WIZARD_ACTIONS,
            abort=self._abort_confirmation,
            paused=self._paused.is_set(),
            link_up=self.link_up,
            pause=lambda: self.request_pause("wizard"),
            resume=self._resumed.set,
        )
        if common is not None:
            return common
        if self._paused.is_set():
            return False, "session is paused"
        if action == "skip":
            self._skip = True
            self._cancel_step()
            return True, ""
        if action == "success":
            if self.trial is None:
                return False, "no trial is running"
            self.trial.succeed(self.clock.now())
            return True, ""
        future = self._waiting.get(action) or (
            self._waiting.get("answer") if action in ("child_answered", "parent_answered") else None
        )
        if future is None or future.done():
            return False, "nothing is waiting for this input"
        future.set_result(value if action == "imitation" else action)
        return True, ""

    def _confirm_abort(self) -> None:
        self._abort = True
        self._cancel_step()
        self._resumed.set()

    def request_pause(self, reason: str) -> None:
        if self._paused.is_set():
            return
        self._paused.set()
        self._resumed.clear()
        self._pause_reason = reason
        self.bus.publish(SESSION, {"kind": "pause", "reason": reason})
        self._cancel_step()

    def on_link(self, up: bool, detail: str = "") -> None:
        """Robot link state from the backend: losing it pauses the session at once."""
        if up == self.link_up:
            return
        self.link_up = up
        self.bus.publish(SESSION, {"kind": "link_restored" if up else "link_lost", "reason": detail})
        if not up:
            self.request_pause(f"robot link lost {detail}".strip())

    def _cancel_step(self) -> None:
        if self._step_task is not None and not self._step_task.done():
            self._step_task.cancel()

    async def _wait_input(
        self, kind: str, timeout: float | None, *, while_saying: Awaitable[Any] | None = None, **prompt: Any
    ) -> Any:
        """Ask the wizard for an input (name answer, imitation code, confirmation).

        The input is accepted from the moment the prompt is published: with `while_saying`, also
        while the robot still says the question (a child may answer before it has finished).
        """
        future: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._waiting[kind] = future
        self.bus.publish(WIZARD_PROMPT, {"kind": prompt.pop("prompt", kind), **prompt})
        try:
            if while_saying is not None:
                await while_saying
            # asyncio.wait, not wait_for: Python 3.11's wait_for can drop a cancellation (a pause)
            # that arrives in the same loop pass as the input.
            done, _ = await asyncio.wait({future}, timeout=timeout)
            return future.result() if done else None
        finally:
            self._waiting.pop(kind, None)

    # --- greeting, story, theme, farewell ------------------------------------------------------------
    def _text(self, text: str) -> str:
        return text.format(name=self.child_name)

    async def _say(self, text: str, part: str, kind: str = "narration") -> None:
        line = self._text(text)
        self.bus.publish(STORY, {"part": part, "kind": kind, "text": line})
        await tell_line(self.robot, line, self.rng, speed=self.cfg.session.speech_speed)

    async def _greeting(self) -> None:
        greeting = self.story.story.greeting
        await self.robot.look_at("child")
        await self._say(greeting.introduction, "greeting", "greeting")
        asks = 0
        while True:
            asks += 1
            question = greeting.ask_name if asks == 1 or not greeting.ask_again else greeting.ask_again
            answer = await self._wait_input(
                "answer",
                self.cfg.timing.ask_name_again_after_s,
                while_saying=self._say(question, "greeting", "greeting"),
                prompt="ask_name",
                asks=asks,
            )
            if answer is not None:
                self.bus.publish(
                    STORY,
                    {
                        "part": "greeting",
                        "kind": "greeting",
                        "text": f"answered by {answer}",
                        "asks": asks,
                        "answered_by": answer.removesuffix("_answered"),
                    },
                )
                break
        await self._say(greeting.thanks, "greeting", "greeting")

    async def _story_part(self, part: StoryPart, progress: dict[str, int]) -> None:
        """Tell a part; `progress` is the checkpoint a resumed part continues from."""
        lines = part.narration[: self.cfg.timing.narration_lines or None]
        await self.robot.look_at("child")
        await self.robot.breathing(True)
        while progress["line"] < len(lines):
            await self._say(lines[progress["line"]], part.id)
            progress["line"] += 1
            await self.clock.sleep(self.cfg.timing.pause_between_lines_s)
        if part.imitation is not None and not progress["imitation"]:
            await self._imitation(part)
            progress["imitation"] = 1
            if part.id == self._imitation_parts[-1]:
                self._publish_imitation()
        if part.question and not progress["question"]:
            await self._say(part.question, part.id, "question")
            await self.clock.sleep(2.0)  # time for the child to answer
            progress["question"] = 1
        await self.robot.breathing(False)

    async def _imitation(self, part: StoryPart) -> None:
        assert part.imitation is not None
        code = await self._wait_input(
            "imitation",
            self.cfg.timing.imitation_coding_window_s,
            while_saying=self._say(part.imitation.prompt, part.id, "imitation"),
            prompt="imitation",
            imitation=part.imitation.kind,
        )
        self.bus.publish(
            STORY,
            {
                "part": part.id,
                "kind": "imitation",
                "imitation": part.imitation.kind,
                "coding": code,
                "text": "coded" if code else "not coded",
            },
        )
        self.imitation_codes[part.id] = code
        await self._say(part.imitation.praise, part.id)

    async def _theme(self) -> None:
        story = self.story.story
        await self._say(story.theme_intro, "theme")
        await self.screens.both(
            "clip", media=story.theme_clip, muted=False, loop=False, sound="stereo", duration_s=story.theme_duration_s
        )
        await self.clock.sleep(story.theme_duration_s)
        next_part = self.story.story.parts[self.cfg.assessment.parts]
        await self._show_still_both(next_part.still)

    async def _farewell(self) -> None:
        story = self.story.story
        await self.robot.look_at("child")
        if self.cfg.theme.at_farewell:
            await self.screens.both(
                "clip",
                media=story.theme_clip,
                muted=False,
                loop=False,
                sound="stereo",
                duration_s=story.theme_duration_s,
            )
        await self._say(story.farewell.text, "farewell", "farewell")
        await self.robot.wave("right")
        if self.cfg.theme.at_farewell:
            await self.clock.sleep(max(0.0, story.theme_duration_s - 4.0))
        await self.screens.both("black")

    async def _show_still_both(self, still: str | None) -> None:
        if still is None:
            return
        await self.screens.both("image", media=still)

    # --- the two tasks ----------------------------------------------------------------------------------
    async def _precondition(self, inst: TaskInstance, looks_at: str) -> None:
        pre = self.cfg.preconditions
        if pre.wizard_confirms and inst.next_trial == 0:
            await self._wait_input(
                "confirm", pre.confirm_timeout_s, prompt="precondition", task=inst.task, looks_at=looks_at
            )

    async def _jatt(self, inst: TaskInstance) -> None:
        if inst.finished:
            return
        await self.screens.wait_connected(inst.screen)
        await self._precondition(inst, "robot")
        await self._run_instance(inst)
        # JATT success or exhausted sequence: the part's snippet plays on the target screen.
        showing = self.screens.showing[inst.screen]
        if showing.get("op") == "clip" and showing.get("media") == inst.part.clip and not showing.get("stopped"):
            if showing.get("muted"):
                await self.screens.command(inst.screen, "unmute")
        else:
            await self.screens.clip(inst.screen, inst.part.clip, muted=False, loop=self._clip_loops())
        await self._finish_action(inst)
        await self.clock.sleep(self.cfg.timing.name_task_after_s)

    async def _name(self, inst: TaskInstance) -> None:
        if inst.finished:
            return
        await self._precondition(inst, "screen")
        await self.robot.look_at("child")
        await self._run_instance(inst)
        # NAME success or exhausted sequence: stop the video, black, then the next part's still.
        await self.screens.command(inst.screen, "stop")
        await self.screens.both("black")
        await self._finish_action(inst)
        await self.clock.sleep(self.cfg.timing.black_between_parts_s)
        next_still = self._next_still(inst.part)
        if next_still:
            await self._show_still_both(next_still)

    def _next_still(self, part: StoryPart) -> str | None:
        parts = self.story.story.parts
        last = self.cfg.assessment.parts + self.cfg.main.parts
        i = next(k for k, p in enumerate(parts) if p is part)  # identity: pydantic's == compares every field
        if i + 1 == self.cfg.assessment.parts and self.cfg.theme.before_main:
            return None  # the theme song comes first
        return parts[i + 1].still if i + 1 < last else None

    def _clip_loops(self) -> bool:
        return self.cfg.timing.clip_end == "loop"

    async def _finish_action(self, inst: TaskInstance) -> None:
        """Let the robot finish the action that was running when the child succeeded."""
        action, inst.pending_action = inst.pending_action, None
        if action is None:
            return
        try:
            await action
        except asyncio.CancelledError:
            if _being_cancelled():
                raise

    def _feature(self, task: str) -> int | None:
        return self.profile.get(FEATURE_OF_TASK[task])

    async def _run_instance(self, inst: TaskInstance) -> None:
        if not inst.plan:
            inst.plan = plan_for(
                inst.mode,
                inst.task,
                feature=self._feature(inst.task),
                horizon=self.cfg.timing.horizon,
                rng=self.rng,
                optimal=self.optimal,
                learner=self.learner,
            )
            inst.first_plan = list(inst.plan)
            self.bus.publish(
                TASK_PROGRESS,
                {**inst.keys, "kind": "instance_started", "mode": inst.mode, "screen": inst.screen, "plan": inst.plan},
            )
        while inst.next_trial < len(inst.plan) and inst.success_trial is None:
            level = inst.plan[inst.next_trial]
            succeeded = await self._run_trial(inst, inst.next_trial + 1, level)
            inst.executed.append(level)
            if succeeded:
                inst.success_trial = inst.next_trial + 1
            inst.next_trial += 1
            self._learn(inst, level, succeeded)
        self._finish_instance(inst)

    def _learn(self, inst: TaskInstance, level: int, succeeded: bool) -> None:
        """Every trial outcome of a task updates the belief (an aborted trial is no outcome); an
        adaptive instance that failed re-plans its remaining trials on it, before the next one."""
        if self.learner is None:
            return
        record: dict[str, Any] = {
            **inst.keys,
            "trial": inst.next_trial,
            "level": level,
            "outcome": "success" if succeeded else "timeout",
            "mode": inst.mode,
            **self.learner.observe(inst.task, level, succeeded),
        }
        remaining = len(inst.plan) - inst.next_trial
        if inst.mode == "adaptive" and not succeeded and remaining > 0:
            record["plan"] = rest = self.learner.plan(inst.task, remaining)
            inst.plan = inst.plan[: inst.next_trial] + rest
        self.bus.publish(TASK_BELIEF, record)

    async def _run_trial(self, inst: TaskInstance, trial: int, level: int) -> bool:
        loop = asyncio.get_running_loop()
        active = ActiveTrial(inst, trial, level, self.clock.now(), loop.create_future(), loop.create_future())
        self.trial = active
        base = {**inst.keys, "trial": trial, "level": level}
        self.bus.publish(TASK_PROGRESS, {**base, "kind": "trial_started"})
        ctx = ActionContext(
            robot=self.robot,
            screens=self.screens,
            target_screen=inst.screen,
            child_name=self.child_name,
            clip=inst.part.clip,
            still=inst.part.still,
            clip_loops=self._clip_loops(),
            speech_options=self._speech,
        )
        action = loop.create_task(run_then(self.scales[inst.task].perform(level, ctx), active.wake))
        record: dict[str, Any] = {**base, "mode": inst.mode, "screen": inst.screen, "t_start": active.t_start}
        try:
            await active.turn  # the action finished, or a success
            if action.done() and not active.success.done():
                action.result()  # a robot failure surfaces here
                record["action_done"] = done_at = self.clock.now()
                deadline = done_at + self.cfg.timing.trial_timeout_s
                self.bus.publish(TASK_PROGRESS, {**base, "kind": "action_done", "deadline": deadline})
                active.turn = loop.create_future()
                timer = self.clock.alarm(deadline, then=active.wake)
                try:
                    await active.turn  # the timeout, or a success
                finally:
                    timer.cancel()
            succeeded = active.success.done()
            if succeeded:
                record["success_at"] = active.success.result()
                inst.pending_action = action if not action.done() else None
            record.update(outcome="success" if succeeded else "timeout", t_end=self.clock.now())
            return succeeded
        except BaseException:
            action.cancel()
            record.update(outcome="aborted", t_end=self.clock.now())
            raise
        finally:
            self.trial = None
            self.bus.publish(TASK_TRIAL, record)
            self.bus.publish(TASK_PROGRESS, {**base, "kind": "trial_ended", "outcome": record["outcome"]})

    def _finish_instance(self, inst: TaskInstance, *, skipped: bool = False) -> None:
        inst.finished = True
        level = inst.executed[inst.success_trial - 1] if inst.success_trial else None
        data: dict[str, Any] = {
            **inst.keys,
            "mode": inst.mode,
            "screen": inst.screen,
            "plan": inst.first_plan or inst.plan,
            "executed": inst.executed,
            "success_trial": inst.success_trial,
            "success_level": level,
            "part": inst.part.id,
        }
        if skipped:
            data["skipped"] = True
        self.bus.publish(TASK_INSTANCE, data)
        if inst.phase == "assessment" and not skipped:
            self.samples[inst.task].append(level if level is not None else NO_SUCCESS)

    def _estimate_profile(self) -> None:
        rja, rna = estimate_feature(self.samples["JATT"]), estimate_feature(self.samples["NAME"])
        self.profile = {k: v for k, v in (("RJA", rja), ("RNA", rna)) if v is not None}
        self._assessment_record = {
            "RJA": rja if rja is not None else 0,
            "RNA": rna if rna is not None else 0,
            "samples": {"RJA": self.samples["JATT"], "RNA": self.samples["NAME"]},
            "assessed": rja is not None and rna is not None,
        }
        self.bus.publish(PROFILE, self._profile_record())

    def _publish_imitation(self, *, at_end: bool = False) -> None:
        """The imitation feature is known: a /profile record with it. Before the assessment's own
        record it waits for that one (which then carries it); after, it repeats RJA and RNA so
        that the last /profile of a log is always the whole profile."""
        self._imitation_done = True
        if at_end or self._assessment_record is not None or self.phase not in ("start", "greeting", "assessment"):
            self.bus.publish(PROFILE, self._profile_record())

    def _profile_record(self) -> dict[str, Any]:
        record: dict[str, Any] = dict(
            self._assessment_record or {"RJA": 0, "RNA": 0, "samples": {"RJA": [], "RNA": []}, "assessed": False}
        )
        if self._imitation_done:
            self._imitation_logged = True
            # Eq. 2.1 over the coded prompts, the same code as RJA and RNA; an uncoded prompt is left out.
            coded = [c for c in self.imitation_codes.values() if c is not None]
            record["samples"] = {**record["samples"], "IMIT": coded}
            record["IMIT"] = estimate_feature(coded)
            record["imitation"] = {
                "prompts": len(self._imitation_parts),
                "given": len(self.imitation_codes),
                "coded": len(coded),
            }
        return record
