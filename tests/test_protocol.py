"""The study protocol, exactly (issue 13), read back from the MCAP logs of whole sessions.

* JATT levels 1-2 show the part's still on both screens (table 2.1): a clip an earlier trial
  started is replaced by the still before a level without a clip starts.
* Counterbalancing (§2.3.3), crossed: participants 1-4 get the four (first screen, first mode).
* The imitation feature IMIT (§2.4.2): eq. 2.1 over the coded prompts, a /profile record, shown
  by inspect, report and the rerun view.
* The receiver robot shows the 16 behaviours of table 5.2 unless a scenario asks for variants.
* What is the thesis's and what is ours: praise after every imitation prompt; one rule for an
  assessed profile of 5 in `fit` and the planner.
"""
from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest

from conftest import SCENARIOS, nao_session_here
from runtime.core.events import WIZARD_PROMPT, Event
from runtime.log.reader import LogContents, read_log
from runtime.provider.assessment import estimate_feature
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions, SessionParts
from runtime.session.run import execute

STORY = (SCENARIOS.parent / "stories" / "pip-learns-to-fly" / "story.toml").resolve()


def explore_scenario(tmp_path: Path, parts: int = 6) -> Path:
    """smoke.toml with every main part in Explore (the mode that draws levels down and up)."""
    text = (SCENARIOS / "smoke.toml").read_text()
    text = text.replace('story = "../stories/pip-learns-to-fly/story.toml"', f'story = "{STORY}"')
    text = text.replace('parts = 2\nmodes = ["therapy", "explore"]\nfirst_mode = "therapy"',
                        f'parts = {parts}\nmodes = ["explore"]\nfirst_mode = "explore"')
    path = tmp_path / "explore.toml"
    path.write_text(text)
    return path


class _Greeter:
    """Answers the greeting, codes imitations and confirms preconditions; never a task success."""

    def __init__(self, runner: Any, codes: list[int | None]) -> None:
        self.runner = runner
        self.codes = list(codes)

    def on_event(self, event: Event) -> None:
        if event.topic != WIZARD_PROMPT:
            return
        kind = event.data["kind"]
        if kind == "imitation":
            code = self.codes.pop(0) if self.codes else 2
            if code is None:
                return  # left uncoded: the coding window passes
            press: tuple[str, int | None] = ("imitation", code)
        else:
            press = ({"ask_name": "child_answered", "precondition": "confirm"}[kind], None)
        asyncio.get_running_loop().call_later(
            0.1, lambda: self.runner.wizard_input(press[0], source="simulated", value=press[1])
        )


def never_succeeding(codes: list[int | None] = ()) -> Any:  # type: ignore[assignment]
    def on_start(parts: SessionParts, runner: Any) -> None:
        runner.attach_simulated_wizard = lambda parts: parts.bus.subscribe(_Greeter(runner, list(codes)))

    return on_start


def run_session(scenario: Path, tmp_path: Path, seed: int, **kw: Any) -> LogContents:
    options = SessionOptions(program=load_scenario(scenario), wizard="simulated", clock="virtual",
                             log_dir=tmp_path, console=False, seed=seed, **kw)
    result = execute(options)
    assert result.outcome == "finished" and result.log_path is not None
    return read_log(result.log_path)


# --- 1. JATT levels 1-2: the still on both screens ------------------------------------------------

# A seed whose Explore JATT plans contain every direction below (the test checks that it does).
LEVELS_SEED = 1


@pytest.fixture(scope="module")
def explore_log(tmp_path_factory: pytest.TempPathFactory) -> LogContents:
    tmp = tmp_path_factory.mktemp("explore")
    return run_session(explore_scenario(tmp), tmp, LEVELS_SEED, on_start=never_succeeding())


def _screen_commands_during(log: LogContents, trial: dict[str, Any]) -> list[dict[str, Any]]:
    """The screen commands sent from the trial's start until its action had finished."""
    end = trial.get("action_done", trial["t_end"])
    return [e.data for e in log.events if e.topic == "/screen/command" and trial["t_start"] <= e.t <= end]


def _screen_state_before(log: LogContents, t: float, screen: str) -> dict[str, Any]:
    last: dict[str, Any] = {"op": "black"}
    for e in log.events:
        if e.t >= t:
            break
        if e.topic == "/screen/command" and e.data["screen"] == screen and e.data["op"] not in ("preload",):
            last = e.data
    return last


def _transitions(log: LogContents, before: int, after: int) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    trials = [t for t in log.topic("/task/trial") if t["task"] == "JATT" and t["phase"] == "main"]
    by_instance: dict[int, list[dict[str, Any]]] = {}
    for t in trials:
        by_instance.setdefault(t["index"], []).append(t)
    return [(a, b) for ts in by_instance.values() for a, b in zip(ts, ts[1:], strict=False)
            if (a["level"], b["level"]) == (before, after)]


@pytest.mark.parametrize(("before", "after"), [(4, 1), (3, 2)])
def test_a_level_without_a_clip_after_a_clip_shows_the_still_again(
    explore_log: LogContents, before: int, after: int
) -> None:
    story = load_scenario(SCENARIOS / "smoke.toml").story  # type: ignore[attr-defined]
    pairs = _transitions(explore_log, before, after)
    assert pairs, f"seed {LEVELS_SEED} no longer plans {before}→{after}: pick another"
    for first, second in pairs:
        part = story.part(next(i["part"] for i in explore_log.topic("/task/instance")
                               if (i["task"], i["phase"], i["index"]) == ("JATT", "main", second["index"])))
        target, other = second["screen"], "right" if second["screen"] == "left" else "left"
        playing = _screen_state_before(explore_log, second["t_start"], target)
        assert (playing["op"], playing["args"]["media"]) == ("clip", part.clip)  # the earlier level's clip
        sent = _screen_commands_during(explore_log, second)
        assert [(c["screen"], c["op"], c["args"]) for c in sent] == [(target, "image", {"media": part.still})]
        assert _screen_state_before(explore_log, second["t_start"], other)["args"] == {"media": part.still}
        # The still goes up before the robot starts the level (its gaze shift).
        after_start = [e for e in explore_log.events if e.t >= second["t_start"]]
        first_of = [e.topic for e in after_start if e.topic in ("/robot/command", "/screen/command")]
        assert first_of[0] == "/screen/command"


def test_a_muted_level_after_a_sounding_one_mutes_the_clip(explore_log: LogContents) -> None:
    """4→3: the clip plays on, muted (table 2.1 level 3), on the target screen only."""
    pairs = _transitions(explore_log, 4, 3)
    assert pairs, f"seed {LEVELS_SEED} no longer plans 4→3: pick another"
    for _, second in pairs:
        sent = _screen_commands_during(explore_log, second)
        assert [(c["screen"], c["op"], c["args"]["muted"], c["args"]["sound"]) for c in sent] == [
            (second["screen"], "clip", True, "none")
        ]


def test_a_clip_level_after_a_still_level_starts_the_clip_with_sound(explore_log: LogContents) -> None:
    """1→4: level 1 leaves the still alone (it is up already); level 4 starts the clip with its sound."""
    pairs = _transitions(explore_log, 1, 4)
    assert pairs, f"seed {LEVELS_SEED} no longer plans 1→4: pick another"
    for first, second in pairs:
        assert _screen_state_before(explore_log, first["t_start"], first["screen"])["op"] == "image"
        assert _screen_commands_during(explore_log, first) == []
        sent = _screen_commands_during(explore_log, second)
        assert [(c["screen"], c["op"], c["args"]["muted"], c["args"]["sound"]) for c in sent] == [
            (second["screen"], "clip", False, "localised")
        ]


# --- 2. Counterbalancing, crossed -----------------------------------------------------------------

CROSSED = {1: ("left", "therapy"), 2: ("right", "explore"), 3: ("left", "explore"), 4: ("right", "therapy")}


@pytest.fixture(scope="module")
def participant_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[int, LogContents]:
    tmp = tmp_path_factory.mktemp("participants")
    scenario = tmp / "two-modes.toml"  # smoke.toml with both factors counterbalanced
    scenario.write_text((SCENARIOS / "smoke.toml").read_text()
                        .replace('story = "../stories/', f'story = "{SCENARIOS.parent}/stories/')
                        .replace('first_mode = "therapy"', 'first_mode = "counterbalanced"')
                        .replace("[assessment]\nparts = 1", "[assessment]\nparts = 2"))
    return {p: run_session(scenario, tmp / str(p), seed=5, participant=p, sim_child={"JATT": 2, "NAME": 2})
            for p in range(1, 9)}


def _first_screen_and_mode(log: LogContents) -> tuple[str, str]:
    jatt = [i for i in log.topic("/task/instance") if i["task"] == "JATT"]
    assess = [i["screen"] for i in jatt if i["phase"] == "assessment"]
    assert assess[1] != assess[0]  # the assessment alternates from the first screen
    return assess[0], next(i["mode"] for i in jatt if i["phase"] == "main")


def test_participants_1_to_4_get_the_four_combinations(participant_logs: dict[int, LogContents]) -> None:
    seen = {p: _first_screen_and_mode(participant_logs[p]) for p in range(1, 9)}
    assert {p: seen[p] for p in range(1, 5)} == CROSSED
    assert {p: seen[p + 4] for p in range(1, 5)} == CROSSED  # and so on every four
    for block in ((1, 2), (3, 4)):  # two consecutive participants balance each factor on its own
        assert {seen[p][0] for p in block} == {"left", "right"}
        assert {seen[p][1] for p in block} == {"therapy", "explore"}


def test_the_log_and_inspect_name_first_screen_and_first_mode(participant_logs: dict[int, LogContents]) -> None:
    for p, (screen, mode) in CROSSED.items():
        log = participant_logs[p]
        start = next(s for s in log.topic("/session") if s["kind"] == "start")
        assert start["counterbalancing"] == {"first_screen": screen, "first_mode": mode, "fixed": []}
        shown = nao_session_here("inspect", str(log.path))
        assert shown.returncode == 0, shown.stderr
        assert f"counterbalancing: first screen {screen} (assessment), first mode {mode} (main phase)" in shown.stdout
        as_json = json.loads(nao_session_here("inspect", "--json", str(log.path)).stdout)
        assert as_json["counterbalancing"]["first_mode"] == mode


def test_inspect_says_when_the_scenario_fixed_a_factor(tmp_path: Path) -> None:
    log = run_session(SCENARIOS / "smoke.toml", tmp_path, seed=5, participant=2)  # smoke fixes first_mode
    shown = nao_session_here("inspect", str(log.path)).stdout
    assert "first screen right (assessment), first mode therapy (main phase) (first mode fixed by the scenario)" in shown


# --- 3. The imitation feature (§2.4.2) ------------------------------------------------------------


def full_story_scenario(tmp_path: Path) -> Path:
    """smoke.toml's quick timing over the study's 4 + 8 parts (the four imitation prompts)."""
    text = (SCENARIOS / "smoke.toml").read_text().replace('story = "../stories/', f'story = "{SCENARIOS.parent}/stories/')
    text = text.replace("[assessment]\nparts = 1", "[assessment]\nparts = 4").replace("[main]\nparts = 2", "[main]\nparts = 8")
    path = tmp_path / "full.toml"
    path.write_text(text)
    return path


def _imitation_log(tmp_path: Path, codes: list[int | None]) -> LogContents:
    return run_session(full_story_scenario(tmp_path), tmp_path, seed=2, on_start=never_succeeding(codes))


@pytest.mark.parametrize(
    ("codes", "imit"),
    [
        ([1, None, 3, 2], 2),  # an uncoded prompt is left out: mean of [1, 3, 2]
        ([2, 1, 1, 2], 1),  # mean 1.5: eq. 2.1 drops the first sample, (1 + 1 + 2) / 3 → 1 (rounding 1.5 would give 2)
        ([3, 3, 3, 3], 3),
    ],
)
def test_imit_is_eq_2_1_of_the_coded_prompts(tmp_path: Path, codes: list[int | None], imit: int) -> None:
    log = _imitation_log(tmp_path, codes)
    coded = [c for c in codes if c is not None]
    given = [s["coding"] for s in log.topic("/story") if s["kind"] == "imitation" and "coding" in s]
    assert given == codes  # the codes the wizard gave, prompt by prompt
    first, last = log.topic("/profile")
    assert "IMIT" not in first  # the assessment's record, before any prompt (they are in the main phase)
    assert last["IMIT"] == imit == estimate_feature(coded)
    assert last["samples"]["IMIT"] == coded
    assert last["imitation"] == {"prompts": 4, "given": 4, "coded": len(coded)}
    assert (last["RJA"], last["RNA"], last["samples"]["RJA"]) == (first["RJA"], first["RNA"], first["samples"]["RJA"])
    # It comes once the last prompt is coded, before the session goes on.
    t_last_prompt = [e.t for e in log.events if e.topic == "/story" and "coding" in e.data][-1]
    profile_t = [e.t for e in log.events if e.topic == "/profile"][-1]
    assert t_last_prompt <= profile_t < max(e.t for e in log.events if e.topic == "/task/trial")


def test_imit_in_inspect_report_and_the_rerun_view(tmp_path: Path) -> None:
    from test_rerun import rrd_rows, timed

    log = _imitation_log(tmp_path, [1, None, 3, 2])
    expected = "imitation: IMIT=2 (samples [1, 3, 2], 3 of 4 prompts coded)"
    shown = nao_session_here("inspect", str(log.path))
    assert shown.returncode == 0 and expected in shown.stdout, shown.stdout
    reported = nao_session_here("report", str(log.path))
    assert reported.returncode == 0 and f"session {log.session['session_id']} (participant 1): RJA=" in reported.stdout and expected in reported.stdout
    as_json = json.loads(nao_session_here("report", "--json", str(log.path)).stdout)
    assert as_json["profiles"][str(log.path)]["IMIT"] == 2
    rrd = tmp_path / "replay.rrd"
    replayed = nao_session_here("replay", str(log.path), "--save", str(rrd))
    assert replayed.returncode == 0, replayed.stderr
    rows = rrd_rows(rrd)
    assert [v for _, v in timed(rows, "/profile/IMIT", "Scalars:scalars")] == [2.0]
    doc = timed(rows, "/profile", "TextDocument:text")[-1][1]
    assert "| IMIT | 2 | 1-3-2 |" in doc and "3 of 4 prompts coded" in doc


def test_no_prompt_coded_logs_imit_none(tmp_path: Path) -> None:
    last = _imitation_log(tmp_path, [None, None, None, None]).topic("/profile")[-1]
    assert last["IMIT"] is None and last["samples"]["IMIT"] == [] and last["imitation"]["coded"] == 0


# --- 4. The receiver robot: table 5.2's 16 behaviours by default ----------------------------------

RECEIVER = SCENARIOS / "receiver_training.toml"


def _receiver_log(tmp_path: Path, scenario: Path, profiles: str, seed: int) -> LogContents:
    return run_session(scenario, tmp_path, seed=seed, profile=profiles)


def _shown(log: LogContents) -> set[str]:
    return {i for d in log.topic("/receiver") if d["kind"] == "customisation" for ids in d["selection"].values()
            for i in ids}


# Profiles whose values have a variant of ours (RNA 0, LANG 0 and 3, PNT 0 and 3), LANG × PNT crossed.
WITH_VARIANTS = "RNA=0,RJA=0,LANG=0,PNT=0;RNA=0,RJA=1,LANG=0,PNT=3;RNA=0,RJA=2,LANG=3,PNT=0;RNA=0,RJA=3,LANG=3,PNT=3"


def test_the_receiver_robot_shows_only_table_5_2_by_default(tmp_path: Path) -> None:
    from behaviours.receiver_behaviours import load_behaviours

    thesis = {b.id for b in load_behaviours(None).behaviours if b.thesis}
    assert len(thesis) == 16
    shown: set[str] = set()
    for seed in range(1, 6):  # GBS's ties would be broken by the seed: there must be none to break
        shown |= _shown(_receiver_log(tmp_path / str(seed), RECEIVER, WITH_VARIANTS, seed))
    assert shown <= thesis and {"RNA0", "LANG0", "LANG3", "PNT0", "PNT3"} <= shown


def test_variants_only_when_the_scenario_asks(tmp_path: Path) -> None:
    asked = tmp_path / "variants.toml"
    asked.write_text(RECEIVER.read_text().replace("\nvariants = false\n", "\nvariants = true\n"))
    shown: set[str] = set()
    for seed in range(1, 9):
        shown |= _shown(_receiver_log(tmp_path / str(seed), asked, WITH_VARIANTS, seed))
    assert {"LANG0-delighted", "PNT3-flat"} & shown  # GBS chose among them
    pinned = tmp_path / "pinned.toml"
    pinned.write_text(RECEIVER.read_text().replace("pinned = []", 'pinned = ["RNA0-second-call"]'))
    assert "RNA0-second-call" in _shown(_receiver_log(tmp_path / "pinned", pinned, WITH_VARIANTS, 1))
    assert "\nvariants = false\n" in RECEIVER.read_text()  # the shipped scenario says so


def test_a_behaviour_file_without_table_5_2_for_a_value_is_refused_by_name(tmp_path: Path) -> None:
    from behaviours.receiver_behaviours import default_behaviours_path

    text = default_behaviours_path().read_text()
    mine = tmp_path / "mine.toml"  # RNA0 (table 5.2) removed: only the variant is left for RNA=0
    start = text.index('[[behaviour]]\nid = "RNA0"')
    mine.write_text(text[:start] + text[text.index("[[behaviour]]", start + 5):])
    scenario = tmp_path / "s.toml"
    scenario.write_text(RECEIVER.read_text().replace("\nvariants = false\n", '\nvariants = false\nfile = "mine.toml"\n'))
    done = nao_session_here("validate", str(scenario))
    assert done.returncode == 2
    assert "no behaviour for RNA=0 among those of table 5.2" in done.stderr and "variants = true" in done.stderr


# --- 6. One rule each: praise, an assessed 5 --------------------------------------------------------


def test_praise_follows_every_imitation_prompt_whatever_its_code(tmp_path: Path) -> None:
    story = load_scenario(SCENARIOS / "smoke.toml").story  # type: ignore[attr-defined]
    log = _imitation_log(tmp_path, [3, None, 1, 2])
    story_events = log.topic("/story")
    codings = [i for i, s in enumerate(story_events) if "coding" in s]
    assert [story_events[i]["coding"] for i in codings] == [3, None, 1, 2]
    for i in codings:  # the next thing the robot says is the part's praise, coded or not
        part = story.part(story_events[i]["part"])
        assert story_events[i + 1]["text"] == part.imitation.praise


def test_an_assessed_5_is_profile_4_for_fit_and_for_the_planner(explore_log: LogContents) -> None:
    from runtime.analysis.fit_logs import fit_rows
    from runtime.core.events import model_profile
    from runtime.planning.oassistme import load_params
    from runtime.provider.modes import plan_for

    import numpy as np

    profile = explore_log.topic("/profile")[-1]
    assert (profile["RJA"], profile["RNA"]) == (5, 5)  # the child never succeeded: 5 is what the log keeps
    params = load_params()
    costs = {t: params.task(t).costs for t in ("JATT", "NAME")}
    rows = fit_rows(explore_log, modes=["explore"], costs=costs)
    assert rows and {r["profile"] for r in rows} == {4}
    planned: list[int] = []
    plan_for("optimal", "NAME", feature=5, horizon=4, rng=np.random.default_rng(0),
             optimal=lambda task, p, horizon: planned.append(p) or [4] * horizon)
    assert planned == [4] == [model_profile(5)]


# --- 5. The first still is loaded on both pages before the session begins (real Chromium) --------


def test_the_greeting_waits_until_both_pages_have_the_first_parts_media(tmp_path: Path) -> None:
    """A real session on real pages: the left page cannot fetch the first clip, so the session
    names it and waits; a fresh left page loads it and the greeting begins only then."""
    import os
    import subprocess

    from conftest import CLI, REPO, FakeRobotProcess, end_session, free_port
    from test_browser_screens import CHROMIUM, CHROMIUM_FLAGS, NO_BROWSER, VIEW
    from test_screen_status import Lines

    if NO_BROWSER:
        pytest.skip(NO_BROWSER)
    from playwright.sync_api import sync_playwright

    story = load_scenario(SCENARIOS / "smoke.toml").story  # type: ignore[attr-defined]
    first = story.story.parts[0]
    port = free_port()
    token = "protocol-test-token"  # the session's screens token, known to the test through NAO_SCREENS_TOKEN
    urls = {s: f"http://127.0.0.1:{port}/screen/{s}?token={token}" for s in ("left", "right")}
    robot = FakeRobotProcess(free_port(), "--time-scale", "0.25").start()
    proc = subprocess.Popen([*CLI, "run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot",
                             f"fake+{robot.address}", "--clock", "real", "--screens", f"browser:{port}",
                             "--log-dir", str(tmp_path), "--seed", "3"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "NAO_SCREENS_TOKEN": token})
    try:
        assert proc.stdout is not None
        lines = Lines(proc.stdout)
        lines.wait_for("waiting for the left screen to connect")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
            broken = browser.new_page(viewport=VIEW)
            broken.route(f"**/media/{first.clip}*", lambda route: route.abort())
            broken.goto(urls["left"])
            browser.new_page(viewport=VIEW).goto(urls["right"])
            waiting = lines.wait_for("waiting for the screens to load the first part's media")
            assert f"not loaded yet: left screen {first.clip}" in waiting and "right screen" not in waiting
            browser.new_page(viewport=VIEW).goto(urls["left"])  # replaces the broken page
            out, err = proc.communicate(timeout=150)
            browser.close()
    finally:
        end_session(proc, robot)
    assert proc.returncode == 0, "".join(lines.seen) + out + err
    log = read_log(next(tmp_path.glob("*.mcap")))
    events = log.events
    greeting = next(i for i, e in enumerate(events) if e.topic == "/robot/command" and e.data["op"] == "say")
    first_image = next(i for i, e in enumerate(events) if e.topic == "/screen/command" and e.data["op"] == "image")
    loaded: dict[tuple[str, str], list[int]] = {}
    for i, e in enumerate(events):
        if e.topic == "/screen/event" and e.data["kind"] == "media_loaded":
            loaded.setdefault((e.data["screen"], e.data["media"]), []).append(i)
    for screen in ("left", "right"):
        for media in (first.still, first.clip):
            assert loaded[(screen, media)][0] < first_image < greeting  # loaded, then the still, then the greeting
    error = next(i for i, e in enumerate(events) if e.topic == "/screen/event" and e.data["kind"] == "page_error")
    assert events[error].data["media"] == first.clip  # the broken page could not fetch it …
    assert error < loaded[("left", first.clip)][0] < first_image  # … so the session waited for the page replacing it
    assert events[first_image].data["args"] == {"media": first.still}
    shown = [e.data for e in events if e.topic == "/screen/event" and e.data["kind"] == "image_shown"]
    assert {d["screen"] for d in shown if d["media"] == first.still} == {"left", "right"}


def test_on_a_real_page_the_still_replaces_the_clip_of_a_higher_level(tmp_path: Path) -> None:
    """4→1 on real Chromium: after level 4's clip, level 1's still is what the page shows, and
    the clip is paused and muted (the page's own state and reports)."""
    from test_browser_screens import NO_BROWSER, rig, run
    from test_browser_screens import story_path as make_story

    if NO_BROWSER:
        pytest.skip(NO_BROWSER)
    from behaviours.action_scales import ActionContext, load_action_scales
    from runtime.core.bus import EventBus
    from runtime.robots.fake import InProcessFakeRobot
    from runtime.robots.port import Robot
    from runtime.screens.port import Screens

    story = make_story.__wrapped__(tmp_path)  # type: ignore[attr-defined]

    async def body() -> None:
        async with rig(story, jatt_sound="screen_speakers") as r:
            left, right = await r.open("left"), await r.open("right")
            bus = EventBus(r.backend.clock)
            screens = Screens(r.backend, bus, {})
            robot = Robot(InProcessFakeRobot(), bus)
            jatt = load_action_scales()["JATT"]
            ctx = ActionContext(robot=robot, screens=screens, target_screen="left", child_name="friend",
                                clip="media/a.webm", still="media/a.png")
            mark = r.events.mark()
            await screens.both("image", media="media/a.png")
            await r.events.wait_for(20, since=mark, screen="right", kind="image_shown")
            await jatt.perform(4, ctx)
            started = await r.events.wait_for(20, since=mark, screen="left", kind="clip_started")
            assert started["muted"] is False and started["media"] == "media/a.webm"
            mark = r.events.mark()
            await jatt.perform(1, ctx)
            shown = await r.events.wait_for(20, since=mark, screen="left", kind="image_shown")
            assert shown["media"] == "media/a.png"
            state = await left.evaluate("window.screenState()")
            assert state["shown"] == ["media/a.png"] and state["clip"] is None
            assert all(v["paused"] and v["muted"] for v in state["videos"])
            assert (await right.evaluate("window.screenState()"))["shown"] == ["media/a.png"]  # kept its still

    run(body)
