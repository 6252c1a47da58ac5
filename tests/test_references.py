"""The study's rules checked against references written from the thesis, not from our functions.

Every expected value here was worked out by hand from the thesis text (/work/shared/seed/thesis.txt):
eq. 2.1 and its tie rule (§2.1.4, with the thesis's own two examples), the Assess / Therapy /
Explore plans (§2.1.5), the counterbalancing (§2.3.3) and table 2.1's elements per level
(§2.1.2). Nothing is computed by `estimate_feature`, `therapy_plan` or the action scales to
decide what is right: the sessions' logs are compared with these tables.
"""
from __future__ import annotations

import itertools
from collections import Counter
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import SCENARIOS, shared_scope
from runtime.log.reader import LogContents, read_log
from runtime.provider.assessment import estimate_feature
from runtime.provider.counterbalance import assessment_screens, main_screens
from runtime.provider.modes import assess_plan, explore_plan, plan_for, therapy_plan
from runtime.robots.naoqi import COLOURS as NAO_LED_COLOURS  # the robot's vocabulary, not a study rule
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions
from runtime.session.run import execute

# --- eq. 2.1 -----------------------------------------------------------------------------------
# (samples, f) worked out by hand: mean; if it lies exactly halfway between two levels, drop the
# first sample and take the mean of the rest; round to the nearest level.
EQ_2_1_BY_HAND = [
    ([3, 3, 4, 2], 3),  # thesis example 1: 12/4 = 3
    ([3, 3, 2, 2], 2),  # thesis example 2: 10/4 = 2.5 -> (3+2+2)/3 = 2.33 -> 2
    ([1], 1),
    ([5], 5),  # no success at any level in the only instance
    ([1, 2], 2),  # 1.5 -> [2] -> 2
    ([2, 1], 1),  # 1.5 -> [1] -> 1
    ([3, 4], 4),  # 3.5 -> [4]
    ([4, 3], 3),  # 3.5 -> [3]
    ([1, 1, 2, 2], 2),  # 1.5 -> (1+2+2)/3 = 1.67 -> 2
    ([2, 2, 1, 1], 1),  # 1.5 -> (2+1+1)/3 = 1.33 -> 1; plain rounding (half to even) gives 2
    ([4, 4, 5, 5], 5),  # 4.5 -> (4+5+5)/3 = 4.67 -> 5; plain rounding gives 4
    ([5, 5, 4, 4], 4),  # 4.5 -> (5+4+4)/3 = 4.33 -> 4
    ([1, 4, 1, 4], 3),  # 2.5 -> (4+1+4)/3 = 3
    ([4, 1, 4, 1], 2),  # 2.5 -> (1+4+1)/3 = 2
    ([1, 2, 3], 2),
    ([1, 1, 2], 1),  # 1.33
    ([1, 2, 2], 2),  # 1.67
    ([2, 2, 2, 3, 3], 2),  # 2.4: not a tie, nothing dropped
    ([2, 3, 3, 3, 2], 3),  # 2.6
    ([4, 5, 5, 5], 5),  # 4.75
    ([2, 3, 2, 3, 2, 3], 3),  # 2.5 -> (3+2+3+2+3)/5 = 2.6 -> 3
    ([3, 2, 3, 2, 3, 2], 2),  # 2.5 -> 2.4 -> 2
]


def reference_eq_2_1(samples: list[int]) -> int | None:
    """Eq. 2.1 as the thesis writes it, in exact arithmetic (no float, no shared helper)."""
    if not samples:
        return None
    mean = Fraction(sum(samples), len(samples))
    if mean.denominator == 2 and len(samples) > 1:  # "lying exactly in the middle of two levels"
        mean = Fraction(sum(samples[1:]), len(samples) - 1)
    whole, rest = divmod(mean, 1)
    return int(whole) + (1 if rest >= Fraction(1, 2) else 0)


@pytest.mark.parametrize(("samples", "expected"), EQ_2_1_BY_HAND)
def test_eq_2_1_by_hand(samples: list[int], expected: int) -> None:
    assert reference_eq_2_1(samples) == expected  # the reference agrees with the hand
    assert estimate_feature(samples) == expected  # and so does the code


def test_eq_2_1_without_samples_is_no_feature() -> None:
    assert estimate_feature([]) is None


def test_eq_2_1_on_every_four_instance_assessment() -> None:
    """All 5^4 sample lists of the study's four assessment instances, against the reference."""
    for samples in itertools.product(range(1, 6), repeat=4):
        assert estimate_feature(list(samples)) == reference_eq_2_1(list(samples)), samples


# --- the plans of §2.1.5 -----------------------------------------------------------------------
THERAPY_BY_HAND = {1: [1, 1, 2, 2], 2: [2, 2, 3, 3], 3: [3, 3, 4, 4], 4: [4, 4, 4, 4], 5: [4, 4, 4, 4]}


@pytest.mark.parametrize(("feature", "plan"), sorted(THERAPY_BY_HAND.items()))
def test_therapy_plan_by_hand(feature: int, plan: list[int]) -> None:
    assert therapy_plan(feature, 4) == plan
    rng = np.random.default_rng(0)
    assert plan_for("therapy", "JATT", feature=feature, horizon=4, rng=rng) == plan
    assert plan_for("therapy", "NAME", feature=feature, horizon=4, rng=rng) == plan


def test_assess_plan_by_hand() -> None:
    assert assess_plan(4) == [1, 2, 3, 4]
    assert plan_for("assess", "JATT", feature=2, horizon=4, rng=np.random.default_rng(0)) == [1, 2, 3, 4]


def test_explore_plan_is_uniform_and_independent() -> None:
    """Levels drawn uniformly and independently at every step: over 4000 plans, every level and
    every ordered pair of neighbours shows up near its share (chi-square, fixed seed)."""
    from scipy.stats import chisquare

    rng = np.random.default_rng(11)
    plans = [explore_plan(rng, 4) for _ in range(4000)]
    assert all(len(p) == 4 and set(p) <= {1, 2, 3, 4} for p in plans)
    levels = Counter(level for p in plans for level in p)
    assert sorted(levels) == [1, 2, 3, 4]
    assert chisquare([levels[k] for k in (1, 2, 3, 4)]).pvalue > 1e-3
    pairs = Counter((a, b) for p in plans for a, b in itertools.pairwise(p))
    assert chisquare([pairs[(a, b)] for a in range(1, 5) for b in range(1, 5)]).pvalue > 1e-3
    for step in range(4):  # uniform at every step, not only overall
        at = Counter(p[step] for p in plans)
        assert chisquare([at[k] for k in (1, 2, 3, 4)]).pvalue > 1e-3
    assert plan_for("explore", "NAME", feature=2, horizon=4, rng=np.random.default_rng(3)) == explore_plan(
        np.random.default_rng(3), 4)


# --- counterbalancing (§2.3.3) -----------------------------------------------------------------
def test_assessment_screens_alternate() -> None:
    assert assessment_screens(4, "left") == ["left", "right", "left", "right"]
    assert assessment_screens(3, "right") == ["right", "left", "right"]


def _valid_main_orders(count: int) -> set[tuple[str, ...]]:
    """Every order with equal left/right counts and no three in a row, enumerated by brute force."""
    return {order for order in itertools.product(("left", "right"), repeat=count)
            if order.count("left") == order.count("right")
            and not any(order[i] == order[i + 1] == order[i + 2] for i in range(count - 2))}


def test_main_screens_are_drawn_from_every_valid_order_and_only_those() -> None:
    valid = _valid_main_orders(8)
    rng = np.random.default_rng(5)
    seen = Counter(tuple(main_screens(8, rng)) for _ in range(6000))
    assert set(seen) == valid  # only valid orders, and all of them (random, not a fixed few)
    assert max(seen.values()) < 4 * 6000 / len(valid)  # none strongly favoured


def test_main_screens_with_an_odd_count_differ_by_one() -> None:
    rng = np.random.default_rng(9)
    lefts = Counter(main_screens(7, rng).count("left") for _ in range(400))
    assert set(lefts) == {3, 4}  # the extra one drawn at random, on either screen


def test_main_screens_for_a_single_instance_and_none() -> None:
    """A main phase of one part (`[main] parts = 1`) still has its instance's screen, drawn at random."""
    rng = np.random.default_rng(3)
    assert {tuple(main_screens(1, rng)) for _ in range(100)} == {("left",), ("right",)}
    assert main_screens(0, rng) == []


def session_log(tmp_path: Path, participant: int, **kw: Any) -> LogContents:
    options = SessionOptions(program=load_scenario(SCENARIOS / "storytelling.toml"), wizard="simulated",
                             clock="virtual", log_dir=tmp_path, console=False,
                             **{"seed": 7, "child_name": "Zorblax", "participant": participant, **kw})
    result = execute(options)
    assert result.log_path is not None
    return read_log(result.log_path)


def first_screen_and_mode(log: LogContents) -> tuple[str, str]:
    jatt = [i for i in log.topic("/task/instance") if i["task"] == "JATT"]
    main = [i for i in jatt if i["phase"] == "main"]
    assessed = [i["screen"] for i in jatt if i["phase"] == "assessment"]
    assert assessed == [["left", "right"][(k + (assessed[0] == "right")) % 2] for k in range(len(assessed))]
    modes = [i["mode"] for i in main]
    assert modes == [modes[0], modes[1]] * (len(modes) // 2) and {modes[0], modes[1]} == {"therapy", "explore"}
    return assessed[0], modes[0]


def test_counterbalancing_is_crossed_over_every_four_participants(tmp_path: Path) -> None:
    """§2.3.3 counterbalances the first screen and the first mode: crossed, participants 1-4 see
    the four (screen, mode) combinations once each, and every four participants repeat it."""
    seen = {p: first_screen_and_mode(session_log(tmp_path / str(p), p)) for p in range(1, 9)}
    combos = {(s, m) for s in ("left", "right") for m in ("therapy", "explore")}
    assert {seen[p] for p in (1, 2, 3, 4)} == combos
    assert all(seen[p] == seen[p + 4] for p in (1, 2, 3, 4))


def test_each_participant_sees_both_screens_first_and_both_modes_first(tmp_path: Path) -> None:
    """Whatever the crossing, each factor on its own is balanced over participants 1-4."""
    seen = [first_screen_and_mode(session_log(tmp_path / str(p), p)) for p in range(1, 5)]
    assert Counter(s for s, _ in seen) == {"left": 2, "right": 2}
    assert Counter(m for _, m in seen) == {"therapy": 2, "explore": 2}


# --- the session's log against the references --------------------------------------------------
@pytest.fixture(scope=shared_scope)
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[LogContents]:
    """Children of several profiles (a never-responding one times out at every level)."""
    profiles = [{"JATT": 2, "NAME": 3}, {"JATT": 5, "NAME": 5}, {"JATT": 1, "NAME": 4}, {"JATT": 3, "NAME": 1}]
    return [session_log(tmp_path_factory.mktemp("ref"), participant=3 + k, sim_child=child, seed=7 + k)
            for k, child in enumerate(profiles)]


def test_logged_profile_is_eq_2_1_of_the_logged_samples(logs: list[LogContents]) -> None:
    for log in logs:
        profile = log.topic("/profile")[0]  # the assessed profile (a second record adds IMIT)
        samples: dict[str, list[int]] = {"JATT": [], "NAME": []}
        for inst in log.topic("/task/instance"):
            if inst["phase"] == "assessment":
                samples[inst["task"]].append(inst["success_level"] or 5)
        assert len(samples["JATT"]) == len(samples["NAME"]) == 4
        assert profile["RJA"] == reference_eq_2_1(samples["JATT"])
        assert profile["RNA"] == reference_eq_2_1(samples["NAME"])


def test_logged_plans_are_the_thesis_plans(logs: list[LogContents]) -> None:
    modes_seen = set()
    for log in logs:
        profile = log.topic("/profile")[0]  # the assessed profile (a second record adds IMIT)
        for inst in log.topic("/task/instance"):
            feature = profile["RJA"] if inst["task"] == "JATT" else profile["RNA"]
            modes_seen.add(inst["mode"])
            if inst["mode"] == "assess":
                assert inst["plan"] == [1, 2, 3, 4]
            elif inst["mode"] == "therapy":
                assert inst["plan"] == THERAPY_BY_HAND[feature], (feature, inst)
            else:
                assert inst["mode"] == "explore" and len(inst["plan"]) == 4
                assert set(inst["plan"]) <= {1, 2, 3, 4}
            # the plan is executed in order until the first success (§2.1.5: aborted on a success)
            n = inst["success_trial"] or 4
            assert inst["executed"] == inst["plan"][:n]
            assert inst["success_level"] == (inst["plan"][n - 1] if inst["success_trial"] else None)
    assert modes_seen == {"assess", "therapy", "explore"}


# Table 2.1, column 5, per (task, level): the robot's primitives (op, target) and the target
# screen's video. "X" is the task instance's target screen. The NAME task's gaze at the child
# is ours (docs/design.md): the robot calls the child while looking at them.
TABLE_2_1 = {
    ("JATT", 1): ({("look_at", "X"), ("say", "[Name], look!")}, None),
    ("JATT", 2): ({("look_at", "X"), ("say", "[Name], look at that!"), ("point", "X")}, None),
    ("JATT", 3): ({("look_at", "X"), ("say", "[Name], look at that!"), ("point", "X")}, "muted"),
    ("JATT", 4): ({("look_at", "X"), ("say", "[Name], look at that!"), ("point", "X")}, "localised"),
    ("NAME", 1): ({("look_at", "child"), ("say", "[Name]!")}, None),
    ("NAME", 2): ({("look_at", "child"), ("say", "[Name], look over here!")}, None),
    ("NAME", 3): ({("look_at", "child"), ("say", "[Name], look over here!"), ("leds", "blink")}, None),
    ("NAME", 4): ({("look_at", "child"), ("say", "[Name], look over here!"), ("leds", "blink"),
                   ("wave", None)}, None),
}
NOT_AN_ELEMENT = {"breathing", "stop"}
SPEECH_SPEED = 90.0  # scenarios/storytelling.toml's speech speed, passed with every prompt  # the idle motion is switched off for a task; stops are safety


def _element(data: dict[str, Any], screen: str) -> tuple[str, Any]:
    args = data["args"]
    value = {"look_at": args.get("target"), "point": args.get("target"), "say": args.get("text"),
             "leds": args.get("pattern")}.get(data["op"])
    return data["op"], "X" if value == f"screen_{screen}" else value


def _clip_of(log: LogContents, trial: dict[str, Any]) -> str:
    (inst,) = [i for i in log.topic("/task/instance")
               if (i["task"], i["phase"], i["index"]) == (trial["task"], trial["phase"], trial["index"])]
    return str(load_scenario(SCENARIOS / "storytelling.toml").story.part(inst["part"]).clip)


def _part_of(log: LogContents, trial: dict[str, Any]) -> Any:
    (inst,) = [i for i in log.topic("/task/instance")
               if (i["task"], i["phase"], i["index"]) == (trial["task"], trial["phase"], trial["index"])]
    return load_scenario(SCENARIOS / "storytelling.toml").story.part(inst["part"])


def test_jatt_levels_1_and_2_show_the_still_on_both_screens_even_after_a_clip(logs: list[LogContents]) -> None:
    """Table 2.1: JATT levels 1-2 have a static picture on both screens (the clip's first frame,
    §2.1.2); after a higher level of the same instance started the clip (Explore's ⟨3, 2, …⟩),
    the target screen shows the still again before the robot acts (docs/design.md)."""
    after_a_clip = 0
    for log in logs:
        for trial in log.topic("/task/trial"):
            if trial["task"] != "JATT" or trial["level"] > 2 or "action_done" not in trial:
                continue
            still = str(_part_of(log, trial).still)
            first_robot = next(e.t for e in log.events if e.topic == "/robot/command" and e.t >= trial["t_start"]
                               and e.data["op"] not in NOT_AN_ELEMENT)
            for screen in ("left", "right"):
                shown = [e.data for e in log.events if e.topic == "/screen/command" and e.data["screen"] == screen
                         and e.t <= first_robot]
                assert shown[-1]["op"] == "image" and shown[-1]["args"]["media"] == still, (screen, trial)
            earlier = [t for t in log.topic("/task/trial") if (t["task"], t["phase"], t["index"])
                       == (trial["task"], trial["phase"], trial["index"]) and t["trial"] < trial["trial"]]
            after_a_clip += any(t["level"] >= 3 for t in earlier)
    assert after_a_clip, "no level 1-2 trial after a clip: the still's replacing the clip was not seen"


def test_each_level_sends_exactly_the_elements_of_table_2_1(logs: list[LogContents]) -> None:
    """Exact sets, not subsets: an extra wave at JATT level 1 or a missing point fails."""
    checked = set()
    for log in logs:
        for trial in log.topic("/task/trial"):
            if trial["outcome"] != "timeout":  # the whole action ran, nothing after a success mixed in
                continue
            window = [e for e in log.events if trial["t_start"] <= e.t <= trial["action_done"]]
            robot = [_element(e.data, trial["screen"]) for e in window
                     if e.topic == "/robot/command" and e.data["op"] not in NOT_AN_ELEMENT]
            clips = [e.data for e in window if e.topic == "/screen/command" and e.data["op"] == "clip"]
            elements, video = TABLE_2_1[(trial["task"], trial["level"])]
            assert set(robot) == elements and len(robot) == len(elements), trial
            if video is None:
                assert clips == [], trial
            else:
                (clip,) = clips
                assert clip["screen"] == trial["screen"], trial  # on the target screen only
                assert clip["args"]["muted"] == (video == "muted"), trial
                assert (clip["args"]["sound"] == "localised") == (video == "localised"), trial
                assert clip["args"]["media"] == _clip_of(log, trial), trial  # the part's own video
            says = [e.data for e in window if e.topic == "/robot/command" and e.data["op"] == "say"]
            assert [d["args"].get("speed") for d in says] == [SPEECH_SPEED], trial  # the scenario's voice
            if ("point", "X") in elements:  # the arm on the target's side (screens named from the robot)
                (point,) = [e.data for e in window if e.topic == "/robot/command" and e.data["op"] == "point"]
                assert point["args"]["arm"] == trial["screen"], trial
            if ("leds", "blink") in elements:  # docs/design.md: white for 1 s, a colour a NAO can show
                (leds,) = [e.data for e in window if e.topic == "/robot/command" and e.data["op"] == "leds"]
                assert leds["args"]["color"] in NAO_LED_COLOURS, trial  # an unknown colour fails on the robot
                assert (leds["args"]["color"], leds["args"]["duration_s"]) == ("white", 1.0), trial
            checked.add((trial["task"], trial["level"]))
    assert checked == set(TABLE_2_1)  # every level of both tasks was seen whole
