"""A success arriving at every moment of a trial; pause, skip and abort — in virtual time.

A scripted wizard presses keys at exact session-clock offsets from the trial's events, so each
case is deterministic (virtual time: no scheduling noise).
"""
from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from conftest import SCENARIOS, adaptive_scenario, smoke_variant
from runtime.session.run import execute
from runtime.core.events import TASK_PROGRESS, Event
from runtime.log.reader import LogContents, read_log
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions, SessionParts

TIMEOUT = 1.0  # smoke.toml's trial timeout


class ScriptedWizard:
    """Presses `action` `delay` seconds after a progress event matching `when` (once)."""

    def __init__(self) -> None:
        self.rules: list[tuple[Callable[[dict[str, Any]], bool], float, str]] = []
        self.runner: Any = None
        self.parts: SessionParts | None = None

    def at(self, when: Callable[[dict[str, Any]], bool], delay: float, action: str) -> "ScriptedWizard":
        self.rules.append((when, delay, action))
        return self

    def attach(self, parts: SessionParts, runner: Any) -> None:
        self.runner, self.parts = runner, parts
        parts.bus.subscribe(self)

    def on_event(self, event: Event) -> None:
        if event.topic != TASK_PROGRESS:
            return
        for rule in list(self.rules):
            when, delay, action = rule
            if when(event.data):
                self.rules.remove(rule)
                asyncio.get_running_loop().call_later(delay, self.runner.wizard_input, action)


def trial(task: str, n: int, kind: str = "trial_started", phase: str = "assessment") -> Callable[[dict[str, Any]], bool]:
    return lambda d: (d["kind"], d["task"], d["phase"], d["index"], d.get("trial")) == (kind, task, phase, 1, n)


def run(tmp_path: Path, wizard: ScriptedWizard, scenario: Path = SCENARIOS / "smoke.toml",
        **kw: Any) -> tuple[str, LogContents, SessionParts]:
    # A child who never responds on their own: only the script's presses count.
    options = SessionOptions(program=load_scenario(scenario), wizard="simulated",
                             sim_child={"JATT": 4, "NAME": 4}, clock="virtual", log_dir=tmp_path, console=False,
                             seed=1, on_start=lambda parts, runner: _quiet_child(parts, runner, wizard), **kw)
    result = execute(options)
    assert wizard.parts is not None
    return result.outcome, read_log(result.log_path), wizard.parts


def _quiet_child(parts: SessionParts, runner: Any, wizard: ScriptedWizard) -> None:
    """Replace the simulated child's successes: answer the greeting, never succeed in tasks."""
    runner.attach_simulated_wizard = lambda parts: _greeting_only(parts, runner)
    wizard.attach(parts, runner)


def _greeting_only(parts: SessionParts, runner: Any) -> None:
    from runtime.core.events import WIZARD_PROMPT

    class Greeter:
        def on_event(self, event: Event) -> None:
            if event.topic == WIZARD_PROMPT:
                action = {"ask_name": "child_answered", "imitation": "imitation", "precondition": "confirm"}
                value = 2 if event.data["kind"] == "imitation" else None
                asyncio.get_running_loop().call_later(0.1, lambda: runner.wizard_input(
                    action[event.data["kind"]], source="simulated", value=value))

    parts.bus.subscribe(Greeter())


def first_instance(log: LogContents, task: str) -> dict[str, Any]:
    return next(i for i in log.topic("/task/instance") if i["task"] == task and i["phase"] == "assessment")


def trials_of(log: LogContents, task: str, phase: str = "assessment") -> list[dict[str, Any]]:
    return [t for t in log.topic("/task/trial") if t["task"] == task and t["phase"] == phase and t["index"] == 1]


def test_no_press_exhausts_the_plan(tmp_path: Path) -> None:
    outcome, log, _ = run(tmp_path, ScriptedWizard())
    assert outcome == "finished"
    inst = first_instance(log, "JATT")
    assert inst["executed"] == [1, 2, 3, 4] and inst["success_trial"] is None


def test_success_before_the_action_starts_is_not_counted(tmp_path: Path) -> None:
    # Right after the last NAME trial of the part: the screens go black, no trial is running.
    wizard = ScriptedWizard().at(trial("NAME", 4, "trial_ended"), 0.0, "success")
    _, log, _ = run(tmp_path, wizard)
    rejected = [w for w in log.topic("/wizard") if w["action"] == "success"]
    assert rejected and not rejected[0]["accepted"] and rejected[0]["reason"] == "no trial is running"


def test_success_while_the_robot_still_speaks_counts(tmp_path: Path) -> None:
    wizard = ScriptedWizard().at(trial("JATT", 1), 0.05, "success")
    _, log, _ = run(tmp_path, wizard)
    (t1,) = trials_of(log, "JATT")
    assert t1["outcome"] == "success" and "action_done" not in t1
    assert t1["success_at"] == pytest.approx(t1["t_start"] + 0.05)
    assert first_instance(log, "JATT")["success_trial"] == 1


@pytest.mark.parametrize("offset, expected_trial", [(-0.001, 1), (+0.002, 2)])
def test_success_on_the_timeout_edge(tmp_path: Path, offset: float, expected_trial: int) -> None:
    wizard = ScriptedWizard().at(trial("NAME", 1, "action_done"), TIMEOUT + offset, "success")
    _, log, _ = run(tmp_path, wizard)
    inst = first_instance(log, "NAME")
    assert inst["success_trial"] == expected_trial
    first = trials_of(log, "NAME")[0]
    assert first["outcome"] == ("success" if expected_trial == 1 else "timeout")


def test_pause_aborts_the_trial_and_resume_reruns_it(tmp_path: Path) -> None:
    wizard = (ScriptedWizard().at(trial("JATT", 2), 0.1, "pause")
              .at(trial("JATT", 2), 5.0, "success")      # ignored: the session is paused
              .at(trial("JATT", 2), 10.0, "resume"))
    _, log, _ = run(tmp_path, wizard)
    levels = [(t["trial"], t["level"], t["outcome"]) for t in trials_of(log, "JATT")]
    assert levels[:3] == [(1, 1, "timeout"), (2, 2, "aborted"), (2, 2, "timeout")]
    assert first_instance(log, "JATT")["executed"] == [1, 2, 3, 4]
    kinds = [s["kind"] for s in log.topic("/session")]
    assert kinds.count("pause") == 1 and kinds.count("resume") == 1
    assert [s for s in log.topic("/session") if s["kind"] == "pause"] == [{"kind": "pause", "reason": "wizard"}]
    ignored = [w for w in log.topic("/wizard") if w["action"] == "success"]
    assert ignored[0]["accepted"] is False and ignored[0]["reason"] == "session is paused"
    assert_confirmed_stop_in_every_pause(log)


def assert_confirmed_stop_in_every_pause(log: LogContents) -> None:
    """Between each pause and its resume: a stop command, the robot's `done` for that very stop,
    and no other robot command (README: the pause key stops the robot, which stays still)."""
    events = log.events
    pauses = [i for i, e in enumerate(events) if e.topic == "/session" and e.data["kind"] == "pause"]
    resumes = [i for i, e in enumerate(events) if e.topic == "/session" and e.data["kind"] == "resume"]
    assert pauses and len(pauses) == len(resumes)
    for start, end in zip(pauses, resumes, strict=True):
        assert start < end
        held = events[start:end]
        commands = [e.data for e in held if e.topic == "/robot/command"]
        assert [c["op"] for c in commands if c["op"] != "stop"] == [], "the robot was commanded while paused"
        stop_ids = {c["id"] for c in commands if c["op"] == "stop"}
        confirmed = [e.data for e in held if e.topic == "/robot/event" and e.data.get("op") == "stop"
                     and e.data["kind"] == "done" and e.data["id"] in stop_ids]
        assert confirmed, "no confirmed stop between the pause and its resume"


def test_skip_ends_the_instance(tmp_path: Path) -> None:
    wizard = ScriptedWizard().at(trial("NAME", 2), 0.1, "skip")
    _, log, _ = run(tmp_path, wizard)
    inst = first_instance(log, "NAME")
    assert inst.get("skipped") is True and inst["executed"] == [1]
    # Every instance is logged once: the skip ends this one, not again the part's finished JATT.
    keys = [(i["task"], i["phase"], i["index"]) for i in log.topic("/task/instance")]
    assert len(keys) == len(set(keys)) and ("JATT", "assessment", 1) in keys
    assert first_instance(log, "JATT").get("skipped") is None
    # A skipped assessment instance gives no sample for eq. 2.1 (§2.1.4 counts what was observed).
    (profile,) = log.topic("/profile")
    finished = [i for i in log.topic("/task/instance") if i["phase"] == "assessment" and not i.get("skipped")]
    assert len(profile["samples"]["RNA"]) == len([i for i in finished if i["task"] == "NAME"])
    assert len(profile["samples"]["RJA"]) == len([i for i in finished if i["task"] == "JATT"]) >= 1


def test_abort_needs_confirmation_and_stops_safely(tmp_path: Path) -> None:
    wizard = (ScriptedWizard().at(trial("JATT", 1), 0.1, "abort")
              .at(trial("JATT", 1), 0.2, "cancel_abort")
              .at(trial("JATT", 3), 0.1, "abort")
              .at(trial("JATT", 3), 0.3, "confirm_abort"))
    outcome, log, parts = run(tmp_path, wizard)
    assert outcome == "aborted"
    assert not [i for i in log.topic("/task/instance") if i["task"] == "JATT"]  # never finished
    assert [w["accepted"] for w in log.topic("/wizard") if "abort" in w["action"]] == [True, True, True, True]
    assert trials_of(log, "JATT")[-1]["outcome"] == "aborted"
    assert log.topic("/session")[-1] == {"kind": "end", "outcome": "aborted"}
    robot_commands = [e.data["op"] for e in log.events if e.topic == "/robot/command"]
    screen_commands = [e.data for e in log.events if e.topic == "/screen/command"]
    assert robot_commands[-1] == "stop"
    assert {c["screen"] for c in screen_commands[-2:]} == {"left", "right"}
    assert all(c["op"] == "black" for c in screen_commands[-2:])
    assert parts.robot.backend.core.still_and_silent  # type: ignore[attr-defined]


def test_an_internal_error_still_stops_safely(tmp_path: Path) -> None:
    """A bug mid-session (here: the robot backend raising something unexpected) ends the session
    with outcome 'error', the robot stopped, the screens black, the log closed, and a crash
    report without the child's name."""
    def break_robot(parts: SessionParts, runner: Any) -> None:
        backend = parts.robot.backend
        execute_for_real = backend.execute
        calls = {"n": 0}

        async def flaky(op: str, args: dict[str, Any]) -> dict[str, Any]:
            calls["n"] += 1
            if calls["n"] == 12:
                raise ZeroDivisionError("a bug while talking to Quintessa")
            return await execute_for_real(op, args)

        backend.execute = flaky  # type: ignore[method-assign]

    options = SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), wizard="simulated", clock="virtual",
                             log_dir=tmp_path, console=False, seed=1, child_name="Quintessa", on_start=break_robot)
    result = execute(options)
    assert result.outcome == "error"
    log = read_log(result.log_path)
    assert not log.damaged
    kinds = [s["kind"] for s in log.topic("/session")]
    assert kinds[-2:] == ["error", "end"] and "ZeroDivisionError" in log.topic("/session")[-2]["reason"]
    assert [c["op"] for c in log.topic("/robot/command")][-1] == "stop"
    assert [c["op"] for c in log.topic("/screen/command")][-2:] == ["black", "black"]
    (report,) = tmp_path.glob("*.crash.txt")
    text = report.read_text()
    assert "ZeroDivisionError" in text and "Quintessa" not in text and "[Name]" in text
    assert "Quintessa" not in str(log.events)


def assert_documented_callback_order(log: LogContents) -> None:
    """docs/design.md: an instance is `instance_started` (with its mode, screen and plan) → its
    trials → `/task/instance`; a trial is `trial_started` → (`action_done`) → `/task/trial` →
    `trial_ended` with the trial's outcome. The console and the viewer build their task view from
    `instance_started`, the simulated child and the coder from the trial events."""
    instances = log.topic("/task/instance")
    assert instances
    for inst in instances:
        keys = {k: inst[k] for k in ("task", "phase", "index")}
        own = [(e.topic, e.data) for e in log.events if e.topic in ("/task/progress", "/task/trial", "/task/instance")
               and all(e.data.get(k) == v for k, v in keys.items())]
        (first_topic, started), *rest = own
        assert first_topic == "/task/progress" and started["kind"] == "instance_started", (keys, own[:2])
        assert (started["mode"], started["screen"], started["plan"]) == (inst["mode"], inst["screen"], inst["plan"])
        assert rest[-1] == ("/task/instance", inst)
        trials = [d for t, d in rest if t == "/task/trial"]
        expected: list[tuple[str, Any]] = []
        for t in trials:
            expected.append(("trial_started", (t["trial"], t["level"])))
            if "action_done" in t:  # with the timeout's deadline, which the console counts down to
                expected.append(("action_done", (t["trial"], t["level"], pytest.approx(t["action_done"] + TIMEOUT))))
            expected += [("/task/trial", (t["trial"], t["level"])), ("trial_ended", t["outcome"])]
        seen = [(topic, (d["trial"], d["level"])) if topic == "/task/trial" else _progress(d) for topic, d in rest[:-1]]
        assert seen == expected, keys
        assert all((t["mode"], t["screen"]) == (inst["mode"], inst["screen"]) for t in trials), keys
        counted = [t for t in trials if t["outcome"] != "aborted"]
        assert [t["trial"] for t in counted] == list(range(1, len(counted) + 1))
        assert [t["level"] for t in counted] == inst["executed"]


def _progress(d: dict[str, Any]) -> tuple[str, Any]:
    if d["kind"] == "trial_ended":
        return d["kind"], d.get("outcome")
    if d["kind"] == "action_done":
        return d["kind"], (d["trial"], d["level"], d.get("deadline"))
    return d["kind"], (d["trial"], d["level"])


def test_instances_and_trials_are_logged_in_the_documented_order(tmp_path: Path) -> None:
    wizard = (ScriptedWizard().at(trial("JATT", 2), 0.1, "pause").at(trial("JATT", 2), 1.0, "resume")
              .at(trial("NAME", 2), 0.05, "success"))
    _, log, _ = run(tmp_path, wizard)
    assert first_instance(log, "NAME")["success_trial"] == 2
    assert [t["outcome"] for t in trials_of(log, "JATT")][:3] == ["timeout", "aborted", "timeout"]
    assert_documented_callback_order(log)
    # docs/rerun.md: every wizard input is logged with its trial (the one running when it came)
    presses = [(w["action"], w.get("task"), w.get("trial")) for w in log.topic("/wizard") if w["action"] != "imitation"]
    assert ("pause", "JATT", 2) in presses and ("resume", None, None) in presses and ("success", "NAME", 2) in presses


def test_an_adaptive_instance_logs_the_plan_it_started_with(tmp_path: Path) -> None:
    """Mode adaptive re-plans the rest after each failure (docs/planning.md); `/task/instance` logs
    the plan the instance started with (as `instance_started` did), `executed` what the re-plans
    made of it. Seed 7's child makes some re-plans change the rest."""
    options = SessionOptions(program=load_scenario(adaptive_scenario(tmp_path)), wizard="simulated",
                             sim_child={"JATT": 4, "NAME": 4}, clock="virtual", log_dir=tmp_path, console=False, seed=7)
    result = execute(options)
    assert result.outcome == "finished"
    log = read_log(result.log_path)
    assert_documented_callback_order(log)
    # every trial outcome updates the belief, once and as it was (docs/planning.md); only a failure re-plans
    trials = [t for t in log.topic("/task/trial") if t["outcome"] != "aborted"]
    beliefs = log.topic("/task/belief")
    assert [(b["task"], b["phase"], b["index"], b["trial"], b["level"], b["outcome"]) for b in beliefs] == [
        (t["task"], t["phase"], t["index"], t["trial"], t["level"], t["outcome"]) for t in trials]
    assert all(b["outcome"] == "timeout" for b in beliefs if "plan" in b)
    adaptive = [i for i in log.topic("/task/instance") if i["mode"] == "adaptive"]
    changed = 0
    for inst in adaptive:
        current = list(inst["plan"])
        for b in log.topic("/task/belief"):
            if (b["task"], b["phase"], b["index"]) == (inst["task"], inst["phase"], inst["index"]) and "plan" in b:
                current = current[: b["trial"]] + b["plan"]
        assert inst["executed"] == current[: len(inst["executed"])]
        changed += current != inst["plan"]
    assert changed, "no re-plan changed a plan: the test would not tell the first plan from the last"


@pytest.mark.parametrize("clip_end, loops", [("hold", False), ("loop", True)])
def test_clip_end_decides_whether_the_parts_clips_loop(tmp_path: Path, clip_end: str, loops: bool) -> None:
    """docs/scenarios.md, `[timing] clip_end`: `hold` the last frame or `loop`; the JATT clips of
    levels 3-4 (the child never responds: every level runs) and the snippet all follow it."""
    scenario = smoke_variant(tmp_path, "clip_end.toml", ("[timing]\n", f'[timing]\nclip_end = "{clip_end}"\n'))
    _, log, _ = run(tmp_path, ScriptedWizard(), scenario=scenario)
    levels = {t["level"] for t in log.topic("/task/trial") if t["task"] == "JATT"}
    clips = [c for c in log.topic("/screen/command") if c["op"] == "clip"]
    assert {3, 4} <= levels and clips
    assert [c["args"]["loop"] for c in clips] == [loops] * len(clips)


def test_after_an_early_success_the_robot_finishes_its_sentence_before_it_moves_on(tmp_path: Path) -> None:
    """docs/design.md: on a success the instance ends and its outcome starts at once, and the
    robot finishes its sentence: the say is not cut off, and the robot's next command (the NAME
    task, here right after the snippet starts) waits for it."""
    scenario = smoke_variant(tmp_path, "no_gap.toml", ("name_task_after_s = 0.5", "name_task_after_s = 0.0"))
    _, log, _ = run(tmp_path, ScriptedWizard().at(trial("JATT", 1), 0.05, "success"), scenario=scenario)
    (t1,) = trials_of(log, "JATT")
    assert t1["outcome"] == "success" and "action_done" not in t1  # the success came while it spoke
    events = log.events
    said = next(i for i, e in enumerate(events) if e.topic == "/robot/command" and e.data["op"] == "say"
                and e.t >= t1["t_start"])
    said_id = events[said].data["id"]
    end = next(i for i, e in enumerate(events) if e.topic == "/robot/event" and e.data.get("id") == said_id
               and e.data["kind"] != "started")
    assert events[end].data["kind"] == "done" and events[end].t > t1["success_at"]
    snippet = next(i for i, e in enumerate(events) if e.topic == "/screen/command" and e.t >= t1["success_at"])
    assert snippet < end  # the outcome did not wait for the sentence
    after = [e.data["op"] for e in events[said + 1:end] if e.topic == "/robot/command"]
    assert after == [], f"the robot was sent {after} while it was still saying the prompt"


def test_a_success_in_the_instant_the_action_ends_counts_and_starts_no_timeout(tmp_path: Path) -> None:
    """A success counts from the action's start (docs/design.md); one that comes in the very turn
    the action finishes (here pressed as the robot reports its JATT level-1 prompt said) is a
    success of that trial: no `action_done`, no timeout deadline."""
    wizard = ScriptedWizard()

    def press_as_the_prompt_ends(parts: SessionParts, runner: Any) -> None:
        _quiet_child(parts, runner, wizard)
        backend = parts.robot.backend
        execute_for_real = backend.execute

        async def execute(op: str, args: dict[str, Any]) -> dict[str, Any]:
            result = await execute_for_real(op, args)
            active = runner.trial
            if op == "say" and active is not None and (active.instance.task, active.trial) == ("JATT", 1):
                runner.wizard_input("success")
            return result

        backend.execute = execute  # type: ignore[method-assign]

    options = SessionOptions(program=load_scenario(SCENARIOS / "smoke.toml"), wizard="simulated",
                             sim_child={"JATT": 4, "NAME": 4}, clock="virtual", log_dir=tmp_path, console=False,
                             seed=1, on_start=press_as_the_prompt_ends)
    log = read_log(execute(options).log_path)
    (t1,) = trials_of(log, "JATT")
    assert t1["outcome"] == "success" and "action_done" not in t1, t1
    assert not [p for p in log.topic("/task/progress") if p["kind"] == "action_done" and p["task"] == "JATT"
                and p["phase"] == "assessment" and p["trial"] == 1]
    assert first_instance(log, "JATT")["success_trial"] == 1


def test_more_than_two_modes_take_turns_in_the_listed_order(tmp_path: Path) -> None:
    """docs/scenarios.md, `[main] modes`: the modes alternate part by part; with more than two
    (scenarios/planning_study.toml lists four) each part takes the next listed mode, in order."""
    scenario = smoke_variant(tmp_path, "three_modes.toml", ('modes = ["therapy", "explore"]', 'modes = ["explore", "optimal", "therapy"]'),
                             ('first_mode = "therapy"', 'first_mode = "optimal"'), ("parts = 2\n", "parts = 5\n"))
    _, log, _ = run(tmp_path, ScriptedWizard(), scenario=scenario)
    main = [i["mode"] for i in log.topic("/task/instance") if i["phase"] == "main" and i["task"] == "JATT"]
    assert main == ["optimal", "therapy", "explore", "optimal", "therapy"]


def test_without_an_assessment_therapy_uses_the_most_supportive_level(tmp_path: Path) -> None:
    """docs/design.md: a missing assessment (here every assessment instance skipped) leaves the
    feature unset; Therapy then plans level 4 throughout and `/profile` says `assessed: false`."""
    wizard = ScriptedWizard().at(trial("JATT", 1), 0.1, "skip").at(trial("NAME", 1), 0.1, "skip")
    outcome, log, _ = run(tmp_path, wizard)
    assert outcome == "finished"
    assert all(i.get("skipped") for i in log.topic("/task/instance") if i["phase"] == "assessment")
    assert log.topic("/profile")[0]["assessed"] is False
    therapy = [i for i in log.topic("/task/instance") if i["mode"] == "therapy"]
    assert therapy and all(i["plan"] == [4, 4, 4, 4] for i in therapy)
