"""Malformed input gets one clear line naming the file, the place and the problem; exit code 2."""
from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from conftest import REPO, SCENARIOS, STORY, free_port, nao_session, nao_session_here

STORY_DIR = STORY.parent


def make_scenario(tmp_path: Path, edit: Callable[[str], str] = lambda s: s,
                  edit_story: Callable[[str], str] | None = None) -> Path:
    """A copy of smoke.toml (and, if edited, of the story with its media) in tmp_path."""
    story = STORY
    if edit_story is not None:
        copy = tmp_path / "story"
        shutil.copytree(STORY_DIR, copy)
        story = copy / "story.toml"
        story.write_text(edit_story(story.read_text()))
        (copy / "media" / "p01.png.webm").write_bytes((copy / "media" / "p01.png").read_bytes())
        (copy / "media" / "notes.png").write_text("not a picture at all")
    text = (SCENARIOS / "smoke.toml").read_text().replace('"../stories/pip-learns-to-fly/story.toml"',
                                                          f'"{story.as_posix()}"')
    path = tmp_path / "scenario.toml"
    path.write_text(edit(text))
    return path


def replace(old: str, new: str) -> Callable[[str], str]:
    def edit(text: str) -> str:
        assert old in text, old
        return text.replace(old, new, 1)
    return edit


SCENARIO_CASES = {
    "toml syntax": (replace("trial_timeout_s = 1.0", "trial_timeout_s = = 1.0"), "line 11", "invalid TOML"),
    "unknown key": (replace("horizon = 4", "horizont = 4"), "timing.horizont", "unknown key"),
    "negative timeout": (replace("trial_timeout_s = 1.0", "trial_timeout_s = -1"), "timing.trial_timeout_s",
                         "greater than 0"),
    "horizon not a number": (replace("horizon = 4", 'horizon = "four"'), "timing.horizon", "whole number"),
    "unknown mode": (replace('modes = ["therapy", "explore"]', 'modes = ["therapy", "random"]'), "main.modes[1]",
                     "therapy"),
    "first mode not listed": (replace('first_mode = "therapy"', 'first_mode = "optimal"'), "main",
                              "not one of modes"),
    "missing story": (lambda s: re.sub(r"^story = .*$", "", s, flags=re.M), "session.story", "missing"),
    "story not found": (lambda s: s.replace("story.toml\"", "nope.toml\"", 1), "session.story", "story file not found"),
    "too many parts": (replace("parts = 2", "parts = 40"), "main.parts", "story parts"),
    "bad clip end": (replace("horizon = 4", 'horizon = 4\nclip_end = "fade"'), "timing.clip_end", "hold"),
    "wrong kind": (lambda s: 'kind = "dance"\n' + s, "kind", "kind"),
}

STORY_CASES = {
    "story syntax": (replace('title = "Pip Learns to Fly"', 'title = "Pip'), "story.toml", "invalid TOML"),
    "missing media": (replace('still = "media/p01.png"', 'still = "media/p99.png"'), "parts[0].still",
                      "media file not found"),
    "empty narration line": (replace('"This is Pip.",', '"",'), "parts[0].narration", "empty"),
    "unknown placeholder": (replace('"This is Pip.",', '"This is {nmae}.",'), "parts[0].narration",
                            "unknown placeholder"),
    "bad imitation kind": (lambda s: s.replace('kind = "fly"', 'kind = "swim"', 1), "imitation.kind", "fly"),
    "duplicate part id": (replace('id = "p02-rosa"', 'id = "p01-pip"'), "parts", "used twice"),
    "media outside the story": (replace('clip = "media/p01.webm"', 'clip = "../../../../../../etc/passwd"'),
                                "parts[0].clip", "inside the story's folder"),
    "still as a clip": (replace('theme_clip = "media/theme.webm"', 'theme_clip = "media/p01.png"'), "theme_clip",
                        "a clip must be one of"),
    "text named like a picture": (replace('still = "media/p01.png"', 'still = "media/notes.png"'),
                                  "parts[0].still", "is not a PNG file"),
    "a still of the wrong type": (replace('still = "media/p01.png"', 'still = "media/p01.webm"'), "parts[0].still",
                                  "a still must be one of"),
    "clip that is not video": (replace('clip = "media/p01.webm"', 'clip = "media/p01.png.webm"'), "parts[0].clip",
                               "is not a WEBM file"),
}


MORE_BELOW = re.compile(r" \(and (\d+) more problems?, below\)$")


def assert_clear_error(done, *needles: str) -> None:  # type: ignore[no-untyped-def]
    """Exit 2, no traceback, and the error as the CLI prints it: a first line `nao-session: error: …`
    that stands on its own (it names the first needle, the file or option), then, when a file has
    several problems, one indented line each, as many as the first line announces. Every needle is
    somewhere in the message (a "place: problem" needle on one line)."""
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "Traceback" not in done.stderr and "Traceback" not in done.stdout
    head, *rest = done.stderr.strip().splitlines() or [""]
    assert head.startswith("nao-session: error: "), done.stderr
    if needles:
        assert needles[0] in head, (needles[0], head)
    announced = MORE_BELOW.search(head)
    assert len(rest) == (int(announced.group(1)) if announced else 0), done.stderr
    assert all(line.startswith("  ") and line.strip() for line in rest), done.stderr
    lines = [head, *rest]
    for needle in needles:
        assert any(needle in line for line in lines), (needle, lines)


@pytest.mark.parametrize("case", sorted(SCENARIO_CASES))
def test_malformed_scenario(tmp_path: Path, case: str) -> None:
    edit, where, problem = SCENARIO_CASES[case]
    path = make_scenario(tmp_path, edit)
    assert_clear_error(nao_session_here("validate", str(path)), "scenario.toml", where, problem)


def test_several_problems_are_all_named(tmp_path: Path) -> None:
    """Short problems share the first line; long ones (or a long file path) follow it, one line each."""
    edit = replace("horizon = 4", 'horizon = 0\nclip_end = "fade"')
    done = nao_session_here("validate", str(make_scenario(tmp_path, edit)))
    assert_clear_error(done, "scenario.toml", "timing.horizon: must be at least 1, got 0",
                       "timing.clip_end: must be one of 'hold', 'loop', got 'fade'")
    timing, lines = (replace("horizon = 4\n", 'horizon = 0\nclip_end = "fade"\nhorizont = 4\n'),
                     replace("narration_lines = 1 ", 'narration_lines = "two" '))
    done = nao_session_here("validate", str(make_scenario(tmp_path, lambda text: lines(timing(text)))))
    assert_clear_error(done, "scenario.toml", "timing.horizon: must be at least 1, got 0",
                       "  timing.narration_lines: must be a whole number, got 'two'",
                       "  timing.clip_end: must be one of 'hold', 'loop', got 'fade'",
                       '  timing.horizont: unknown key "horizont" (known: trial_timeout_s, horizon')
    assert done.stderr.splitlines()[0].endswith("(and 3 more problems, below)"), done.stderr


@pytest.mark.parametrize("case", sorted(STORY_CASES))
def test_malformed_story(tmp_path: Path, case: str) -> None:
    edit, where, problem = STORY_CASES[case]
    path = make_scenario(tmp_path, edit_story=edit)
    assert_clear_error(nao_session_here("validate", str(path)), "story.toml", where, problem)


def test_missing_scenario_file(tmp_path: Path) -> None:
    assert_clear_error(nao_session("run", str(tmp_path / "none.toml"), "--wizard", "simulated"), "none.toml",
                       "file not found")


def test_scenario_is_a_directory(tmp_path: Path) -> None:
    assert_clear_error(nao_session_here("validate", str(tmp_path)), "is a directory")


def test_scenario_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes("title = 'caf\xe9'".encode("latin-1"))
    assert_clear_error(nao_session_here("validate", str(path)), "latin1.toml", "not UTF-8")


@pytest.mark.parametrize("args, needles", [
    (["--sim-child", "JATT=7,NAME=2"], ("--sim-child", "1, 2, 3 or 4")),
    (["--sim-child", "JATT=2"], ("--sim-child", "missing NAME")),
    (["--sim-child", "GAZE=2,NAME=2"], ("--sim-child", "TASK=LEVEL")),
    (["--robot", "pepper://x"], ("--robot", "unknown robot")),
    (["--participant", "0"], ("--participant", "positive")),
    (["--clock", "virtual", "--robot", "fake+tcp://127.0.0.1:1"], ("--clock", "virtual time")),
    (["--screens", "projector"], ("--screens", "unknown screens")),
    # issue 20, bug 1: a negative seed was numpy's traceback
    (["--seed", "-5"], ("--seed", "from 0 up, got -5")),
    # issue 20, bug 2: a fake robot address ZeroMQ cannot take was zmq's "Invalid argument" traceback
    (["--clock", "real", "--robot", "fake+tcp://127.0.0.1"], ("--robot", "bad ZeroMQ address 'fake+tcp://127.0.0.1'")),
    (["--clock", "real", "--robot", "fake+tcp://127.0.0.1:abc"], ("--robot", "bad port 'abc'")),
    (["--clock", "real", "--robot", "fake+tcp://999.1.1.1:5590"], ("--robot", "'999.1.1.1'", "not an IPv4 address")),
])
def test_bad_run_options(args: list[str], needles: tuple[str, ...]) -> None:
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual",
                       *args) if "--clock" not in args else \
        nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", *args)
    assert_clear_error(done, *needles)


def test_demo_refuses_a_negative_seed(tmp_path: Path) -> None:
    assert_clear_error(nao_session("demo", "--seed", "-5", "--log-dir", str(tmp_path)), "--seed", "from 0 up")
    assert not list(tmp_path.glob("*.mcap"))


@pytest.mark.parametrize("bind, needles", [
    ("127.0.0.1:5595", ("--bind", "bad ZeroMQ address '127.0.0.1:5595'", "tcp://HOST:PORT")),
    ("tcp://999.1.1.1:5595", ("--bind", "'999.1.1.1'", "not an IPv4 address")),
    ("tcp://127.0.0.1:0", ("--bind", "bad port '0'")),
])
def test_fake_robot_refuses_an_address_zmq_cannot_bind(bind: str, needles: tuple[str, ...]) -> None:
    assert_clear_error(nao_session("fake-robot", "--bind", bind), *needles)


def test_virtual_clock_refused_for_a_person() -> None:
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "keyboard", "--clock", "virtual")
    assert_clear_error(done, "--clock", "--wizard simulated")


def test_unknown_option_value() -> None:
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "telepathic")
    assert done.returncode == 2 and "--wizard: unknown wizard 'telepathic'" in done.stderr  # names the choices
    assert "keyboard, simulated, web" in done.stderr and "Traceback" not in done.stderr
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--clock", "sundial")
    assert done.returncode == 2 and "invalid choice" in done.stderr and "Traceback" not in done.stderr


def test_unreachable_fake_robot(tmp_path: Path) -> None:
    address = f"tcp://127.0.0.1:{free_port()}"
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot", f"fake+{address}",
                       "--log-dir", str(tmp_path))
    assert_clear_error(done, "--robot", address, "cannot reach")


def test_inspect_not_a_log(tmp_path: Path) -> None:
    bogus = tmp_path / "notes.mcap"
    bogus.write_text("these are not the logs you are looking for")
    assert_clear_error(nao_session_here("inspect", str(bogus)), "notes.mcap", "not a readable MCAP")
    assert_clear_error(nao_session_here("inspect", str(tmp_path / "absent.mcap")), "absent.mcap", "no such log")


def test_validate_accepts_the_shipped_scenarios() -> None:
    for name in ("storytelling.toml", "smoke.toml"):
        done = nao_session_here("validate", str(SCENARIOS / name))
        assert done.returncode == 0 and ": ok" in done.stdout, done.stderr


@pytest.mark.parametrize("args, needles", [  # issue 20, rough edges
    (["plan", "--task", "JATT", "--profile", "2", "--horizon", "100000"], ("--horizon", "1..50")),
    (["run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual", "--child-name", "Ana\nBo"],
     ("--child-name", "control character")),
    (["run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual", "--child-name", "a" * 100],
     ("--child-name", "100 characters", "at most 40")),
    (["fake-robot", "--time-scale", "0"], ("--time-scale", "greater than 0")),
])
def test_rough_edges_are_named(args: list[str], needles: tuple[str, ...], tmp_path: Path) -> None:
    assert_clear_error(nao_session(*args, "--log-dir", str(tmp_path)) if args[0] == "run" else nao_session(*args),
                       *needles)


def test_profiles_sample_names_total(tmp_path: Path) -> None:
    model = tmp_path / "clinic.model.json"
    fitted = nao_session_here("profiles", "fit", str(REPO / "examples" / "synthetic_clinic.csv"), "--out", str(model))
    assert fitted.returncode == 0, fitted.stderr
    done = nao_session_here("profiles", "sample", str(model), "--n", "2", "--language", "none", "--total", "200-300")
    assert_clear_error(done, "--total", "within 0-28")


def test_a_story_folder_and_a_key_file_are_named_as_what_they_are(tmp_path: Path) -> None:
    """Issue 20, rough edges: `story` naming a folder, and `--curve-keys` naming a file."""
    scenario = tmp_path / "s.toml"
    (tmp_path / "mystory").mkdir()
    scenario.write_text('[session]\ntitle = "t"\nstory = "mystory"\n', encoding="utf-8")
    assert_clear_error(nao_session_here("validate", str(scenario)), str(scenario), "session.story",
                       "mystory is a folder", "mystory/story.toml")
    key_file = tmp_path / "keys.txt"
    key_file.write_text("not a directory", encoding="utf-8")
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--robot",
                       "fake+tcp://127.0.0.1:5999", "--curve-keys", str(key_file), "--log-dir", str(tmp_path))
    assert_clear_error(done, "--curve-keys", "is a file")


def test_the_summary_says_what_a_sample_of_5_means(tmp_path: Path) -> None:
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual",
                       "--sim-child", "JATT=4,NAME=4", "--seed", "2", "--quiet", "--log-dir", str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert "assessed profile: RJA=5 (samples [5])" in done.stdout   # a child who answered at no level
    assert "a sample of 5: no success at any level" in done.stdout
    from runtime.log.reader import read_log

    (log,) = tmp_path.glob("*.mcap")
    session = read_log(log).metadata["session"]
    assert Path(session["scenario_path"]).is_absolute() and Path(session["story_path"]).is_absolute()


def test_curve_keys_with_the_in_process_robot_is_refused(tmp_path: Path) -> None:
    """Issue 20: an option that has no effect is refused, not ignored."""
    done = nao_session("run", str(SCENARIOS / "smoke.toml"), "--wizard", "simulated", "--clock", "virtual",
                       "--curve-keys", str(tmp_path), "--log-dir", str(tmp_path))
    assert_clear_error(done, "--curve-keys", "only a fake robot over ZeroMQ")
    assert not list(tmp_path.glob("*.mcap"))
