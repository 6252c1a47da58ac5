"""Strict input: what an acceptance audit found accepted or badly explained, through the real CLI.

Each case runs `nao-session` in a subprocess and checks exit code 2, no traceback, a first line
`nao-session: error: FILE: PLACE: problem` that stands on its own, and the words that matter.
"""
from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import pytest

from conftest import SCENARIOS, STORY, nao_session, nao_session_here
from runtime.core.errors import UserError

RECEIVER = SCENARIOS / "receiver_training.toml"
SIM = ("--wizard", "simulated", "--clock", "virtual", "--quiet")
JARGON = ("Input should", "instance of", "valid dictionary", "literal[", "Field required", "Traceback")


def error_lines(done) -> list[str]:  # type: ignore[no-untyped-def]
    """The error's lines, after checking exit 2, no traceback or pydantic words, a self-contained head."""
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    for word in JARGON:
        assert word not in done.stderr and word not in done.stdout, (word, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert lines and lines[0].startswith("nao-session: error: "), done.stderr
    return lines


def assert_one_line(done, *needles: str) -> str:  # type: ignore[no-untyped-def]
    lines = error_lines(done)
    assert len(lines) == 1, lines
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def storytelling(tmp_path: Path, extra: str = "", *, session: str | None = None, story: Path = STORY,
                 assessment_parts: str = "1") -> Path:
    """A small storytelling scenario (one assessment part, two main parts) with `extra` appended."""
    head = session if session is not None else f'[session]\ntitle = "t"\nstory = "{story.as_posix()}"\n'
    path = tmp_path / "scenario.toml"
    path.write_text(f"{head}[assessment]\nparts = {assessment_parts}\n[main]\nparts = 2\n{extra}", encoding="utf-8")
    return path


def receiver(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "receiver.toml"
    path.write_text('kind = "receiver"\n[session]\ntitle = "t"\n' + extra, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def story_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    copy = tmp_path_factory.mktemp("story") / "story"
    shutil.copytree(STORY.parent, copy)
    return copy


def story_variant(story_dir: Path, name: str, old: str, new: str) -> Path:
    text = (story_dir / "story.toml").read_text(encoding="utf-8")
    assert old in text, old
    path = story_dir / f"{name}.toml"
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    return path


# --- 1. a boolean is never a number ------------------------------------------------------------------

BOOLEAN_SCENARIOS = {
    "horizon": ("[timing]\nhorizon = true\n", "timing.horizon: must be a whole number, got true"),
    "assessment parts": ("", "assessment.parts: must be a whole number, got true"),
    "timeout (a float)": ("[timing]\ntrial_timeout_s = false\n", "timing.trial_timeout_s: must be a number, got false"),
    "calibration yaw": ("[calibration.child]\nyaw = true\n", "calibration.child.yaw: must be a number, got true"),
    "narration lines (optional int)": ("[timing]\nnarration_lines = true\n", "timing.narration_lines: must be a whole"),
    "a number as text": ('[timing]\nhorizon = "4"\n', "timing.horizon: must be a whole number, got '4'"),
    "a fraction for a whole number": ("[timing]\nhorizon = 2.5\n", "timing.horizon: must be a whole number, got 2.5"),
}


@pytest.mark.parametrize("case", sorted(BOOLEAN_SCENARIOS))
def test_booleans_are_not_numbers_in_scenarios(tmp_path: Path, case: str) -> None:
    extra, expected = BOOLEAN_SCENARIOS[case]
    path = storytelling(tmp_path, extra, assessment_parts="true" if case == "assessment parts" else "1")
    assert_one_line(nao_session_here("validate", str(path)), "scenario.toml", expected)


def test_whole_numbers_pass_where_decimals_are_expected(tmp_path: Path) -> None:
    path = storytelling(tmp_path, "[timing]\ntrial_timeout_s = 2\n[calibration.child]\nyaw = 0\npitch = 5\n")
    done = nao_session_here("validate", str(path))
    assert done.returncode == 0 and ": ok" in done.stdout, done.stderr


def test_booleans_are_not_numbers_in_stories(tmp_path: Path, story_dir: Path) -> None:
    story = story_variant(story_dir, "bool_duration", 'clip_duration_s = ', 'clip_duration_s = true #')
    done = nao_session_here("validate", str(storytelling(tmp_path, story=story)))
    assert_one_line(done, "bool_duration.toml: parts[0].clip_duration_s: must be a number, got true")


@pytest.mark.parametrize("extra, expected", [
    ("[simulated_trainee]\nrepetitions = true\n", "simulated_trainee.repetitions: must be a whole number, got true"),
    ("[perception]\nmin_confidence = true\n", "perception.min_confidence: must be a number, got true"),
])
def test_booleans_are_not_numbers_in_receiver_scenarios(tmp_path: Path, extra: str, expected: str) -> None:
    assert_one_line(nao_session_here("validate", str(receiver(tmp_path, extra))), "receiver.toml", expected)


# --- 2. messages: every problem, plain words ---------------------------------------------------------

def test_every_problem_is_named_on_one_line_when_short(tmp_path: Path) -> None:
    path = storytelling(tmp_path, "[timing]\nhorizon = 0\n", session='[session]\nstory = "s.toml"\n')
    # Run from the scenario's folder: the one-line form depends on the message's length, and the
    # temporary folder's path is longer under pytest-xdist.
    line = assert_one_line(nao_session_here("validate", path.name, cwd=tmp_path))
    assert "session.title: required key is missing" in line and "timing.horizon: must be at least 1, got 0" in line


def test_many_problems_get_a_line_each_after_a_self_contained_first_line(tmp_path: Path) -> None:
    extra = ('first_mode = "optimal2"\n[timing]\nhorizon = 0\ntrial_timeout_s = -1\nclip_end = "fade"\n'
             "[calibration]\nchild = 4\n")  # first_mode is in the template's [main]
    path = storytelling(tmp_path, extra, session="session = 3\n")
    lines = error_lines(nao_session_here("validate", str(path)))
    head, *rest = lines
    assert head.startswith(f"nao-session: error: {path}: session: must be a table with keys title, story")
    assert head.endswith("got 3 (and 5 more problems, below)"), head
    assert len(rest) == 5 and all(line.startswith("  ") for line in rest), rest
    body = "\n".join(rest)
    for expected in ("timing.horizon: must be at least 1, got 0", "timing.trial_timeout_s: must be greater than 0",
                     "timing.clip_end: must be one of 'hold', 'loop', got 'fade'",
                     "calibration.child: must be a table with keys yaw, pitch and distance_m, got 4",
                     "main.first_mode: must be one of 'counterbalanced', 'therapy', 'explore', 'optimal', 'adaptive', "
                     "got 'optimal2'"):
        assert expected in body, (expected, body)


def test_unknown_keys_list_the_known_ones(tmp_path: Path) -> None:
    done = nao_session_here("validate", str(storytelling(tmp_path, "[timing]\nhorizont = 4\n")))
    assert_one_line(done, 'timing.horizont: unknown key "horizont" (known: trial_timeout_s, horizon,')


def test_story_placeholder_error_quotes_the_text_once(tmp_path: Path, story_dir: Path) -> None:
    story = story_variant(story_dir, "brace", '"This is Pip.",', '"This is {Pip.",')
    line = assert_one_line(nao_session_here("validate", str(storytelling(tmp_path, story=story))),
                           "brace.toml: parts[0].narration[0]: bad placeholder in 'This is {Pip.'")
    assert line.count("This is {Pip.") == 1 and "got" not in line, line


def test_profile_default_error_is_not_doubled(tmp_path: Path) -> None:
    line = assert_one_line(nao_session_here("validate", str(receiver(tmp_path, '[profile]\ndefault = "RNA=9"\n'))),
                           "profile.default: the value of RNA must be 0, 1, 2 or 3, got '9'")
    assert line.count("got") == 1, line


def test_sampled_profile_total_names_the_option(tmp_path: Path) -> None:
    done = nao_session("run", str(RECEIVER), *SIM, "--log-dir", str(tmp_path),
                       "--profile", f"sampled:{tmp_path / 'M.json'},total=99")
    assert_one_line(done, "--profile: total range '99' must lie within 0-28")


@pytest.mark.parametrize("command", ["run", "validate"])
def test_a_story_is_not_a_scenario(tmp_path: Path, command: str) -> None:
    args = [command, str(STORY), *(SIM if command == "run" else ()), *(["--log-dir", str(tmp_path)] if command == "run" else [])]
    assert_one_line(nao_session(*args), f"{STORY}: this is a story file, not a scenario (it has",
                    "[[parts]]", "[session]")


def test_naoqi_emulator_on_a_busy_port_says_so() -> None:
    pytest.importorskip("qi")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = nao_session("naoqi-emulator", "--listen", f"tcp://127.0.0.1:{port}", timeout=60)
    assert_one_line(done, f"--listen: cannot listen on tcp://127.0.0.1:{port}: port {port} is already in use",
                    "pick another port")


# --- 3. perception scripts ------------------------------------------------------------------------------

def run_script(tmp_path: Path, lines: list[str]):  # type: ignore[no-untyped-def]
    script = tmp_path / "script.jsonl"
    script.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return nao_session("run", str(RECEIVER), *SIM, "--log-dir", str(tmp_path), "--perception-script", str(script))


WORD = '{"t": 1, "event": "touch"}'


@pytest.mark.parametrize("line, expected", [
    ('{"t": 2, "event": "word", "text": "NAO!", "azimuth": 60}',
     'line 3: unknown key "azimuth" for a "word" event (known: t, event, text, confidence, azimuth_deg)'),
    ('{"t": 2, "event": "touch", "sensr": "head_front"}', 'line 3: unknown key "sensr" for a "touch" event (known: t, event, sensor)'),
    ('{"t": 1e300, "event": "touch"}', "line 3: 't' (seconds from the start) must be a number from 0 to 86400 (24 h), got 1e+300"),
    ('{"t": true, "event": "touch"}', "line 3: 't' (seconds from the start) must be a number from 0 to 86400"),
])
def test_perception_script_lines_are_checked(tmp_path: Path, line: str, expected: str) -> None:
    done = run_script(tmp_path, ["# a comment", WORD, line])
    assert_one_line(done, "script.jsonl: " + expected)
    assert not list(tmp_path.glob("*.mcap"))


def test_the_script_keys_are_what_the_fake_robot_reads() -> None:
    from runtime.receiver.runner import PERCEPTION_KINDS
    from runtime.receiver.scripts import SCRIPT_KEYS
    from runtime.robots.perception import PERCEPTION_KEYS, validate_perception

    assert SCRIPT_KEYS is PERCEPTION_KEYS  # one table: a script line and a ZeroMQ inject accept the same keys
    assert set(SCRIPT_KEYS) == set(PERCEPTION_KINDS)
    full = {"word": {"text": "NAO!", "confidence": 0.9, "azimuth_deg": 10}, "touch": {"sensor": "head_rear"},
            "sound": {"azimuth_deg": 5, "energy": 2.0}}
    for kind, keys in SCRIPT_KEYS.items():
        assert set(full[kind]) == set(keys)
        assert set(validate_perception({"event": kind, **full[kind]})) == {"kind", *keys}
        with pytest.raises(ValueError, match=f'unknown key "t" for a "{kind}" event \\(known: event, '):
            validate_perception({"kind": kind, **full[kind], "t": 1})  # the script's own "t" is not an event key


# --- 4. validate loads [main] params as run does ---------------------------------------------------------

def with_params(tmp_path: Path, params: object, modes: str = '["therapy", "optimal"]') -> Path:
    (tmp_path / "p.json").write_text(json.dumps(params), encoding="utf-8")
    return storytelling(tmp_path, f'modes = {modes}\nparams = "p.json"\n')


def study_params() -> dict:
    return json.loads((Path(__file__).resolve().parents[1] / "runtime" / "planning" / "study.json").read_text())


@pytest.mark.parametrize("case", ["no tasks", "no NAME task", "reward true", "unused but broken"])
def test_validate_checks_the_params(tmp_path: Path, case: str) -> None:
    params: dict = study_params()
    modes = '["therapy", "optimal"]'
    if case == "no tasks" or case == "unused but broken":
        params = {"x": 1}
        modes = '["therapy", "explore"]' if case == "unused but broken" else modes
    elif case == "no NAME task":
        params["tasks"] = {k: v for k, v in params["tasks"].items() if k.upper() != "NAME"}
    else:
        params["reward"] = True
    needle = {"no tasks": "p.json: tasks: missing", "unused but broken": "p.json: tasks: missing",
              "no NAME task": "p.json: unknown task 'NAME'", "reward true": "p.json: reward: must be a number"}[case]
    path = with_params(tmp_path, params, modes)
    assert_one_line(nao_session_here("validate", str(path)), needle)
    assert_one_line(nao_session("run", str(path), *SIM, "--log-dir", str(tmp_path)), needle)  # the same, before starting


def test_good_params_validate(tmp_path: Path) -> None:
    done = nao_session_here("validate", str(with_params(tmp_path, study_params())))
    assert done.returncode == 0 and ": ok" in done.stdout, done.stderr


@pytest.mark.parametrize("modes", [None, "therapy,optimal"])
def test_simulate_checks_its_params_file_as_validate_checks_the_scenarios(tmp_path: Path, modes: str | None) -> None:
    """`simulate --params` gets the very error `[main] params` gets, before any session (and worker) starts,
    also when no mode plans with it."""
    path = with_params(tmp_path, {"x": 1}, '["therapy", "optimal"]' if modes else '["therapy", "explore"]')
    expected = assert_one_line(nao_session_here("validate", str(path)), f"{tmp_path / 'p.json'}: tasks: missing")
    record = tmp_path / "logs"
    done = nao_session("simulate", str(SCENARIOS / "smoke.toml"), "--children", "4", "--jobs", "2",
                       "--params", str(tmp_path / "p.json"), "--record", str(record), *(["--modes", modes] if modes else []))
    if modes:
        assert assert_one_line(done) == expected
    else:  # issue 20: an option without effect is refused, not ignored
        assert_one_line(done, "--params: no mode of this simulation plans with it (modes therapy, explore)")
    assert not list(record.glob("*")), "no session ran"


def test_simulate_runs_with_good_params(tmp_path: Path) -> None:
    (tmp_path / "p.json").write_text(json.dumps(study_params()), encoding="utf-8")
    done = nao_session("simulate", str(SCENARIOS / "smoke.toml"), "--children", "1", "--modes", "optimal",
                       "--params", str(tmp_path / "p.json"), "--seed", "3")
    assert done.returncode == 0 and "outcomes: finished 1" in done.stdout, done.stderr


@pytest.mark.parametrize("modes, expected", [
    (("random",), "--modes: main.modes[0]: must be one of 'therapy', 'explore', 'optimal', 'adaptive', got 'random'"),
    (("therapy", "assess"), "--modes: main.modes[1]: must be one of 'therapy', 'explore', 'optimal', 'adaptive', got 'assess'"),
    ((), "--modes: main.modes: must have at least 1 item(s)"),
])
def test_simulate_modes_the_scenario_refuses_are_named_in_plain_words(modes: tuple[str, ...], expected: str) -> None:
    """What `--modes` makes of the scenario's [main] is checked by its model; `parse_modes` refuses these
    first on the command line, so this is the programmatic path (a SimulationSpec built by code)."""
    from runtime.sim.batch import SimulationSpec, load_spec

    with pytest.raises(UserError) as caught:
        load_spec(SimulationSpec(scenario=(SCENARIOS / "smoke.toml").resolve(), modes=modes))
    assert caught.value.format() == expected
    assert not any(word in expected for word in JARGON)


def test_simulate_modes_option_names_the_allowed_values() -> None:
    done = nao_session("simulate", str(SCENARIOS / "smoke.toml"), "--children", "1", "--modes", "therapy,random")
    assert_one_line(done, "--modes: expected a comma-separated list of therapy, explore, optimal, adaptive, got 'therapy,random'")


# --- 5. options that are refused -------------------------------------------------------------------------

@pytest.mark.parametrize("scenario, args, expected", [
    (RECEIVER, ["--sim-child", "JATT=2,NAME=2"], "--sim-child: only storytelling scenarios have a simulated child"),
    (SCENARIOS / "smoke.toml", ["--child-name", ""], "--child-name: is empty"),
    (SCENARIOS / "smoke.toml", ["--child-name", "  \t"], "--child-name: is empty"),
])
def test_refused_run_options(tmp_path: Path, scenario: Path, args: list[str], expected: str) -> None:
    assert_one_line(nao_session("run", str(scenario), *SIM, "--log-dir", str(tmp_path), *args), expected)
    assert not list(tmp_path.glob("*.mcap"))


def test_simulate_profiles_must_add_up_to_one() -> None:
    done = nao_session("simulate", str(SCENARIOS / "smoke.toml"), "--children", "1",
                       "--profiles", "JATT=1:0.5,2:0.2;NAME=2")
    assert_one_line(done, "--profiles: JATT: the probabilities of the levels must add up to 1, but they add up to 0.7")


@pytest.mark.parametrize("text, ok", [("JATT=1:0.1,2:0.2,3:0.7", True), ("JATT=1:0.3333333,2:0.6666667", True),
                                      ("JATT=1:0.5,2:0.4999", False), ("JATT=1:0.5,2:0.6", False)])
def test_profile_probability_tolerance(text: str, ok: bool) -> None:
    from runtime.sim.batch import parse_profiles

    if ok:
        assert abs(sum(parse_profiles(text).weights["JATT"]) - 1) < 1e-9
    else:
        with pytest.raises(UserError, match="add up to 1") as caught:
            parse_profiles(text)
        assert caught.value.where == "--profiles"


def test_several_problems_format() -> None:
    short = UserError("a", file="f.toml", where="x", also=[("y", "b")])
    assert short.format() == "f.toml: x: a; y: b"
    long = UserError("a" * 100, file="f.toml", where="x", also=[("y", "b" * 100), ("z", "c")])
    assert long.format().splitlines() == [f"f.toml: x: {'a' * 100} (and 2 more problems, below)",
                                          f"  y: {'b' * 100}", "  z: c"]

