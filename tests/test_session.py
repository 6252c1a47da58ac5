"""Whole sessions in virtual time: structure, modes, counterbalancing, profile, log contract."""
from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from conftest import SCENARIOS, shared_scope, nao_session
from runtime.session.run import execute
from runtime.core.events import SCHEMAS
from runtime.core.events import NO_SUCCESS
from test_references import THERAPY_BY_HAND, reference_eq_2_1  # written from the thesis, not from our code
from runtime.log.reader import LogContents, read_log
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions

from runtime.session.run import SessionResult

CHILD = "Zorblax"


def simulate(tmp_path: Path, scenario: str = "storytelling.toml", **kw: Any) -> tuple[SessionResult, LogContents]:
    options = SessionOptions(program=load_scenario(SCENARIOS / scenario), wizard="simulated",
                             clock="virtual", log_dir=tmp_path, console=False,
                             **{"seed": 7, "child_name": CHILD, **kw})
    result = execute(options)
    assert result.log_path is not None
    return result, read_log(result.log_path)


@pytest.fixture(scope=shared_scope)
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[SessionResult, LogContents]:
    return simulate(tmp_path_factory.mktemp("logs"), sim_child={"JATT": 2, "NAME": 3}, participant=3)


def test_phases_in_study_order(session: tuple[SessionResult, LogContents]) -> None:
    result, log = session
    assert result.outcome == "finished"
    assert [p["phase"] for p in log.topic("/phase")] == ["greeting", "assessment", "theme", "main", "farewell"]
    kinds = [s["kind"] for s in log.topic("/session")]
    assert kinds[0] == "start" and kinds[-1] == "end"


def test_instances_per_phase_and_task(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    instances = log.topic("/task/instance")
    assessment = [i for i in instances if i["phase"] == "assessment"]
    main = [i for i in instances if i["phase"] == "main"]
    assert [(i["task"], i["index"]) for i in assessment] == [(t, n) for n in range(1, 5) for t in ("JATT", "NAME")]
    assert [(i["task"], i["index"]) for i in main] == [(t, n) for n in range(1, 9) for t in ("JATT", "NAME")]
    assert all(i["mode"] == "assess" and i["plan"] == [1, 2, 3, 4] for i in assessment)


def test_every_instance_runs_its_plan_until_success(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    trials = log.topic("/task/trial")
    for inst in log.topic("/task/instance"):
        executed = inst["executed"]
        assert executed == inst["plan"][: len(executed)]
        mine = [t for t in trials if (t["task"], t["phase"], t["index"]) == (inst["task"], inst["phase"], inst["index"])]
        assert [t["level"] for t in mine] == executed
        assert [t["trial"] for t in mine] == list(range(1, len(executed) + 1))
        if inst["success_trial"] is None:
            assert len(executed) == len(inst["plan"]) and all(t["outcome"] == "timeout" for t in mine)
        else:
            assert len(executed) == inst["success_trial"]
            assert mine[-1]["outcome"] == "success" and all(t["outcome"] == "timeout" for t in mine[:-1])
            assert inst["success_level"] == executed[-1]


def test_timeout_runs_from_the_end_of_the_action(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    for trial in log.topic("/task/trial"):
        assert trial["t_end"] >= trial["t_start"]
        if trial["outcome"] == "timeout":
            assert trial["t_end"] - trial["action_done"] == pytest.approx(3.5, abs=1e-6)
        else:
            assert trial["t_start"] <= trial["success_at"] <= trial["t_end"]


def test_profile_is_eq_2_1_of_the_assessment_samples(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    profile, with_imitation = log.topic("/profile")  # the assessment's, then the same with IMIT
    assert {k: with_imitation[k] for k in profile} == {**profile, "samples": with_imitation["samples"]}
    samples = {"JATT": [], "NAME": []}
    for inst in log.topic("/task/instance"):
        if inst["phase"] == "assessment":
            samples[inst["task"]].append(inst["success_level"] or NO_SUCCESS)
    assert profile["samples"] == {"RJA": samples["JATT"], "RNA": samples["NAME"]}
    assert with_imitation["samples"] == {**profile["samples"], "IMIT": with_imitation["samples"]["IMIT"]}
    assert profile["RJA"] == reference_eq_2_1(samples["JATT"])
    assert profile["RNA"] == reference_eq_2_1(samples["NAME"])


def test_main_phase_modes_alternate_and_therapy_uses_the_profile(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    profile = log.topic("/profile")[0]
    main = [i for i in log.topic("/task/instance") if i["phase"] == "main"]
    modes = [i["mode"] for i in main if i["task"] == "JATT"]
    assert modes == ["explore", "therapy"] * 4  # participant 3: left screen, Explore first (docs/design.md)
    for inst in main:
        feature = profile["RJA"] if inst["task"] == "JATT" else profile["RNA"]
        if inst["mode"] == "therapy":
            assert inst["plan"] == THERAPY_BY_HAND[feature]
        assert all(1 <= level <= 4 for level in inst["plan"])


def test_counterbalanced_screens(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    jatt = [i for i in log.topic("/task/instance") if i["task"] == "JATT"]
    assess = [i["screen"] for i in jatt if i["phase"] == "assessment"]
    main = [i["screen"] for i in jatt if i["phase"] == "main"]
    assert assess == ["left", "right", "left", "right"]  # odd participant starts left
    assert main.count("left") == main.count("right") == 4
    assert max(len(list(g)) for _, g in itertools.groupby(main)) <= 2
    names = {(i["phase"], i["index"]): i["screen"] for i in log.topic("/task/instance") if i["task"] == "NAME"}
    assert all(names[(i["phase"], i["index"])] == i["screen"] for i in jatt)  # NAME calls back from that screen


def test_even_participant_starts_right_and_with_explore(tmp_path: Path) -> None:
    _, log = simulate(tmp_path, participant=2)
    jatt = [i for i in log.topic("/task/instance") if i["task"] == "JATT"]
    assert jatt[0]["screen"] == "right"
    assert [i["mode"] for i in jatt if i["phase"] == "main"][:2] == ["explore", "therapy"]


def test_screens_follow_the_task_outcomes(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    commands = log.topic("/screen/command")
    story = load_scenario(SCENARIOS / "storytelling.toml").story
    for inst in [i for i in log.topic("/task/instance") if i["task"] == "JATT"]:
        clip = story.part(inst["part"]).clip
        plays = [c for c in commands if c["args"].get("media") == clip and c["op"] == "clip"]
        assert plays and all(c["screen"] == inst["screen"] for c in plays)
        first_video_level = next((level for level in inst["executed"] if level >= 3), None)
        assert plays[0]["args"]["muted"] == (first_video_level == 3)  # level 3 muted; 4 and outcome with sound
    stops = [c for c in commands if c["op"] == "stop"]
    assert len(stops) == 12  # every NAME outcome stops that part's video
    assert commands[-1]["op"] == "black" and commands[-2]["op"] == "black"  # safe stop: both black


def test_level_elements_reach_the_robot(session: tuple[SessionResult, LogContents]) -> None:
    """Each executed level sends exactly the primitives table 2.1 gives it."""
    _, log = session
    commands = log.events
    trials = log.topic("/task/trial")
    expected = {("JATT", 1): {"look_at", "say"}, ("JATT", 2): {"look_at", "say", "point"},
                ("JATT", 3): {"look_at", "say", "point"}, ("JATT", 4): {"look_at", "say", "point"},
                ("NAME", 1): {"look_at", "say"}, ("NAME", 2): {"look_at", "say"},
                ("NAME", 3): {"look_at", "say", "leds"}, ("NAME", 4): {"look_at", "say", "leds", "wave"}}
    for trial in trials:
        ops = {e.data["op"] for e in commands if e.topic == "/robot/command" and
               trial["t_start"] <= e.t <= trial.get("action_done", trial["t_end"])}
        assert expected[(trial["task"], trial["level"])] <= ops, trial


def test_log_messages_match_their_schemas(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    for event in log.events:
        jsonschema.validate(event.data, SCHEMAS[event.topic])


def test_metadata_and_attachment(session: tuple[SessionResult, LogContents]) -> None:
    result, log = session
    meta = log.session
    for key in ("scenario_path", "scenario_sha256", "version", "seed", "participant", "clock", "robot_backend"):
        assert meta[key], key
    assert meta["seed"] == "7" and meta["participant"] == "3" and meta["clock"] == "virtual"
    assert log.attachments["storytelling.toml"] == (SCENARIOS / "storytelling.toml").read_bytes()
    assert not log.damaged


def _everything(log: LogContents) -> str:
    """All decoded text of a log (the file itself is zstd-compressed)."""
    return json.dumps([[e.topic, e.data] for e in log.events]) + json.dumps(log.metadata) + \
        b"".join(log.attachments.values()).decode("utf-8", "replace")


def test_child_name_stays_out_of_the_log(session: tuple[SessionResult, LogContents]) -> None:
    result, log = session
    assert CHILD.lower() not in _everything(log).lower()
    said = [e.data["args"]["text"] for e in log.events if e.topic == "/robot/command" and e.data["op"] == "say"]
    assert any("[Name]" in text for text in said)


def test_child_name_logged_only_when_asked(tmp_path: Path) -> None:
    _, log = simulate(tmp_path, scenario="smoke.toml", log_child_name=True)
    assert CHILD in _everything(log)


def test_same_seed_same_session(tmp_path: Path) -> None:
    def fingerprint(log: LogContents) -> list[Any]:
        keep = ("/task/instance", "/task/trial", "/robot/command", "/screen/command", "/wizard")
        return [(e.topic, round(e.t, 6), e.data) for e in log.events if e.topic in keep]

    _, a = simulate(tmp_path / "a", seed=11)
    _, b = simulate(tmp_path / "b", seed=11)
    _, c = simulate(tmp_path / "c", seed=12)
    assert fingerprint(a) == fingerprint(b)
    assert fingerprint(a) != fingerprint(c)


def test_imitation_prompts_are_coded(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    coded = [s for s in log.topic("/story") if s["kind"] == "imitation" and "coding" in s]
    assert sorted(s["imitation"] for s in coded) == ["cover_eyes", "fly", "look_around", "run"]
    assert all(s["coding"] in (1, 2, 3) for s in coded)


def test_greeting_asks_until_answered(session: tuple[SessionResult, LogContents]) -> None:
    _, log = session
    answered = [s for s in log.topic("/story") if s.get("answered_by")]
    assert len(answered) == 1 and answered[0]["answered_by"] in ("child", "parent")
    asks = [e for e in log.topic("/wizard/prompt") if e["kind"] == "ask_name"]
    assert len(asks) == answered[0]["asks"]


def test_optimal_mode_uses_oassistme(tmp_path: Path) -> None:
    from runtime.planning import oassistme as planning

    text = (SCENARIOS / "storytelling.toml").read_text().replace('modes = ["therapy", "explore"]',
                                                                 'modes = ["optimal", "explore"]')
    text = text.replace('"../stories/', f'"{(SCENARIOS.parent / "stories").as_posix()}/')
    path = tmp_path / "optimal.toml"
    path.write_text(text)
    options = SessionOptions(program=load_scenario(path), wizard="simulated", clock="virtual", log_dir=tmp_path,
                             console=False, seed=5)
    result = execute(options)
    log = read_log(result.log_path)
    profile = log.topic("/profile")[0]  # the assessment's (a second one adds IMIT)
    params = planning.load_params()
    optimal = [i for i in log.topic("/task/instance") if i["mode"] == "optimal"]
    assert len(optimal) == 8
    for inst in optimal:
        feature = profile["RJA"] if inst["task"] == "JATT" else profile["RNA"]
        best = planning.plan(params.task(inst["task"]), min(max(feature, 1), 4), 4, params.reward)
        assert inst["plan"] == list(best.sequence)


def test_demo_command(tmp_path: Path) -> None:
    done = nao_session("demo", "--log-dir", str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert "assessed profile" in done.stdout and "log:" in done.stdout
    assert list(tmp_path.glob("*.mcap"))
