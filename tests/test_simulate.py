"""`nao-session simulate`: many whole sessions through the session code, reproducible from a seed;
and the virtual-time loop's fast path, which those sessions run on."""
from __future__ import annotations

import asyncio
import json
import socket
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import SCENARIOS, nao_session
from runtime.cli.main import main as cli_main
from runtime.core.clock import VirtualTimeLoop
from runtime.core.clock import sleep as clock_sleep
from runtime.core.errors import UserError
from runtime.log.reader import read_log
from runtime.scenarios import load_scenario
from runtime.session.contracts import SessionOptions
from runtime.session.run import run_session
from runtime.sim.batch import SimulationSpec, child_seeds, parse_profiles, run_simulation

STORYTELLING = (SCENARIOS / "storytelling.toml").resolve()
UNIFORM = parse_profiles("uniform")


def _summary(result: Any) -> list[tuple[Any, ...]]:
    return [(c.index, c.profile, c.assessed, c.outcome, round(c.session_s, 9), c.instances) for c in result.children]


# --- reproducible from the seed ------------------------------------------------------------------

def test_same_seed_same_sessions_whatever_the_number_of_jobs() -> None:
    spec = SimulationSpec(scenario=STORYTELLING)
    one = run_simulation(spec, 6, profiles=UNIFORM, seed=42, jobs=1)
    two = run_simulation(spec, 6, profiles=UNIFORM, seed=42, jobs=2)
    assert _summary(one) == _summary(two)
    assert one.metrics.rows() == two.metrics.rows()
    other = run_simulation(spec, 6, profiles=UNIFORM, seed=43, jobs=1)
    assert _summary(other) != _summary(one)
    assert [c.index for c in two.children] == list(range(6))


@pytest.mark.parametrize("child_model", [None, "trial"])
def test_a_simulated_child_is_the_session_run_would_give(tmp_path: Path, child_model: str | None) -> None:
    """Child i of simulate = `nao-session run` with its seed, participant and profile (the same code),
    and with the same `--child-model`."""
    model = None
    if child_model is not None:
        model = _params_file(tmp_path / "trial.json", "trial", ["const", "profile", "action", "trial"],
                             [0.6, -0.98, 0.79, 0.6])
    spec = SimulationSpec(scenario=STORYTELLING, record=tmp_path / "sim", child_model=model)
    (tmp_path / "sim").mkdir()
    result = run_simulation(spec, 3, profiles=UNIFORM, seed=7)
    child = result.children[2]
    _, session_seed = child_seeds(7, 2)
    sim_child = ",".join(f"{k}={v}" for k, v in child.profile.items())
    done = nao_session("run", str(STORYTELLING), "--wizard", "simulated", "--clock", "virtual", "--seed",
                       str(session_seed), "--participant", "3", "--sim-child", sim_child, "--log-dir",
                       str(tmp_path / "run"), "--quiet", *(["--child-model", str(model)] if model else []))
    assert done.returncode == 0, done.stderr
    (run_log,) = (tmp_path / "run").glob("*.mcap")
    simulated = read_log(Path(child.log_path or ""))
    logged = read_log(run_log)
    assert simulated.session["sim_child"] == sim_child and simulated.session["participant"] == "3"
    assert simulated.topic("/task/instance") == logged.topic("/task/instance")
    assert [(e.topic, e.t) for e in simulated.events] == [(e.topic, e.t) for e in logged.events]
    assert logged.session.get("sim_child_model") == (str(model) if model else None)


def test_run_takes_a_child_model_only_for_a_simulated_storytelling_child(capsys: pytest.CaptureFixture[str]) -> None:
    study = str(Path(__file__).resolve().parent.parent / "runtime" / "planning" / "study.json")
    assert cli_main(["run", str(STORYTELLING), "--wizard", "web", "--child-model", study]) == 2
    assert "--child-model: is the simulated child's: use it with --wizard simulated" in capsys.readouterr().err
    assert cli_main(["run", str(SCENARIOS / "receiver_training.toml"), "--wizard", "simulated",
                     "--child-model", study]) == 2
    assert "only storytelling scenarios have a simulated child" in capsys.readouterr().err


def test_profiles_are_drawn_from_the_distribution() -> None:
    dist = parse_profiles("JATT=1:0.8,4:0.2;NAME=3")
    draws = [dist.draw(child_seeds(1, i)[0]) for i in range(400)]
    assert {d["NAME"] for d in draws} == {3}
    jatt = [d["JATT"] for d in draws]
    assert set(jatt) == {1, 4} and 0.7 < jatt.count(1) / len(jatt) < 0.9
    uniform = [UNIFORM.draw(child_seeds(2, i)[0])["NAME"] for i in range(400)]
    assert all(60 < uniform.count(level) < 140 for level in (1, 2, 3, 4))


@pytest.mark.parametrize("text, jatt, name", [
    ("uniform", (0.25,) * 4, (0.25,) * 4),
    ("JATT=2,NAME=3", (0, 1, 0, 0), (0, 0, 1, 0)),
    ("name=4", (0.25,) * 4, (0, 0, 0, 1)),
    ("JATT=1:0.25,2:0.75;NAME=uniform", (0.25, 0.75, 0, 0), (0.25,) * 4),
    ("JATT=1:0.5,2:0.5,NAME=2:0.5,4:0.5", (0.5, 0.5, 0, 0), (0, 0.5, 0, 0.5)),
])
def test_profile_distribution_syntax(text: str, jatt: tuple[float, ...], name: tuple[float, ...]) -> None:
    dist = parse_profiles(text)
    assert np.allclose(dist.weights["JATT"], jatt) and np.allclose(dist.weights["NAME"], name)


@pytest.mark.parametrize("text, message", [
    ("JATT=7", "1, 2, 3 or 4"), ("SNACK=1", "TASK=SPEC"), ("JATT=1:x", "not a number"),
    ("JATT=1:0,2:0", "add up to 0"), ("JATT=1,JATT=2", "twice"), ("JATT=1:-1", "≥ 0"), ("normal", "TASK=SPEC"),
])
def test_bad_profile_distributions(text: str, message: str) -> None:
    with pytest.raises(UserError, match=message) as caught:
        parse_profiles(text)
    assert caught.value.where == "--profiles"


# --- the command ---------------------------------------------------------------------------------

def test_simulate_command_with_modes_and_records(tmp_path: Path) -> None:
    done = nao_session("simulate", str(STORYTELLING), "--children", "4", "--seed", "3", "--jobs", "2",
                       "--modes", "therapy,explore,optimal", "--profiles", "JATT=2,NAME=3", "--record",
                       str(tmp_path), "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["sessions"] == 4 and report["seed"] == 3 and report["outcomes"] == {"finished": 4}
    assert report["true_profiles"] == {"JATT": {"2": 4}, "NAME": {"3": 4}}
    modes = {(r["mode"], r["task"]) for r in report["metrics"]}
    assert {("assess", "JATT"), ("therapy", "NAME"), ("explore", "JATT"), ("optimal", "NAME")} <= modes
    n_main = sum(r["n"] for r in report["metrics"] if r["mode"] != "assess")
    assert n_main == 4 * 8 * 2  # 8 main parts, two tasks, every session
    assert len(report["logs"]) == 4 and all(Path(p).parent == tmp_path for p in report["logs"])
    assert read_log(Path(report["logs"][0])).session["sim_child"] == "JATT=2,NAME=3"
    text = nao_session("simulate", str(STORYTELLING), "--children", "2", "--seed", "3")
    assert text.returncode == 0 and "simulated 2 sessions" in text.stdout and "within-T success %" in text.stdout


def test_optimal_plans_follow_the_assessed_profile() -> None:
    from runtime.planning import oassistme as planning

    spec = SimulationSpec(scenario=STORYTELLING, modes=("optimal",))
    result = run_simulation(spec, 3, profiles=UNIFORM, seed=9)
    params = planning.load_params(None)
    for child in result.children:
        assert child.assessed is not None
        for inst in (i for i in child.instances if i["phase"] == "main"):
            feature = child.assessed["RJA" if inst["task"] == "JATT" else "RNA"]
            expected = planning.plan(params.task(inst["task"]), min(max(feature, 1), 4), 4, params.reward).sequence
            assert inst["mode"] == "optimal" and tuple(inst["plan"]) == expected


@pytest.mark.parametrize("extra, message", [
    (["--children", "0"], "--children: must be at least 1"),
    (["--children", "many"], "--children: not an integer"),
    (["--children", "2", "--jobs", "0"], "--jobs: must be at least 1"),
    (["--children", "2", "--seed", "-1"], "--seed"),
    (["--children", "2", "--modes", "assess"], "--modes"),
    (["--children", "2", "--profiles", "JATT=9"], "--profiles"),
    (["--children", "2", "--params", "/nonexistent.json", "--modes", "optimal"], "parameter file not found"),
    (["--children", "2", "--profiles", ""], "--profiles: is empty"),
    (["--children", "2", "--profiles", "JATT=1:0.5,1:0.5"], "--profiles: JATT: level 1 is given twice"),
    (["--children", "2", "--record", ""], "--record: is empty"),
    (["--children", "2", "--record", "/sys/kernel"], "/sys/kernel: --record: cannot write into it"),
    (["--children", "2", "--csv", "/nonexistent/metrics.csv"], "--csv: its folder /nonexistent does not exist"),
    (["--children", "2", "--csv", "/tmp"], "/tmp: --csv: is a folder"),
    (["--children", "2", "--csv", "x" * 300], "--csv: cannot write: File name too long"),
    (["--children", "2", "--csv", str(STORYTELLING)], "--csv: is one of this run's own input files"),
    (["--children", "2", "--child-model", "x" * 300], "--child-model: file not found"),
    (["--children", "2", "--cluster", "tls://127.0.0.1:8786"], "--cluster: tls:// schedulers need certificates"),
    (["--children", "2", "--cluster", "tcp://127.0.0.1:99999"], "--cluster: port 99999 is not a TCP port"),
])
def test_bad_simulate_options_are_user_errors(extra: list[str], message: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["simulate", str(STORYTELLING), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_simulate_refuses_what_it_cannot_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["simulate", str(tmp_path / "none.toml"), "--children", "1"]) == 2
    assert "file not found" in capsys.readouterr().err
    assert cli_main(["simulate", str(SCENARIOS / "receiver_training.toml"), "--children", "1"]) == 2
    assert "storytelling" in capsys.readouterr().err
    no_basic = tmp_path / "params.json"
    no_basic.write_text(json.dumps({"tasks": {t: {"costs": [1, 2, 3, 4], "models": {"trial": {
        "predictors": ["const", "profile", "action", "trial"], "weights": [1, -1, 0.5, 0]}}} for t in ("JATT", "NAME")}}))
    assert cli_main(["simulate", str(STORYTELLING), "--children", "1", "--modes", "optimal",
                     "--params", str(no_basic)]) == 2
    assert "no model 'basic'" in capsys.readouterr().err
    assert cli_main(["simulate", "/proc/self/mem", "--children", "1"]) == 2  # a file even root cannot read
    assert "cannot read" in capsys.readouterr().err
    assert cli_main(["simulate", "x" * 300, "--children", "1"]) == 2  # a name no file system takes
    assert "file not found" in capsys.readouterr().err
    never_made = tmp_path / "logs" / "of" / "a" / "run"
    assert cli_main(["simulate", str(tmp_path / "none.toml"), "--children", "1", "--record", str(never_made)]) == 2
    assert "file not found" in capsys.readouterr().err and not (tmp_path / "logs").exists()  # nothing made first
    dangling = tmp_path / "out.csv"
    dangling.symlink_to(tmp_path / "gone" / "out.csv")
    assert cli_main(["simulate", str(STORYTELLING), "--children", "1", "--csv", str(dangling)]) == 2
    assert "--csv: cannot write: No such file or directory" in capsys.readouterr().err


def _params_file(path: Path, model: str, predictors: list[str], weights: list[float]) -> Path:
    path.write_text(json.dumps({"tasks": {t: {"costs": [1, 2, 3, 4], "models": {model: {
        "predictors": predictors, "weights": weights}}} for t in ("JATT", "NAME")}}), encoding="utf-8")
    return path


@pytest.mark.parametrize("modes, weights", [("optimal", [-1000.0, 0.0, 0.0]), ("adaptive", [-1000.0, 0.0, 0.0]),
                                             ("optimal", [-740.0, 0.0, 0.0])])  # p = 0; p so small c / p overflows
def test_weights_no_plan_can_be_made_with_are_refused_before_any_session(modes: str, weights: list[float],
                                                                        tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    hopeless = _params_file(tmp_path / "p0.json", "basic", ["const", "profile", "action"], weights)
    assert cli_main(["simulate", str(STORYTELLING), "--children", "2", "--modes", modes,
                     "--params", str(hopeless)]) == 2
    err = capsys.readouterr().err
    assert f"{hopeless}: cannot plan with these weights" in err and "Traceback" not in err


def test_mode_adaptive_learns_with_extreme_weights_without_failing(tmp_path: Path) -> None:
    """Weights that make every p exactly 1 (or a posterior's predictive round past 1, or to 0):
    the robot's belief stays a probability and every session finishes (they all failed before)."""
    certain = _params_file(tmp_path / "certain.json", "basic", ["const", "profile", "action"], [800.0, 0.0, 0.0])
    spec = SimulationSpec(scenario=SCENARIOS / "planning_study.toml", modes=("adaptive",), params=certain)
    assert run_simulation(spec, 6, profiles=UNIFORM, seed=1).outcomes() == {"finished": 6}


def test_a_child_model_the_simulated_child_cannot_compute_is_refused(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    colour = _params_file(tmp_path / "colour.json", "trial", ["const", "profile", "action", "colour"], [1, 1, 1, 1])
    assert cli_main(["simulate", str(STORYTELLING), "--children", "2", "--child-model", str(colour)]) == 2
    err = capsys.readouterr().err
    assert "tasks.JATT.models.trial.predictors: history predictor(s) colour unknown" in err


def test_a_child_who_can_never_succeed_gives_no_warning_and_no_success() -> None:
    from runtime.provider.simulated_child import logistic

    assert logistic([-1e6, 0.0, 0.0], 1, 1) == 0.0  # exp would overflow: the probability is 0, not an error
    assert logistic([0.0, 0.0, 0.0], 1, 1) == 0.5


# --- the virtual-time loop's fast path ---------------------------------------------------------

def _events_of_a_session(debug: bool) -> list[tuple[str, float, Any]]:
    options = SessionOptions(program=load_scenario(STORYTELLING), wizard="simulated", clock="virtual", record=False, console=False, seed=11, sim_child={"JATT": 3, "NAME": 2})
    events: list[tuple[str, float, Any]] = []

    def watch(parts: Any, runner: Any) -> None:
        parts.bus.subscribe(type("Tap", (), {"on_event": lambda self, e: events.append((e.topic, e.t, e.data))})())

    options.on_start = watch
    loop = VirtualTimeLoop()
    loop.set_debug(debug)
    loop.slow_callback_duration = 60.0  # debug mode: do not warn about a busy machine
    try:
        asyncio.set_event_loop(loop)
        loop.run_until_complete(run_session(options))
    finally:
        asyncio.set_event_loop(None)
        loop.close()
    return events


def test_lean_loop_gives_exactly_the_events_of_asyncios_own_loop() -> None:
    """Debug mode runs asyncio's own _run_once; the fast path must not change a single event or time."""
    fast, reference = _events_of_a_session(False), _events_of_a_session(True)
    assert len(fast) > 500
    assert fast == reference


def test_virtual_loop_sees_socket_data_before_jumping_ahead() -> None:
    loop = VirtualTimeLoop()
    reader, writer = socket.socketpair()
    seen: list[float] = []
    try:
        loop.add_reader(reader.fileno(), lambda: (reader.recv(10), seen.append(loop.time())))

        async def main() -> float:
            writer.send(b"x")
            await asyncio.sleep(50.0)
            return loop.time()

        assert loop.run_until_complete(main()) == pytest.approx(50.0)
        assert seen == [0.0]  # handled at the instant it arrived, not after the jump
    finally:
        loop.remove_reader(reader.fileno())
        reader.close()
        writer.close()
        loop.close()


def test_virtual_loop_wakes_for_another_thread_when_idle() -> None:
    loop = VirtualTimeLoop()
    try:
        future = loop.create_future()
        thread = threading.Timer(0.1, lambda: loop.call_soon_threadsafe(future.set_result, "woken"))
        thread.start()
        assert loop.run_until_complete(asyncio.wait_for(future, None)) == "woken"
        thread.join()
    finally:
        loop.close()


def test_virtual_loop_orders_callbacks_and_timers_like_asyncio() -> None:
    def order(debug: bool) -> list[tuple[str, float]]:
        loop = VirtualTimeLoop()
        loop.set_debug(debug)
        out: list[tuple[str, float]] = []
        try:
            for i, delay in enumerate((3.0, 1.0, 2.0, 1.0, 0.0)):
                loop.call_later(delay, lambda i=i: out.append((f"timer{i}", loop.time())))
            cancelled = loop.call_later(1.5, lambda: out.append(("cancelled", loop.time())))
            cancelled.cancel()
            for i in range(3):
                loop.call_soon(lambda i=i: out.append((f"soon{i}", loop.time())))
            loop.call_at(4.0, loop.stop)
            loop.run_forever()
        finally:
            loop.close()
        return out

    fast = order(False)
    assert [name for name, _ in fast] == ["soon0", "soon1", "soon2", "timer4", "timer1", "timer3", "timer2", "timer0"]
    assert [t for _, t in fast] == [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 3.0]
    assert fast == order(True)


def test_a_failing_callback_is_reported_and_the_virtual_loop_goes_on() -> None:
    """The fast path runs callbacks itself (Handle._run inlined): a callback that raises reaches
    the loop's exception handler with asyncio's message and the exception, exactly as in debug
    mode, and the callbacks after it still run."""

    def run(debug: bool) -> tuple[list[str], list[dict[str, object]]]:
        loop = VirtualTimeLoop()
        loop.set_debug(debug)
        seen: list[str] = []
        reports: list[dict[str, object]] = []
        loop.set_exception_handler(lambda _loop, context: reports.append(context))

        def broken() -> None:
            raise ValueError("broken callback")

        try:
            loop.call_soon(broken)
            loop.call_soon(lambda: seen.append("after"))
            loop.call_later(1.0, loop.stop)
            loop.run_forever()
        finally:
            loop.close()
        return seen, reports

    for debug in (False, True):
        seen, reports = run(debug)
        assert seen == ["after"]
        assert len(reports) == 1
        assert isinstance(reports[0]["exception"], ValueError)
        assert str(reports[0]["message"]).startswith("Exception in callback")
        assert "broken" in str(reports[0]["message"])


def test_timers_due_at_the_same_instant_run_in_the_order_they_were_set() -> None:
    loop = VirtualTimeLoop()
    out: list[int] = []
    try:
        for i in range(40):  # the heap's shape after these would reorder equal timers in asyncio's loop
            loop.call_later(float(i % 7), lambda: None)
        for i in range(20):
            loop.call_later(5.0, out.append, i)
        loop.call_later(6.5, loop.stop)
        loop.run_forever()
    finally:
        loop.close()
    assert out == list(range(20))


def test_a_sleep_is_skipped_only_when_nothing_could_happen_meanwhile() -> None:
    loop = VirtualTimeLoop()
    try:

        async def main() -> list[tuple[bool, float]]:
            seen = [(loop.skip_ahead(2.0), loop.time())]  # alone: time jumps by 2 s at once
            timer = loop.call_later(1.0, lambda: None)
            seen.append((loop.skip_ahead(2.0), loop.time()))  # a timer falls due first: no
            seen.append((loop.skip_ahead(1.0), loop.time()))  # ... or at the same instant: no
            timer.cancel()
            seen.append((loop.skip_ahead(1.0), loop.time()))  # cancelled: it no longer counts
            loop.call_soon(lambda: None)
            seen.append((loop.skip_ahead(1.0), loop.time()))  # a callback is ready: no
            await asyncio.sleep(0)
            await clock_sleep(0.5)
            seen.append((True, loop.time()))
            return seen

        assert loop.run_until_complete(main()) == [
            (True, 2.0), (False, 2.0), (False, 2.0), (True, 3.0), (False, 3.0), (True, 3.5)
        ]
    finally:
        loop.close()
