"""The receiver tasks: the robot as a simulated child (thesis chapter 5), checked on MCAP logs.

Every behaviour gets a perception script that performs its task's action scale (table 5.1,
levels repeated), run as a whole session on the fake robot in virtual time; the assertions read
the robot commands back from the log: what it says, where it looks, whether it points, at which
action it responds and what it ignores.
"""
from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from behaviours.receiver_behaviours import FEATURES, load_behaviours
from conftest import SCENARIOS, nao_session, nao_session_here
from runtime.session.run import execute
from runtime.core.errors import UserError
from runtime.core.events import SCHEMAS, Event
from runtime.adossim.gbs import channels_compatible, covers, gbs, maximum_cliques
from runtime.receiver.scripts import load_perception_script
from runtime.receiver.profiles import customisations, parse_profile_spec
from runtime.receiver.program import load_receiver
from runtime.robots.factory import parse_robot
from runtime.session.contracts import KindOptions
from runtime.log.reader import LogContents, read_log
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions
from runtime.receiver.training import training_report

SCENARIO = SCENARIOS / "receiver_training.toml"
THERAPIST, FAMILIAR = -55.0, 55.0          # the shipped calibration: familiar on the robot's left
GAP = 6.0
SOUND_AZIMUTH = -15.0

# The action scales of table 5.1 as perception events, each level repeated (twice, touch and
# the object's sound too, to check that a repeated action gives the same response).
SCALES: dict[str, list[dict[str, Any]]] = {
    "NAME": [{"event": "word", "text": "NAO!", "azimuth_deg": THERAPIST}] * 2
            + [{"event": "word", "text": "NAO!", "azimuth_deg": FAMILIAR}] * 2
            + [{"event": "touch", "sensor": "head_front"}] * 2,
    "JATT": [{"event": "word", "text": "Look!", "azimuth_deg": THERAPIST}] * 2
            + [{"event": "word", "text": "Look at THAT!", "azimuth_deg": THERAPIST}] * 2
            + [{"event": "sound", "azimuth_deg": SOUND_AZIMUTH, "energy": 0.8}] * 2,
    "SNACK": [{"event": "word", "text": "Which snack do you like?", "azimuth_deg": THERAPIST}] * 2,
}
LEVELS = {"NAME": [1, 1, 2, 2, 3, 3], "JATT": [1, 1, 2, 2, 3, 3], "SNACK": [1, 1]}


def write_script(path: Path, events: list[dict[str, Any]], start: float = 1.0, gap: float = GAP) -> list[float]:
    times = [start + i * gap for i in range(len(events))]
    path.write_text("".join(json.dumps({"t": t, **e}) + "\n" for t, e in zip(times, events)), encoding="utf-8")
    return times


def scenario_copy(tmp_path: Path, *, pinned: list[str] | None = None, replace: dict[str, str] | None = None) -> Path:
    """The shipped scenario with a few settings changed (so the shipped file is what is tested)."""
    text = SCENARIO.read_text(encoding="utf-8")
    for old, new in {**({"pinned = []": f"pinned = {json.dumps(pinned)}"} if pinned else {}), **(replace or {})}.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "scenarios" / "receiver.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def run(tmp_path: Path, profile: str, script: Path | None, scenario: Path = SCENARIO, seed: int = 1,
        **kw: Any) -> LogContents:
    options = SessionOptions(program=load_scenario(scenario), wizard="simulated", clock="virtual",
                             log_dir=tmp_path / "logs", console=False, profile=profile, perception_script=script,
                             seed=seed, **kw)
    result = execute(options)
    assert result.outcome == "finished", result.outcome
    assert result.log_path is not None
    return read_log(result.log_path)


@dataclass
class Response:
    started: dict[str, Any]
    t: float
    commands: list[tuple[float, str, dict[str, Any]]]   # (t, op, args), breathing and the return to idle left out

    def ops(self, op: str) -> list[Any]:
        key = {"say": "text", "look_at": "target", "point": "target", "leds": "pattern"}[op]
        return [args[key] for _, o, args in self.commands if o == op]


def responses(log: LogContents) -> list[Response]:
    """Each response with the robot commands sent between its start and its end (by sequence)."""
    out: list[Response] = []
    current: Response | None = None
    for event in log.events:
        if event.topic == "/receiver" and event.data["kind"] == "response_started":
            current = Response(event.data, event.t, [])
        elif event.topic == "/receiver" and event.data["kind"] == "response_done":
            assert current is not None
            _drop_return_to_idle(current)
            out.append(current)
            current = None
        elif event.topic == "/robot/command" and current is not None and event.data["op"] != "breathing":
            current.commands.append((event.t, event.data["op"], event.data["args"]))
    assert current is None, "a response never finished"
    return out


def _drop_return_to_idle(response: Response) -> None:
    while response.commands and (response.commands[-1][1:] == ("look_at", {"target": "front"})
                                 or response.commands[-1][1:] == ("leds", {"pattern": "on", "color": "white",
                                                                           "duration_s": 0.3})):
        response.commands.pop()


def commands_between(log: LogContents, t0: float, t1: float) -> list[dict[str, Any]]:
    return [e.data for e in log.events if e.topic == "/robot/command" and t0 <= e.t < t1]


def customisation(log: LogContents, index: int = 1) -> dict[str, Any]:
    return next(d for d in log.topic("/receiver") if d["kind"] == "customisation" and d["customisation"] == index)


# --- expectations per behaviour (table 5.2 and our variants) ------------------------------------------------

def expect_rna(log: LogContents, behaviour: str, times: list[float]) -> None:
    rs = responses(log)
    answered = {"RNA0": [0, 1, 2, 3], "RNA0-second-call": [1, 3], "RNA1": [2, 3], "RNA2": [2, 3], "RNA3": [4, 5]}
    assert [times.index(r.started["perceived_at"]) for r in rs] == answered[behaviour]
    assert all(r.t == pytest.approx(r.started["perceived_at"], abs=1e-6) for r in rs)  # at once
    for r in rs:
        level = r.started["level"]
        assert r.ops("point") == []
        if behaviour in ("RNA0", "RNA0-second-call", "RNA1"):
            caller = "therapist" if level == 1 else "familiar"
            assert r.ops("look_at") == [caller] and r.ops("say") == ["Yes?"]
            look, say = r.commands[0], r.commands[1]
            assert {look[1], say[1]} == {"look_at", "say"} and look[0] == say[0]  # coordinated
        elif behaviour == "RNA2":
            # the general direction of the familiar person: on their side, below their face, no words
            assert r.ops("say") == [] and r.ops("look_at") == [{"yaw": 33.0, "pitch": 9.0}]
        else:
            gazes = r.ops("look_at")
            assert len(gazes) == 4 and r.ops("say") == []
            assert all(isinstance(g, dict) and abs(g["yaw"]) <= 35 and -5 <= g["pitch"] <= 20 for g in gazes)
            assert len({(g["yaw"], g["pitch"]) for g in gazes}) > 1
    if behaviour == "RNA3":  # touched again: the same succession of gaze shifts
        assert [c[1:] for c in rs[0].commands] == [c[1:] for c in rs[1].commands]
    ignored = [i for i in range(len(times)) if i not in answered[behaviour]]
    for i in ignored:  # nothing at all is sent while an ignored action stands alone
        assert commands_between(log, times[i], times[i] + 1.0) == []


def expect_rja(log: LogContents, behaviour: str, times: list[float]) -> None:
    rs = responses(log)
    answered = {"RJA0": [0, 1, 2, 3, 4, 5], "RJA1": [2, 3, 4, 5], "RJA2": [4, 5], "RJA3": [4, 5]}
    assert [times.index(r.started["perceived_at"]) for r in rs] == answered[behaviour]
    for r in rs:
        assert r.ops("say") == [] and r.ops("point") == []
        looks = r.ops("look_at")
        if behaviour == "RJA0":
            assert looks == ["object", "therapist", "object"]
        elif behaviour == "RJA1":
            assert looks == ["object"]
        elif behaviour == "RJA2":  # located by the toy's sound, at the object's height
            assert looks == [{"yaw": SOUND_AZIMUTH, "pitch": 20.0}]
        else:  # a slight shift towards the sound, not onto it
            assert looks == [{"yaw": round(0.3 * SOUND_AZIMUTH, 1), "pitch": 6.0}]
    for i in (i for i in range(len(times)) if i not in answered[behaviour]):
        assert commands_between(log, times[i], times[i] + 1.0) == []


SPEECH = {"LANG0": "I like this snack of all the snacks in the world.",
          "LANG0-delighted": "I like this one! It is my favourite snack.", "LANG1": "This one.", "LANG2": "This.",
          "LANG3": "Snack... Snack... Snack... Like... Like...",
          "LANG3-flat": "Do you like... you like... snack... snack..."}


def expect_snack(log: LogContents, behaviour: str, times: list[float]) -> None:
    rs = responses(log)
    assert [r.started["perceived_at"] for r in rs] == times  # answers every time it is asked
    snack = customisation(log)["preferred_snack"]
    arm = "left" if snack == "snack_left" else "right"
    first = rs[0]
    assert [c[1:] for c in first.commands] == [c[1:] for c in rs[1].commands]  # same question, same answer
    lang = next(b for b in first.started["behaviours"] if b.startswith("LANG"))
    pnt = next(b for b in first.started["behaviours"] if b.startswith("PNT"))
    assert behaviour in (lang, pnt)
    assert first.ops("say") == [SPEECH[lang]]
    say_t = next(t for t, op, _ in first.commands if op == "say")
    looks, points = first.ops("look_at"), first.ops("point")
    if pnt in ("PNT0", "PNT0-sharing", "PNT1"):
        assert points == [snack]
        assert next(a for _, op, a in first.commands if op == "point")["arm"] == arm
        point_t = next(t for t, op, _ in first.commands if op == "point")
        assert point_t == pytest.approx(say_t)  # blended: speech and pointing at the same time
    else:
        assert points == []
    if pnt == "PNT0":
        assert looks == [snack]
    elif pnt == "PNT0-sharing":
        assert looks == [snack, "therapist", snack] and "on" in first.ops("leds")
    elif pnt == "PNT1":  # the gaze shifts slightly away from where it points
        (gaze,) = looks
        assert isinstance(gaze, dict) and (gaze["yaw"] > 0) != (snack == "snack_left") and abs(gaze["yaw"]) == 12
    elif pnt == "PNT2":
        assert looks == [snack]
    else:
        assert looks == [{"yaw": 0.0, "pitch": 12.0}]
    if "flat" in lang or "flat" in pnt:
        assert "off" in first.ops("leds")


EXPECT = {"NAME": expect_rna, "JATT": expect_rja, "SNACK": expect_snack}
LIBRARY = load_behaviours()
PARTNER = {"LANG0-delighted": 0, "LANG3-flat": 2, "PNT0-sharing": 1, "PNT3-flat": 1}  # a compatible other value


def profile_for(behaviour_id: str) -> str:
    b = LIBRARY.get(behaviour_id)
    values = {"RNA": 0, "RJA": 0, "LANG": 1, "PNT": 2, b.feature: b.value}
    if b.task == "SNACK":
        other = "PNT" if b.feature == "LANG" else "LANG"
        values[other] = PARTNER.get(behaviour_id, b.value)
    return ",".join(f"{f}={values[f]}" for f in FEATURES)


def test_the_tests_cover_all_16_behaviours_of_table_5_2() -> None:
    assert {(b.feature, b.value) for b in LIBRARY.behaviours} == set(itertools.product(FEATURES, range(4)))
    assert sum(b.thesis for b in LIBRARY.behaviours) == 16
    assert len(LIBRARY.behaviours) > 16  # variants, so the selection is real


@pytest.mark.parametrize("behaviour", LIBRARY.ids)
def test_behaviour_responds_as_table_5_2_says(tmp_path: Path, behaviour: str) -> None:
    b = LIBRARY.get(behaviour)
    times = write_script(tmp_path / "script.jsonl", SCALES[b.task])
    log = run(tmp_path, profile_for(behaviour), tmp_path / "script.jsonl", scenario_copy(tmp_path, pinned=[behaviour]))
    assert behaviour in customisation(log)["selection"][b.task]
    actions = [d for d in log.topic("/receiver") if d["kind"] == "action"]
    assert [a["level"] for a in actions] == LEVELS[b.task]
    EXPECT[b.task](log, behaviour, times)
    for a in actions:  # every ignored action says why
        assert a["responds"] or a["reason"]


def test_rna1_ignores_the_therapists_call_and_answers_the_familiar_person(tmp_path: Path) -> None:
    times = write_script(tmp_path / "s.jsonl", SCALES["NAME"][:3])
    log = run(tmp_path, "RNA=1,RJA=0,LANG=0,PNT=0", tmp_path / "s.jsonl")
    actions = [d for d in log.topic("/receiver") if d["kind"] == "action"]
    assert [(a["speaker"], a["responds"]) for a in actions] == [("therapist", False), ("therapist", False),
                                                                 ("familiar", True)]
    assert commands_between(log, times[0], times[2]) == []
    (r,) = responses(log)
    assert r.ops("look_at") == ["familiar"] and r.ops("say") == ["Yes?"]


def test_rja2_ignores_both_spoken_levels(tmp_path: Path) -> None:
    times = write_script(tmp_path / "s.jsonl", SCALES["JATT"][:5])
    log = run(tmp_path, "RNA=0,RJA=2,LANG=0,PNT=0", tmp_path / "s.jsonl")
    assert commands_between(log, times[0], times[4]) == []
    (r,) = responses(log)
    assert r.started["level"] == 3 and r.ops("look_at") == [{"yaw": SOUND_AZIMUTH, "pitch": 20.0}]


def test_a_located_sound_is_the_toy_only_if_it_is_not_a_voice(tmp_path: Path) -> None:
    # As the NAOqi backend reports a voice: the sound located first, the recognised word after it.
    write_script(tmp_path / "s.jsonl", [
        {"event": "sound", "azimuth_deg": THERAPIST + 5, "energy": 0.5},        # from the therapist's place
        {"event": "sound", "azimuth_deg": SOUND_AZIMUTH, "energy": 0.5},        # ... followed by a word:
        {"event": "word", "text": "Look at THAT!", "azimuth_deg": SOUND_AZIMUTH},
        {"event": "sound", "azimuth_deg": SOUND_AZIMUTH, "energy": 0.8},        # the toy, alone
    ], gap=1.0)
    log = run(tmp_path, "RNA=0,RJA=2,LANG=0,PNT=0", tmp_path / "s.jsonl")
    reasons = [d["reason"] for d in log.topic("/receiver") if d["kind"] == "unrecognised"]
    assert reasons == ["a voice from the therapist's place (-50°), not the object",
                       "the voice of the word that followed, not the object"]
    actions = [d for d in log.topic("/receiver") if d["kind"] == "action"]
    assert [(a["action"], a["responds"]) for a in actions] == [("look_at_that", False), ("object_sound", True)]
    (r,) = responses(log)
    assert r.started["perceived_at"] == pytest.approx(4.0)
    assert r.t == pytest.approx(4.0 + 2.0)   # answered once voice_window_s has passed without a word
    assert r.ops("look_at") == [{"yaw": SOUND_AZIMUTH, "pitch": 20.0}]


def test_without_a_voice_window_the_toy_is_answered_at_once(tmp_path: Path) -> None:
    scenario = scenario_copy(tmp_path, replace={"voice_window_s = 2.0": "voice_window_s = 0"})
    write_script(tmp_path / "s.jsonl", [SCALES["JATT"][4]])
    (r,) = responses(run(tmp_path, "RNA=0,RJA=2,LANG=0,PNT=0", tmp_path / "s.jsonl", scenario))
    assert r.t == pytest.approx(r.started["perceived_at"]) == pytest.approx(1.0)


def test_familiar_person_on_the_right_swaps_the_sides(tmp_path: Path) -> None:
    scenario = scenario_copy(tmp_path, replace={'familiar_side = "left"': 'familiar_side = "right"',
                                                "familiar = { yaw = 55,": "familiar = { yaw = -55,",
                                                "therapist = { yaw = -55,": "therapist = { yaw = 55,"})
    write_script(tmp_path / "s.jsonl", [{"event": "word", "text": "nao", "azimuth_deg": 40},
                                        {"event": "word", "text": "Nao!", "azimuth_deg": -40}])
    log = run(tmp_path, "RNA=1,RJA=0,LANG=0,PNT=0", tmp_path / "s.jsonl", scenario)
    actions = [d for d in log.topic("/receiver") if d["kind"] == "action"]
    assert [(a["speaker"], a["responds"]) for a in actions] == [("therapist", False), ("familiar", True)]


def test_unrecognised_speech_weak_sounds_and_low_confidence_are_not_actions(tmp_path: Path) -> None:
    scenario = scenario_copy(tmp_path, replace={"object_min_energy = 0.0": "object_min_energy = 0.5"})
    write_script(tmp_path / "s.jsonl", [{"event": "word", "text": "hello robot"},
                                        {"event": "word", "text": "NAO!", "confidence": 0.2},
                                        {"event": "sound", "azimuth_deg": 5, "energy": 0.1}])
    log = run(tmp_path, "RNA=0,RJA=0,LANG=0,PNT=0", tmp_path / "s.jsonl", scenario)
    reasons = [d["reason"] for d in log.topic("/receiver") if d["kind"] == "unrecognised"]
    assert len(reasons) == 3 and "not a phrase" in reasons[0] and "confidence" in reasons[1] and "weak" in reasons[2]
    assert responses(log) == []


def test_a_pause_in_the_count_starts_a_new_task_instance(tmp_path: Path) -> None:
    # RNA0-second-call answers the second call; 25 s between the calls (> episode_reset_s) starts over.
    write_script(tmp_path / "s.jsonl", [SCALES["NAME"][0]] * 3, gap=25.0)
    log = run(tmp_path, "RNA=0,RJA=0,LANG=0,PNT=0", tmp_path / "s.jsonl", scenario_copy(tmp_path, pinned=["RNA0-second-call"]))
    assert [d["attempt"] for d in log.topic("/receiver") if d["kind"] == "action"] == [1, 1, 1]
    assert responses(log) == []


def test_breathing_idle_between_responses(tmp_path: Path) -> None:
    write_script(tmp_path / "s.jsonl", SCALES["SNACK"][:1])
    log = run(tmp_path, "RNA=0,RJA=0,LANG=2,PNT=2", tmp_path / "s.jsonl")
    breathing = [(e.t, e.data["args"]["enabled"]) for e in log.events
                 if e.topic == "/robot/command" and e.data["op"] == "breathing"]
    assert breathing[0][1] is True and breathing[0][0] < 1.0          # idle from the start
    (r,) = responses(log)
    off = [t for t, on in breathing if not on]
    assert off == [pytest.approx(r.t)]                               # still during the response
    assert any(on and t > r.commands[-1][0] for t, on in breathing)   # breathing again afterwards


# --- GBS against exhaustive search ---------------------------------------------------------------------------

def exhaustive_maximum_cliques(nodes: list[Any], edges: set[frozenset[Any]]) -> set[tuple[Any, ...]]:
    best: set[tuple[Any, ...]] = set()
    size = 0
    for r in range(len(nodes), 0, -1):
        for subset in itertools.combinations(sorted(nodes, key=str), r):
            if all(frozenset(p) in edges for p in itertools.combinations(subset, 2)):
                best.add(tuple(subset))
        if best:
            size = r
            break
    assert all(len(c) == size for c in best)
    return best


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 10).flatmap(lambda n: st.tuples(st.just(n), st.sets(
    st.tuples(st.integers(0, max(n - 1, 0)), st.integers(0, max(n - 1, 0))), max_size=45))))
def test_maximum_cliques_match_exhaustive_search_on_random_graphs(graph: tuple[int, set[tuple[int, int]]]) -> None:
    import networkx as nx

    n, pairs = graph
    edges = {frozenset(p) for p in pairs if p[0] != p[1] and n}
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_edges_from(tuple(e) for e in edges)
    assert set(maximum_cliques(g)) == (exhaustive_maximum_cliques(list(range(n)), edges) if n else set())


@dataclass(frozen=True)
class Cand:
    id: str
    feature: str
    channels: str


CHANNEL = st.text(alphabet="xapn", min_size=4, max_size=4)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(CHANNEL, min_size=1, max_size=3), min_size=1, max_size=4), st.integers(0, 2**31))
def test_gbs_matches_exhaustive_search_over_one_behaviour_per_feature(features: list[list[str]], seed: int) -> None:
    candidates = [Cand(f"F{i}-{j}", f"F{i}", ch) for i, chs in enumerate(features) for j, ch in enumerate(chs)]
    chosen = gbs(candidates, np.random.default_rng(seed))
    # exhaustive: every choice of at most one behaviour per feature that is pairwise compatible
    per_feature = [[None, *[c for c in candidates if c.feature == f"F{i}"]] for i in range(len(features))]
    best = 0
    for combo in itertools.product(*per_feature):
        picked = [c for c in combo if c is not None]
        if all(channels_compatible(a.channels, b.channels) for a, b in itertools.combinations(picked, 2)):
            best = max(best, len(picked))
    assert len(chosen) == best
    assert len({c.feature for c in chosen}) == len(chosen)
    assert all(channels_compatible(a.channels, b.channels) for a, b in itertools.combinations(chosen, 2))
    assert covers(chosen, candidates) == (best == len(features))


def test_channel_compatibility_rules_of_section_4_3_4() -> None:
    forbidden = {("n", "p"), ("p", "n"), ("n", "a"), ("a", "n"), ("p", "a"), ("a", "p")}
    for u, v in itertools.product("xapn", repeat=2):
        assert channels_compatible(u + "xxx", v + "xxx") == ((u, v) not in forbidden)
    # thesis example: crying <xxnn> vs a GAZE behaviour with positive speech clashes on speech
    assert not channels_compatible("xxnn", "xxpx") and channels_compatible("xxnn", "xpxx")


def test_gbs_tie_break_follows_the_seed() -> None:
    candidates = [Cand("a1", "A", "xxpx"), Cand("a2", "A", "xxpx"), Cand("b1", "B", "pxxx")]
    picks = {tuple(c.id for c in gbs(candidates, np.random.default_rng(s))) for s in range(40)}
    assert picks == {("a1", "b1"), ("a2", "b1")}
    assert gbs(candidates, np.random.default_rng(3)) == gbs(candidates, np.random.default_rng(3))
    assert [c.id for c in gbs(candidates)] == ["a1", "b1"]


# --- profiles ------------------------------------------------------------------------------------------------

FULL_SCRIPT = SCALES["NAME"][:5] + SCALES["JATT"][:5] + SCALES["SNACK"][:1]


def test_all_256_profiles_load_and_respond(tmp_path: Path) -> None:
    # One session, 256 robots one after the other (the script replayed for each), one log.
    write_script(tmp_path / "all.jsonl", FULL_SCRIPT)
    profiles = [dict(zip(FEATURES, values)) for values in itertools.product(range(4), repeat=4)]
    spec = ";".join(",".join(f"{f}={v}" for f, v in p.items()) for p in profiles)
    scenario = scenario_copy(tmp_path, replace={"codings = true": "codings = false"})
    log = run(tmp_path, spec, tmp_path / "all.jsonl", scenario)
    shown: dict[int, dict[str, int]] = {}
    for r in responses(log):
        shown.setdefault(r.started["customisation"], {}).update(r.started["values"])
    robots = [d for d in log.topic("/receiver") if d["kind"] == "customisation"]
    assert [r["profile"] for r in robots] == profiles
    for index, profile in enumerate(profiles, 1):
        assert shown[index] == profile, profile   # every task answered, with this profile's values
    for robot in robots:
        assert [b[:3] for b in robot["selection"]["SNACK"]] == ["LAN", "PNT"]


def test_customisations_show_every_behaviour_once_and_are_reproducible(tmp_path: Path) -> None:
    for seed in range(20):
        robots = customisations(np.random.default_rng(seed))
        assert len(robots) == 4
        for f in FEATURES:
            assert sorted(r[f] for r in robots) == [0, 1, 2, 3]
        same = customisations(np.random.default_rng(seed), same_lang_and_pnt=True)
        assert all(r["LANG"] == r["PNT"] for r in same)
    assert customisations(np.random.default_rng(4)) == customisations(np.random.default_rng(4))


def test_gbs_selection_is_real_and_never_pairs_incompatible_variants(tmp_path: Path) -> None:
    program = load_scenario(scenario_copy(tmp_path, replace={"\nvariants = false\n": "\nvariants = true\n"}))
    seen: set[tuple[str, ...]] = set()
    for seed in range(200):
        chosen = program.select({"RNA": 0, "RJA": 0, "LANG": 0, "PNT": 3}, np.random.default_rng(seed))  # type: ignore[attr-defined]
        seen.add(tuple(b.id for b in chosen["SNACK"]))
    # delighted speech (emotion p) never goes with the flat, dim-eyed gaze (emotion n)
    assert seen == {("LANG0", "PNT3"), ("LANG0", "PNT3-flat"), ("LANG0-delighted", "PNT3")}


def test_profile_specs() -> None:
    assert parse_profile_spec("rna=1, RJA=2,LANG=0,PNT=3").profiles == ((("LANG", 0), ("PNT", 3), ("RJA", 2), ("RNA", 1)),)
    assert len(parse_profile_spec("RNA=0,RJA=0,LANG=0,PNT=0;RNA=3,RJA=3,LANG=3,PNT=3").profiles) == 2
    for bad, words in (("RNA=1,RJA=2", "missing LANG, PNT"), ("RNA=4,RJA=0,LANG=0,PNT=0", "0, 1, 2 or 3"),
                       ("EYE=1", "FEATURE=VALUE"), ("RNA=1,RNA=2,RJA=0,LANG=0,PNT=0", "twice"), ("", "expected")):
        with pytest.raises(UserError, match=words):
            parse_profile_spec(bad)


def test_a_sequence_of_profiles_runs_as_several_robots_with_the_script_each_time(tmp_path: Path) -> None:
    times = write_script(tmp_path / "s.jsonl", SCALES["SNACK"][:1])
    log = run(tmp_path, "RNA=0,RJA=0,LANG=0,PNT=0;RNA=1,RJA=1,LANG=3,PNT=3", tmp_path / "s.jsonl")
    rs = responses(log)
    assert [r.started["customisation"] for r in rs] == [1, 2]
    assert [r.started["values"] for r in rs] == [{"LANG": 0, "PNT": 0}, {"LANG": 3, "PNT": 3}]
    start2 = next(e.t for e in log.events if e.topic == "/receiver" and e.data.get("customisation") == 2)
    assert rs[1].t == pytest.approx(start2 + times[0], abs=0.01)   # script times count from each robot's start


# --- training ----------------------------------------------------------------------------------------------------

def test_trainee_codings_accuracy_and_confusion_matrices(tmp_path: Path) -> None:
    write_script(tmp_path / "s.jsonl", FULL_SCRIPT)
    log = run(tmp_path, "customisations", tmp_path / "s.jsonl", seed=11)
    robots = [d for d in log.topic("/receiver") if d["kind"] == "customisation"]
    assert len(robots) == 4
    codings = [d for d in log.topic("/training") if d["kind"] == "coding"]
    assert len(codings) == 16
    for c in codings:
        assert c["expected"] == robots[c["customisation"] - 1]["profile"][c["feature"]]
        assert c["correct"] == (c["coded"] == c["expected"])
    coded = {(c["customisation"], c["feature"]): c["coded"] for c in codings}
    presses = [w["value"] for w in log.topic("/wizard") if w["action"] == "code" and w["accepted"]]
    assert presses == [coded[(i, f)] for i in range(1, 5) for f in FEATURES]
    summary = next(d for d in log.topic("/training") if d["kind"] == "summary")
    for f in FEATURES:
        matrix = np.array(summary["confusion"][f])
        assert matrix.sum() == 4 and list(matrix.sum(axis=1)) == [1, 1, 1, 1]  # each value shown once
        assert np.trace(matrix) == sum(c["correct"] for c in codings if c["feature"] == f)
    assert summary["accuracy"] == pytest.approx(sum(c["correct"] for c in codings) / 16)
    report = training_report(log.events, as_json=True)
    assert isinstance(report, dict) and report["confusion"] == summary["confusion"]
    text = training_report(log.events)
    assert isinstance(text, str) and f"accuracy {100 * summary['accuracy']:.0f}%" in text and "confusion" in text
    feedback = [p["text"] for p in log.topic("/wizard/prompt") if p["kind"] == "feedback"]
    assert len(feedback) == 5 and feedback[0].startswith("robot 1:")
    for c in codings:   # each feature named with both values, never a bare "(was N)" that reads as a change
        said = (f"{c['feature']} {c['coded']} ✓" if c["correct"] else
                f"{c['feature']}: you coded {c['coded']}, the robot played {c['expected']}")
        assert said in feedback[c["customisation"] - 1]
        if not c["correct"]:
            assert f"{c['feature']}: coded {c['coded']}, the robot played {c['expected']}" in text
    assert all("(was" not in line for line in [*feedback, text])


def test_training_report_of_a_log_without_codings_is_empty() -> None:
    assert training_report([Event("/robot/command", 0.0, {"op": "say"})]) == ""
    assert training_report([], as_json=True) == {}


def test_log_events_follow_the_schemas(tmp_path: Path) -> None:
    write_script(tmp_path / "s.jsonl", FULL_SCRIPT)
    log = run(tmp_path, "random", tmp_path / "s.jsonl")
    assert not log.damaged and log.session["behaviours_sha256"]
    for event in log.events:
        jsonschema.validate(event.data, SCHEMAS[event.topic])


def test_operator_abort_stops_the_robot(tmp_path: Path) -> None:
    write_script(tmp_path / "s.jsonl", FULL_SCRIPT)

    def on_start(parts: Any, runner: Any) -> None:
        loop = __import__("asyncio").get_running_loop()
        loop.call_later(44.5, runner.wizard_input, "abort")   # during the JATT object response
        loop.call_later(44.6, runner.wizard_input, "confirm_abort")

    options = SessionOptions(program=load_scenario(SCENARIO), wizard="simulated", clock="virtual",
                             log_dir=tmp_path, console=False, profile="RNA=0,RJA=0,LANG=0,PNT=0",
                             perception_script=tmp_path / "s.jsonl", seed=1, on_start=on_start)
    result = execute(options)
    assert result.outcome == "aborted"
    log = read_log(result.log_path)  # type: ignore[arg-type]
    assert any(d["kind"] == "response_interrupted" for d in log.topic("/receiver"))
    last = [e for e in log.events if e.topic == "/robot/command"][-1]
    assert last.data["op"] == "stop"
    assert not any(d["kind"] == "action" and d["task"] == "SNACK" for d in log.topic("/receiver"))


# --- the command line -----------------------------------------------------------------------------------------------

def test_cli_runs_a_scripted_session_and_reports(tmp_path: Path) -> None:
    write_script(tmp_path / "s.jsonl", FULL_SCRIPT)
    done = nao_session("run", str(SCENARIO), "--wizard", "simulated", "--clock", "virtual", "--seed", "5",
                       "--profile", "RNA=1,RJA=2,LANG=0,PNT=3", "--perception-script", str(tmp_path / "s.jsonl"),
                       "--log-dir", str(tmp_path / "logs"))
    assert done.returncode == 0, done.stderr
    assert "NAME level 2 name familiar #1: responds: RNA1" in done.stdout
    assert "training: 1 robot(s), 4 codings" in done.stdout
    (path,) = (tmp_path / "logs").glob("*.mcap")
    robots = [d for d in read_log(path).topic("/receiver") if d["kind"] == "customisation"]
    assert robots[0]["profile"] == {"RNA": 1, "RJA": 2, "LANG": 0, "PNT": 3}
    inspected = nao_session_here("inspect", str(path))
    assert inspected.returncode == 0, inspected.stderr
    assert "a receiver-training session" in inspected.stdout and f"`nao-session report {path}`" in inspected.stdout
    assert "phase      task" not in inspected.stdout  # no empty storytelling table
    as_csv = nao_session_here("inspect", str(path), "--csv", str(tmp_path / "t.csv"))
    assert as_csv.returncode == 0, as_csv.stderr
    assert as_csv.stdout.startswith(f"wrote 0 trials to {tmp_path / 't.csv'} (only the header: a receiver-training session")
    assert len((tmp_path / "t.csv").read_text().splitlines()) == 1
    assert json.loads(nao_session_here("inspect", str(path), "--json").stdout)["kind"] == "receiver"


def test_report_prints_the_trainees_confusion_matrices_line_by_line(tmp_path: Path) -> None:
    """Issue 20, bug 3: the report's training part was one line full of literal \\n."""
    log = run(tmp_path, "customisations", None, seed=11)
    done = nao_session_here("report", str(log.path))
    assert done.returncode == 0, done.stderr
    assert "\\n" not in done.stdout
    expected = training_report(log.events)
    assert isinstance(expected, str) and expected.count("\n") >= 8  # a multi-line report: the matrices
    lines = done.stdout.splitlines()
    start = lines.index(f"{log.path}:") + 1
    assert lines[start:start + len(expected.splitlines())] == expected.splitlines()


def test_cli_bad_perception_script_exits_2_naming_file_and_line(tmp_path: Path) -> None:
    script = tmp_path / "bad.jsonl"
    script.write_text('{"t": 0.5, "event": "touch"}\n{"t": 1, "event": "wave"}\n', encoding="utf-8")
    done = nao_session("run", str(SCENARIO), "--wizard", "simulated", "--clock", "virtual",
                       "--perception-script", str(script), "--log-dir", str(tmp_path))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert f"nao-session: error: {script}: line 2: perception event kind must be one of" in done.stderr


@pytest.mark.parametrize(("line", "problem"), [
    ('{"t": 1, "event": "word", "text": "NAO!", "azimuth_deg": 400}', "line 2: 'azimuth_deg' must be between"),
    ('{"event": "touch"}', "line 2: 't' (seconds from the start) must be a number"),
    ('{"t": 1, "event": "touch", "sensor": "foot"}', "line 2: 'sensor' must be"),
    ('{"t": 1, "event": ', "line 2: not JSON"),
])
def test_bad_perception_script_names_file_and_line(tmp_path: Path, line: str, problem: str) -> None:
    script = tmp_path / "bad.jsonl"
    script.write_text('# a comment\n' + line + "\n", encoding="utf-8")
    with pytest.raises(UserError) as info:
        load_perception_script(script)
    assert info.value.format().startswith(f"{script}: {problem}")


def test_cli_bad_profile_exits_2(tmp_path: Path) -> None:
    done = nao_session("run", str(SCENARIO), "--wizard", "simulated", "--clock", "virtual", "--profile", "RNA=1",
                       "--log-dir", str(tmp_path))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "nao-session: error: --profile: missing RJA, LANG, PNT" in done.stderr
    for scenario in (SCENARIO, SCENARIOS / "smoke.toml"):  # an empty --profile is refused, never the default
        empty = nao_session("run", str(scenario), "--wizard", "simulated", "--clock", "virtual", "--profile", " ",
                            "--log-dir", str(tmp_path))
        assert empty.returncode == 2 and "Traceback" not in empty.stderr
        assert empty.stderr.startswith("nao-session: error: --profile: is empty: give RNA=v,RJA=v,LANG=v,PNT=v")
    assert not list(tmp_path.glob("*.mcap"))


@pytest.mark.parametrize(("args", "problem"), [
    ({"profile": "sampled:/nonexistent/model.json"}, "--profile: model file not found"),
    ({"profile": "sampled:"}, "--profile: sampled: needs a model file"),
    ({"perception_script": Path("/nonexistent.jsonl")}, "/nonexistent.jsonl: perception script not found"),
    ({"perception_script": "TOML"}, "bad.jsonl: line 2: not JSON"),
    ({"perception_script": "GOOD", "robot": "naoqi://127.0.0.1"}, "--perception-script: a perception script feeds the fake robot"),
])
def test_bad_receiver_options(tmp_path: Path, args: dict[str, Any], problem: str) -> None:
    if args.get("perception_script") == "GOOD":
        write_script(tmp_path / "good.jsonl", FULL_SCRIPT[:1])
        args = {**args, "perception_script": tmp_path / "good.jsonl"}
    if args.get("perception_script") == "TOML":
        (tmp_path / "bad.jsonl").write_text('# not a script\nkind = "receiver"\n', encoding="utf-8")
        args = {**args, "perception_script": tmp_path / "bad.jsonl"}
    robot = parse_robot(args.pop("robot", "fake"))
    with pytest.raises(UserError) as info:
        load_scenario(SCENARIO).check(KindOptions(**args), robot)
    assert problem in info.value.format()


def test_cli_perception_script_needs_the_fake_robot_and_a_receiver_scenario(tmp_path: Path) -> None:
    write_script(tmp_path / "s.jsonl", FULL_SCRIPT[:1])
    done = nao_session("run", str(SCENARIO), "--wizard", "simulated", "--robot", "naoqi://127.0.0.1:1",
                       "--perception-script", str(tmp_path / "s.jsonl"), "--log-dir", str(tmp_path))
    assert done.returncode == 2 and "fake robot" in done.stderr
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual",
                       "--profile", "random", "--log-dir", str(tmp_path))
    assert done.returncode == 2 and "only receiver scenarios" in done.stderr


def test_cli_validate_receiver_scenario() -> None:
    done = nao_session_here("validate", str(SCENARIO))
    assert done.returncode == 0 and "ok" in done.stdout and "beyond table 5.2" in done.stdout


@pytest.mark.parametrize(("replace", "where"), [
    ({'familiar_side = "left"': 'familiar_side = "right"'}, "people.familiar_side"),
    ({"pinned = []": 'pinned = ["RNA9"]'}, "behaviours.pinned[0]"),
    ({'default = "customisations"': 'default = "RNA=5"'}, "profile.default"),
    ({"settle_s = 1.0": "settle_s = -1"}, "perception.settle_s"),
    ({'look = ["Look!"]': 'look = ["NAO!"]'}, "phrases"),
])
def test_bad_scenarios_name_the_key(tmp_path: Path, replace: dict[str, str], where: str) -> None:
    path = scenario_copy(tmp_path, replace=replace)
    with pytest.raises(UserError) as info:
        load_scenario(path)
    assert info.value.file == str(path) and info.value.where == where


def test_a_mistyped_kind_lists_both_kinds(tmp_path: Path) -> None:
    path = scenario_copy(tmp_path, replace={'kind = "receiver"': 'kind = "receivr"'})
    with pytest.raises(UserError) as info:
        load_scenario(path)
    assert info.value.where == "kind"
    assert info.value.problem == "unknown scenario kind 'receivr': expected 'storytelling' or 'receiver'"


@pytest.mark.parametrize(("change", "where"), [
    (('channels = "xppx"', 'channels = "xpqx"'), "behaviour[0].channels"),
    (('triggers = ["name_therapist", "name_familiar"]', 'triggers = ["look"]'), "behaviour[0].triggers[0]"),
    (('beats = [[{look_at = "$caller"}, {say = "Yes?"}], [{hold = 1.5}]]\n\n[[behaviour]]\nid = "RNA0-second-call"',
      'beats = [[{look_at = "kitchen"}]]\n\n[[behaviour]]\nid = "RNA0-second-call"'), "behaviour[0].beats[0][0].look_at"),
    (('id = "RNA1"', 'id = "RNA0"'), "behaviour[2].id"),
    (('beats = [[{look_at = "$sound"}], [{hold = 2.0}]]', 'beats = [[{look_at = "$snack"}]]'),
     "behaviour[7].beats[0][0].look_at"),
])
def test_bad_behaviour_files_name_the_entry(tmp_path: Path, change: tuple[str, str], where: str) -> None:
    text = LIBRARY.path.read_text(encoding="utf-8")
    assert change[0] in text
    bad = tmp_path / "behaviours.toml"
    bad.write_text(text.replace(change[0], change[1], 1), encoding="utf-8")
    with pytest.raises(UserError) as info:
        load_behaviours(bad)
    assert info.value.file == str(bad) and info.value.where == where


def test_incompatible_behaviour_files_are_refused_at_load(tmp_path: Path) -> None:
    # Make every PNT=3 variant clash with every LANG=0 one: no SNACK blend exists for LANG=0, PNT=3.
    text = LIBRARY.path.read_text(encoding="utf-8").replace('channels = "anxx"', 'channels = "anxn"')
    text = text.replace('channels = "xxpx"\nbeats = [[{say = "I like this snack', 'channels = "xxpp"\nbeats = [[{say = "I like this snack')
    (tmp_path / "b.toml").write_text(text, encoding="utf-8")
    path = scenario_copy(tmp_path, replace={"pinned = []": 'file = "../b.toml"\npinned = []'})
    with pytest.raises(UserError, match="no compatible blend of behaviours for task SNACK with LANG=0, PNT=3"):
        load_receiver(path)


# --- over ZeroMQ, with the fake robot in its own process, in real time ---------------------------------------------

def test_scripted_session_over_zeromq_with_a_real_fake_robot_process(tmp_path: Path, fake_robot: Any) -> None:
    scenario = scenario_copy(tmp_path, replace={"coding_delay_s = 2.0": "coding_delay_s = 0.05",
                                                "settle_s = 1.0": "settle_s = 0.5"})
    write_script(tmp_path / "s.jsonl", [SCALES["NAME"][0], SCALES["NAME"][2], SCALES["JATT"][4]], start=0.5, gap=1.5)
    done = nao_session("run", str(scenario), "--wizard", "simulated", "--robot", f"fake+{fake_robot.address}",
                       "--profile", "RNA=1,RJA=2,LANG=0,PNT=3", "--perception-script", str(tmp_path / "s.jsonl"),
                       "--log-dir", str(tmp_path / "logs"), timeout=60)
    assert done.returncode == 0, done.stderr
    (path,) = (tmp_path / "logs").glob("*.mcap")
    log = read_log(path)
    assert log.session["robot_backend"] == "fake+tcp"
    actions = [d for d in log.topic("/receiver") if d["kind"] == "action"]
    assert [(a["action"], a["responds"]) for a in actions] == [("name_therapist", False), ("name_familiar", True),
                                                                ("object_sound", True)]
    rs = responses(log)
    assert rs[0].ops("look_at") == ["familiar"] and rs[0].ops("say") == ["Yes?"]
    assert rs[1].ops("look_at") == [{"yaw": SOUND_AZIMUTH, "pitch": 20.0}]
    state = fake_robot.state()["state"]
    assert state["speaking"] is None and state["moving"] == [] and state["posture"] == "Stand"


# --- sampled profiles (issue 9's DB-MMS) and the operator's view ------------------------------------------------

@pytest.fixture(scope="module")
def clinic_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("model") / "clinic.model.json"
    done = nao_session("profiles", "fit", str(SCENARIOS.parent / "examples" / "synthetic_clinic.csv"), "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out


@pytest.mark.parametrize("blind", [True, False])
def test_sampled_profile_is_logged_and_shown_unless_blind(tmp_path: Path, clinic_model: Path, blind: bool) -> None:
    scenario = scenario_copy(tmp_path, replace={} if blind else {"blind = true": "blind = false"})
    write_script(tmp_path / "s.jsonl", FULL_SCRIPT)
    log = run(tmp_path, f"sampled:{clinic_model},total=12-16", tmp_path / "s.jsonl", scenario, seed=8)
    robot = customisation(log)
    assert robot["source"] == "sampled" and robot["blind"] is blind
    assert 12 <= robot["details"]["total"] <= 16 and set(robot["profile"]) == set(FEATURES)
    shown = next(s["reason"] for s in log.topic("/session") if s["kind"] == "customisation")
    profile_text = " ".join(f"{f}={robot['profile'][f]}" for f in FEATURES)
    assert (profile_text in shown) is (not blind)
    assert ("hidden" in shown) is blind
    values: dict[str, int] = {}
    for r in responses(log):
        values.update(r.started["values"])
    assert values == robot["profile"]


@pytest.mark.skipif(__import__("shutil").which("tmux") is None, reason="needs tmux")
def test_operator_ends_a_robot_and_the_trainee_codes_with_keys_in_a_terminal(tmp_path: Path) -> None:
    from conftest import wait_until
    from test_wizard_console import Tmux, cli_in_terminal

    exit_file = tmp_path / "exit"
    command = (f"{cli_in_terminal()} run {SCENARIO} --wizard keyboard "
               f"--profile RNA=1,RJA=2,LANG=0,PNT=3 --seed 1 --log-dir {tmp_path}; echo $? > {exit_file}; sleep 30")
    tmux = Tmux(command)
    try:
        screen = tmux.wait_for("robot 1 of 1")
        assert "e=end" in screen and "0=code 0" in screen and "RNA=1" not in screen  # blind
        tmux.press("e")
        tmux.wait_for("code RNA")
        for key in ("0", "BSpace", "1", "2", "0", "3"):
            tmux.press(key)
            if key == "BSpace":
                tmux.wait_for("code RNA (")
        assert wait_until(exit_file.exists, 30), tmux.screen()
        assert exit_file.read_text().strip() == "0"
    finally:
        tmux.kill()
    (log_path,) = tmp_path.glob("*.mcap")
    log = read_log(log_path)
    keys = [(w["action"], w.get("key")) for w in log.topic("/wizard")]
    assert keys == [("end", "e"), ("code", "0"), ("undo", "BACKSPACE"), ("code", "1"), ("code", "2"), ("code", "0"),
                    ("code", "3")]
    accuracy = next(d for d in log.topic("/training") if d["kind"] == "accuracy")
    assert accuracy["correct"] == 4 and accuracy["features"]["RNA"]["coded"] == 1
    assert log.topic("/session")[-1] == {"kind": "end", "outcome": "finished"}


# --- through the NAOqi backend (libqi) against the NAOqi emulator process ------------------------------------------

@pytest.mark.naoqi
def test_receiver_on_the_naoqi_backend_with_the_emulator(tmp_path: Path) -> None:
    """Perception raised in NAOqi's own ALMemory formats; a voice's SoundLocated must not count as the toy."""
    import asyncio

    pytest.importorskip("qi")
    from test_naoqi import Emulator

    emulator = Emulator(tmp_path / "calls.jsonl").start()
    scenario = scenario_copy(tmp_path, replace={"codings = true": "codings = false"})
    outcome: dict[str, Any] = {}

    async def drive(runner: Any) -> None:
        try:
            while runner.current is None:   # the robot stands up first (about 2 s on NAOqi)
                await asyncio.sleep(0.1)
            await asyncio.sleep(0.5)
            # the familiar person calls: NAO localises the voice, then recognises the word
            assert await asyncio.to_thread(emulator.control, "sound", FAMILIAR, 0.5)
            assert await asyncio.to_thread(emulator.control, "word", "nao", 0.9)
            await asyncio.sleep(3.0)
            assert await asyncio.to_thread(emulator.control, "sound", SOUND_AZIMUTH, 0.8)   # the toy
            await asyncio.sleep(5.0)
        except BaseException as exc:  # noqa: BLE001 - reported by the test below
            outcome["error"] = exc
        runner.wizard_input("end", source="test")

    def on_start(parts: Any, runner: Any) -> None:
        outcome["task"] = asyncio.get_running_loop().create_task(drive(runner))

    try:
        options = SessionOptions(program=load_scenario(scenario), robot=parse_robot(emulator.url), wizard="simulated",
                                 clock="real", log_dir=tmp_path / "logs", console=False, seed=2,
                                 profile="RNA=1,RJA=2,LANG=0,PNT=0", on_start=on_start)
        result = execute(options)
    finally:
        emulator.stop()
    assert "error" not in outcome, outcome.get("error")
    assert result.outcome == "finished"
    log = read_log(result.log_path)  # type: ignore[arg-type]
    assert log.session["robot_backend"].startswith("naoqi")
    actions = [(d["action"], d["speaker"], d["responds"]) for d in log.topic("/receiver") if d["kind"] == "action"]
    assert actions == [("name_familiar", "familiar", True), ("object_sound", None, True)]
    unrecognised = [d["reason"] for d in log.topic("/receiver") if d["kind"] == "unrecognised"]
    assert unrecognised == ["a voice from the familiar person's place (55°), not the object"]
    rs = responses(log)
    assert rs[0].ops("look_at") == ["familiar"] and rs[0].ops("say") == ["Yes?"]
    assert rs[1].ops("look_at") == [{"yaw": SOUND_AZIMUTH, "pitch": 20.0}]
    spoken = [c for c in emulator.calls() if c["method"] == "say"]
    assert any("Yes?" in str(c["args"]) for c in spoken)


def test_browser_screens_on_a_receiver_scenario_is_a_clear_error(tmp_path: Path) -> None:
    """The reversed tasks have no screens: `--screens browser` is refused before anything starts
    (it used to end in AttributeError: 'ReceiverProgram' object has no attribute 'story')."""
    done = nao_session("run", str(SCENARIO), "--wizard", "simulated", "--screens", "browser", "--log-dir",
                       str(tmp_path))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip() == ("nao-session: error: --screens: receiver scenarios use no screens (the robot "
                                   "alone plays the child): leave --screens out")
    assert not list(tmp_path.glob("*.mcap"))
    fake = nao_session("run", str(SCENARIO), "--wizard", "simulated", "--clock", "virtual", "--screens", "fake",
                       "--profile", "RNA=1,RJA=1,LANG=1,PNT=1", "--log-dir", str(tmp_path), "--quiet")
    assert fake.returncode == 0, fake.stderr


def test_the_console_names_every_perceived_event_even_the_unrecognised(tmp_path: Path) -> None:
    """Issue 20: a toy sound that turned out to be a voice printed no console line."""
    script = tmp_path / "s.jsonl"
    write_script(script, [
        {"t": 1.0, "event": "sound", "azimuth_deg": 0, "energy": 2.0},
        {"t": 1.5, "event": "word", "text": "Look!", "azimuth_deg": -55},   # the sound was this voice
        {"t": 9.0, "event": "word", "text": "bla", "azimuth_deg": -55},
    ])
    done = nao_session("run", str(SCENARIO), "--wizard", "simulated", "--clock", "virtual", "--profile",
                       "RNA=1,RJA=1,LANG=1,PNT=1", "--perception-script", str(script), "--log-dir", str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert "sound at 0° (energy 2): not an action (the voice of the word that followed, not the object)" in done.stdout
    assert "JATT level 1 look #1: ignored" in done.stdout
    assert "word \"bla\" from -55°: not an action (not a phrase of table 5.1: 'bla')" in done.stdout
