"""The study's metrics (table 2.2), `report` and `fit` on real MCAP logs of simulated sessions."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from conftest import SCENARIOS, nao_session, nao_session_here
from runtime.planning import oassistme as planning
from runtime.cli.main import main as cli_main
from runtime.core.errors import UserError
from runtime.core.events import PROFILE, TASK_INSTANCE, TASK_TRIAL, Event
from runtime.analysis.metrics import (Z95, MetricsTable, Objective, compute_metrics, format_table,
                                      paired_cost_difference)
from runtime.log.reader import LogContents, read_log
from runtime.analysis.fit_logs import fit_logs, fit_rows
from runtime.cli.report_commands import simulated_profile
from runtime.log.inspection import read_logs
from runtime.provider.simulated_child import study_weights
from runtime.sim.batch import SimulationSpec, parse_profiles, run_simulation

STORYTELLING = SCENARIOS / "storytelling.toml"
COSTS = {t: planning.load_params(None).task(t).costs for t in ("JATT", "NAME")}


def instance(task: str, mode: str, executed: list[int], success_trial: int | None, *, plan: list[int] | None = None,
             **extra: object) -> dict[str, object]:
    return {"task": task, "phase": "main", "index": 1, "mode": mode, "screen": "left",
            "plan": plan or executed + [4] * (4 - len(executed)), "executed": executed,
            "success_trial": success_trial,
            "success_level": executed[success_trial - 1] if success_trial else None, **extra}


HAND = [
    instance("JATT", "therapy", [2], 1),
    instance("JATT", "therapy", [2, 2, 3], 3),
    instance("JATT", "therapy", [2, 2, 3, 3], None),
    instance("JATT", "therapy", [2, 2], 2, skipped=True),  # skipped: not counted
    instance("NAME", "explore", [4, 1], 2),
    instance("NAME", "explore", [1, 3, 2, 4], None),
    instance("JATT", "assess", [1, 2], 2),
]


# --- metrics by hand ---------------------------------------------------------------------------

def test_metrics_of_hand_computed_instances() -> None:
    rows = {(r.mode, r.task): r for r in compute_metrics(HAND)}
    assert list(rows) == [("assess", "JATT"), ("therapy", "JATT"), ("explore", "NAME")]  # the study's order
    therapy = rows[("therapy", "JATT")]
    assert (therapy.n, therapy.successes) == (3, 2)
    assert therapy.within_T_pct == pytest.approx(200 / 3)
    assert therapy.within_2_pct == pytest.approx(100 / 3)
    assert therapy.mean_trials == pytest.approx((1 + 3 + 4) / 3)
    assert therapy.mean_success_level == pytest.approx((2 + 3) / 2)
    assert therapy.horizon == "4"
    explore = rows[("explore", "NAME")]
    assert (explore.within_T_pct, explore.within_2_pct, explore.mean_trials, explore.mean_success_level) == \
        (50.0, 50.0, 3.0, 1.0)
    assess = rows[("assess", "JATT")]
    assert (assess.within_T_pct, assess.within_2_pct, assess.mean_success_level) == (100.0, 100.0, 2.0)


def test_within_T_is_the_full_sequence_whatever_the_horizon() -> None:
    six = [instance("NAME", "explore", [1, 1, 1, 1, 1, 2], 6, plan=[1, 1, 1, 1, 1, 2]),
           instance("NAME", "explore", [1, 1, 1], None, plan=[1, 1, 1])]
    (row,) = compute_metrics(six)
    assert (row.within_T_pct, row.within_2_pct, row.horizon) == (50.0, 0.0, "3-6")


def test_no_success_leaves_the_level_undefined_and_the_table_says_so() -> None:
    (row,) = compute_metrics([instance("NAME", "therapy", [3, 3, 4, 4], None)])
    assert (row.successes, row.within_T_pct, row.mean_success_level) == (0, 0.0, None)
    text = "\n".join(format_table([row]))
    assert "—" in text and "average successful level" in text
    assert format_table([]) == ["no task instances"]


def test_merged_tables_equal_one_table_of_everything() -> None:
    children = [HAND[:2], HAND[2:4], HAND[4:]]  # add_all: one child's instances
    left = MetricsTable().add_all(children[0])
    right = MetricsTable().add_all(children[1]).add_all(children[2])
    whole = MetricsTable()
    for child in children:
        whole.add_all(child)
    assert left.merge(right).rows(OBJECTIVE) == whole.rows(OBJECTIVE)
    assert [(r.n, r.successes) for r in whole.rows()] == [(r.n, r.successes) for r in compute_metrics(HAND)]


# --- confidence intervals and the expected cost (child as the unit) ------------------------------

OBJECTIVE = Objective(COSTS, planning.load_params(None).reward)


def test_a_two_child_case_by_hand() -> None:
    """Child A: two JATT instances, both successes; child B: one failure of four level-1 actions.
    within-T = 2/3; each child's influence (y_i − r·n_i)/n̄ is ±(2/3)/1.5 = ±4/9, so
    se² = 2·(4/9)² / (2·1) and the CI's half-width is 1.96 · 4/9 (× 100 %)."""
    a = [instance("JATT", "therapy", [2], 1), instance("JATT", "therapy", [2, 2, 3], 3)]
    b = [instance("JATT", "therapy", [1, 1, 1, 1], None)]
    (row,) = MetricsTable().add_all(a).add_all(b).rows(OBJECTIVE)
    assert (row.children, row.n, row.within_T_pct) == (2, 3, pytest.approx(200 / 3))
    assert row.within_T_ci == pytest.approx(100 * Z95 * 4 / 9)
    c1, c2, c3, _ = COSTS["JATT"]
    r = OBJECTIVE.reward
    cost_a, cost_b = (c2 - r) + (2 * c2 + c3 - r), 4 * c1  # Σ c(a_t) − R·[success], per child
    mean = (cost_a + cost_b) / 3
    influence = [(cost_a - mean * 2) / 1.5, (cost_b - mean * 1) / 1.5]
    assert row.expected_cost == pytest.approx(mean)
    assert row.expected_cost_ci == pytest.approx(Z95 * math.sqrt(sum(x * x for x in influence) / 2))
    assert row.mean_success_level == pytest.approx((2 + 3) / 2)
    (alone,) = MetricsTable().add_all(a).rows(OBJECTIVE)
    assert alone.within_T_ci is None and alone.expected_cost_ci is None  # one child: no interval


def _by_hand(children: list[list[dict[str, object]]], mode: str, task: str) -> dict[str, tuple[float, float]]:
    """Each metric's ratio estimate and CI half-width from per-child sums, as
    scripts/planning_study.py computes them (numpy, influence functions): an independent path."""
    import numpy as np

    costs, reward = COSTS[task], OBJECTIVE.reward
    mine = [[i for i in child if i["mode"] == mode and i["task"] == task and not i.get("skipped")]
            for child in children]
    n = np.array([len(c) for c in mine], dtype=float)
    succ = np.array([sum(i["success_trial"] is not None for i in c) for c in mine], dtype=float)
    sums = {
        "cost": (np.array([sum(sum(costs[lv - 1] for lv in i["executed"]) - (reward if i["success_trial"] else 0)
                               for i in c) for c in mine]), n),
        "within_T": (100 * succ, n),
        "within_2": (100 * np.array([sum((i["success_trial"] or 9) <= 2 for i in c) for c in mine], dtype=float), n),
        "trials": (np.array([sum(len(i["executed"]) for i in c) for c in mine], dtype=float), n),
        "level": (np.array([sum(i["success_level"] or 0 for i in c) for c in mine], dtype=float), succ),
    }
    out = {}
    for name, (y, d) in sums.items():
        r = y.sum() / d.sum()
        influence = (y - r * d) / (d.sum() / len(d))
        out[name] = (float(r), Z95 * math.sqrt(float((influence ** 2).sum()) / (len(d) * (len(d) - 1))))
    return out


def _random_children(seed: int, m: int) -> list[list[dict[str, object]]]:
    import random

    rng = random.Random(seed)
    children = []
    for _ in range(m):
        child = []
        for mode in ("optimal", "adaptive"):
            for _ in range(rng.randint(1, 8)):
                executed = [rng.randint(1, 4) for _ in range(rng.randint(1, 4))]
                ok = rng.random() < 0.7
                child.append(instance("NAME", mode, executed, len(executed) if ok else None))
        children.append(child)
    return children


def test_intervals_and_cost_equal_an_independent_per_child_computation() -> None:
    children = _random_children(16, 40)
    table = MetricsTable(per_child=True)
    for index, child in enumerate(children):
        table.add_all(child, child=index)
    rows = {r.mode: r for r in table.rows(OBJECTIVE)}
    for mode in ("optimal", "adaptive"):
        hand, row = _by_hand(children, mode, "NAME"), rows[mode]
        assert row.children == 40
        for name, value, ci in [("cost", row.expected_cost, row.expected_cost_ci),
                                ("within_T", row.within_T_pct, row.within_T_ci),
                                ("within_2", row.within_2_pct, row.within_2_ci),
                                ("trials", row.mean_trials, row.mean_trials_ci),
                                ("level", row.mean_success_level, row.mean_success_level_ci)]:
            assert (value, ci) == (pytest.approx(hand[name][0], rel=1e-12), pytest.approx(hand[name][1], rel=1e-9)), name
    # the paired Δ: each child's influence on adaptive's cost minus that on optimal's
    import numpy as np

    def influence(mode: str) -> tuple[float, np.ndarray]:
        mine = [[i for i in c if i["mode"] == mode] for c in children]
        y = np.array([sum(sum(COSTS["NAME"][lv - 1] for lv in i["executed"]) - (OBJECTIVE.reward if i["success_trial"]
                                                                                  else 0) for i in c) for c in mine])
        n = np.array([len(c) for c in mine], dtype=float)
        r = y.sum() / n.sum()
        return float(r), (y - r * n) / n.mean()

    (ra, ia), (rb, ib) = influence("adaptive"), influence("optimal")
    paired = paired_cost_difference(table.per_child(("adaptive", "NAME")), table.per_child(("optimal", "NAME")),
                                    "NAME", OBJECTIVE)
    assert paired.children == 40
    assert paired.difference == pytest.approx(ra - rb, rel=1e-12)
    assert paired.ci == pytest.approx(Z95 * math.sqrt(float(((ia - ib) ** 2).sum()) / (40 * 39)), rel=1e-9)


def test_any_merge_order_gives_exactly_the_same_rows() -> None:
    children = _random_children(3, 30)
    whole = MetricsTable(per_child=True)
    for index, child in enumerate(children):
        whole.add_all(child, child=index)
    parts = [MetricsTable(per_child=True) for _ in range(3)]
    for index, child in enumerate(children):
        parts[index % 3].add_all(child, child=index)
    merged = MetricsTable().merge(parts[2]).merge(parts[0]).merge(parts[1])
    assert merged.rows(OBJECTIVE) == whole.rows(OBJECTIVE)  # exact: integer sums
    assert merged.per_child(("adaptive", "NAME")) == whole.per_child(("adaptive", "NAME"))


# --- fit rows: the history predictors of SPEC §4 -----------------------------------------------

def _log(events: list[Event], metadata: dict[str, str] | None = None) -> LogContents:
    return LogContents(path=Path("hand.mcap"), events=events, metadata={"session": metadata or {}})


def _trial(index: int, trial: int, level: int, outcome: str, mode: str | None = "explore",
           task: str = "JATT") -> Event:
    data = {"task": task, "phase": "main", "index": index, "trial": trial, "level": level, "outcome": outcome,
            "t_start": 0.0, "t_end": 1.0}
    if mode is not None:
        data["mode"] = mode
    return Event(TASK_TRIAL, float(index * 10 + trial), data)


def test_fit_rows_count_history_within_the_instance_and_skip_aborted_trials() -> None:
    events = [Event(PROFILE, 0.0, {"RJA": 3, "RNA": 2, "samples": {}, "assessed": True}),
              _trial(1, 1, 2, "timeout"), _trial(1, 2, 3, "aborted"), _trial(1, 2, 3, "timeout"),
              _trial(1, 3, 2, "success"),
              _trial(2, 1, 4, "timeout", mode=None),  # no mode in the trial: the instance's mode counts
              _trial(3, 1, 1, "timeout", mode="therapy"),
              Event(TASK_INSTANCE, 99.0, instance("JATT", "explore", [4], None) | {"index": 2})]
    rows = fit_rows(_log(events), modes=["explore"], costs=COSTS)
    c = COSTS["JATT"]
    assert [(r["level"], r["trial"], r["cost_before"], r["repetitions_before"], r["success"]) for r in rows] == [
        (2, 0, 0.0, 0, False), (3, 1, c[1], 0, False), (2, 2, c[1] + c[2], 1, True), (4, 0, 0.0, 0, False)]
    assert {r["profile"] for r in rows} == {3}  # RJA for JATT


def test_fit_rows_need_a_profile() -> None:
    trial = _trial(1, 1, 2, "success")
    unassessed = Event(PROFILE, 0.0, {"RJA": 0, "RNA": 0, "samples": {}, "assessed": False})
    assert fit_rows(_log([unassessed, trial]), modes=["explore"], costs=COSTS) == []
    simulated = fit_rows(_log([unassessed, trial], {"sim_child": "JATT=4,NAME=1"}), modes=["explore"], costs=COSTS,
                         profile=simulated_profile)
    assert simulated[0]["profile"] == 4


# --- on real logs ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """120 recorded simulated sessions, children's profiles uniform over 1-4 (known weights: study basic)."""
    out = tmp_path_factory.mktemp("simulated")
    spec = SimulationSpec(scenario=STORYTELLING.resolve(), record=out)
    result = run_simulation(spec, 120, profiles=parse_profiles("uniform"), seed=2024, jobs=2)
    assert result.outcomes() == {"finished": 120}
    return sorted(out.glob("*.mcap"))


def test_fit_rows_agree_with_the_instances_of_a_real_log(logs: list[Path]) -> None:
    log = read_log(logs[0])
    rows = fit_rows(log, modes=["assess", "therapy", "explore"], costs=COSTS)
    expected = []
    for inst in log.topic(TASK_INSTANCE):
        done = inst["executed"]
        for t, level in enumerate(done):
            expected.append((inst["task"], level, t, sum(COSTS[inst["task"]][a - 1] for a in done[:t]),
                             done[:t].count(level), inst["success_trial"] == t + 1))
    key = lambda r: (r[0], r[2])  # noqa: E731
    got = [(r["task"], r["level"], r["trial"], r["cost_before"], r["repetitions_before"], r["success"]) for r in rows]
    assert sorted(got, key=key) == sorted(expected, key=key)


def test_fit_recovers_the_weights_the_children_were_simulated_with(logs: list[Path]) -> None:
    contents = read_logs(logs)
    truth = study_weights("basic")
    fits = fit_logs(contents, models=["basic", "trial"], modes=["assess", "therapy", "explore"],
                    profile=simulated_profile)
    for task in ("JATT", "NAME"):
        basic = fits[task]["basic"]
        assert basic.converged and basic.n > 1500
        for w, se, true in zip(basic.weights, basic.standard_errors, truth[task]):
            assert abs(w - true) < 3.5 * se, (task, basic.weights, truth[task])
        assert basic.p_values[1] < 1e-6 and basic.p_values[2] < 1e-6  # profile and level matter
        trial = fits[task]["trial"]  # the simulated child has no history effect
        assert abs(trial.weights[3]) < 3.5 * trial.standard_errors[3]
        assert trial.deviance <= basic.deviance + 1e-6  # a nested model never fits worse


def test_fit_command_writes_a_parameter_file_plan_and_scenarios_accept(logs: list[Path], tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "fitted.json"
    code = cli_main(["fit", *map(str, logs[:40]), "--modes", "assess,therapy,explore", "--model", "basic,repetition",
                     "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert "JATT  basic" in text and "NAME  repetition" in text and "residual deviance" in text
    params = planning.load_params(out)
    assert set(params.tasks) == {"JATT", "NAME"}
    assert params.task("NAME").costs == COSTS["NAME"]
    model = params.task("JATT").model("repetition")
    assert model.predictors == ("const", "profile", "action", "repetitions") and model.standard_errors
    assert cli_main(["plan", "--task", "NAME", "--profile", "3", "--params", str(out), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert len(plan["sequence"]) == 4
    scenario = tmp_path / "optimal.toml"
    scenario.write_text(STORYTELLING.read_text().replace('story = "../stories', f'story = "{SCENARIOS}/../stories')
                        .replace('modes = ["therapy", "explore"]', f'modes = ["optimal"]\nparams = "{out}"'))
    result = run_simulation(SimulationSpec(scenario=scenario), 2, profiles=parse_profiles("uniform"), seed=1)
    modes = {inst["mode"] for c in result.children for inst in c.instances if inst["phase"] == "main"}
    assert modes == {"optimal"} and result.outcomes() == {"finished": 2}


def test_fit_by_default_uses_explore_trials_and_the_assessed_profile(logs: list[Path],
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["fit", *map(str, logs[:30])]) == 0
    text = capsys.readouterr().out
    assert "modes explore, assessed profiles" in text
    n_explore = sum(1 for p in logs[:30] for t in read_log(p).topic(TASK_TRIAL)
                    if t.get("mode") == "explore" and t["task"] == "JATT" and t["outcome"] != "aborted")
    assert f"JATT  basic: n = {n_explore} trials" in text


def test_report_table_json_and_csv(logs: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    some = [str(p) for p in logs[:10]]
    assert cli_main(["report", *some]) == 0
    text = capsys.readouterr().out
    assert "within-T success %" in text and "within-2 success %" in text and "explore" in text
    assert cli_main(["report", *some, "--json"]) == 0
    document = json.loads(capsys.readouterr().out)
    rows = {(r["mode"], r["task"]): r for r in document["metrics"]}
    instances = [i for p in logs[:10] for i in read_log(p).topic(TASK_INSTANCE)]
    assert rows[("assess", "NAME")]["n"] == sum(1 for i in instances if i["mode"] == "assess" and i["task"] == "NAME")
    explore = [i for i in instances if i["mode"] == "explore" and i["task"] == "JATT"]
    assert rows[("explore", "JATT")]["mean_trials"] == pytest.approx(sum(len(i["executed"]) for i in explore)
                                                                     / len(explore))
    target = tmp_path / "metrics.csv"
    assert cli_main(["report", *some, "--csv", str(target)]) == 0
    with target.open() as handle:
        table = list(csv.DictReader(handle))
    assert [(r["mode"], r["task"]) for r in table] == list(rows)
    assert math.isclose(float(table[0]["within_T_pct"]), document["metrics"][0]["within_T_pct"])


def test_report_reads_a_damaged_log_and_says_so(logs: list[Path], tmp_path: Path) -> None:
    damaged = tmp_path / "cut.mcap"
    data = logs[0].read_bytes()
    damaged.write_bytes(data[: int(len(data) * 0.8)])
    done = nao_session_here("report", str(damaged), "--json")
    assert done.returncode == 0, done.stderr
    assert "damaged" in done.stderr and "cut.mcap" in done.stderr
    assert json.loads(done.stdout)["metrics"]  # the intact part still counts


def test_each_session_counts_once_whatever_copies_are_given(logs: list[Path], tmp_path: Path) -> None:
    """Issue 20, bug 4: `recover` leaves X.recovered.mcap next to X.mcap, so `report logs/*.mcap`
    counted one session twice (and `fit LOG LOG` too). By session_id, the complete copy is kept."""
    damaged = tmp_path / "session.mcap"
    data = logs[0].read_bytes()
    damaged.write_bytes(data[: int(len(data) * 0.8)])
    assert nao_session_here("recover", str(damaged)).returncode == 0
    recovered = tmp_path / "session.recovered.mcap"
    instances = len(read_log(logs[0]).topic(TASK_INSTANCE))
    alone = json.loads(nao_session_here("report", str(logs[0]), str(logs[1]), "--json").stdout)
    done = nao_session_here("report", str(damaged), str(recovered), str(logs[0]), str(logs[0]), str(logs[1]),
                            "--json")
    assert done.returncode == 0, done.stderr
    document = json.loads(done.stdout)
    assert document["metrics"] == alone["metrics"]            # two sessions, each counted once
    assert document["logs"] == [str(logs[0]), str(logs[1])]   # the complete copy of the first one
    skipped = [line for line in done.stderr.splitlines() if "skipped" in line]
    assert len(skipped) == 3 and all(f"counted once, from {logs[0]}" in line for line in skipped)
    assert {line.split(" is another copy")[0].removeprefix("nao-session: warning: ") for line in skipped} == \
        {str(damaged), str(recovered), str(logs[0])}
    assert sum(r["n"] for r in document["metrics"]) == instances + len(read_log(logs[1]).topic(TASK_INSTANCE))
    some = [str(p) for p in logs[:30]]
    once = nao_session_here("fit", *some, "--out", str(tmp_path / "once.json"))
    twice = nao_session_here("fit", *some, str(logs[0]), "--out", str(tmp_path / "twice.json"))
    assert once.returncode == 0 and twice.returncode == 0, twice.stderr
    assert f"{logs[0]} is another copy" in twice.stderr
    fit_once, fit_twice = (json.loads((tmp_path / name).read_text()) for name in ("once.json", "twice.json"))
    assert fit_once["tasks"] == fit_twice["tasks"] and "30 log(s)" in fit_twice["source"]


def test_report_shows_trainee_confusion_matrices(tmp_path: Path) -> None:
    run = nao_session("run", str(SCENARIOS / "receiver_training.toml"), "--wizard", "simulated", "--clock", "virtual",
                      "--seed", "5", "--log-dir", str(tmp_path), "--quiet")
    assert run.returncode == 0, run.stderr
    (log,) = tmp_path.glob("*.mcap")
    done = nao_session_here("report", str(log))
    assert done.returncode == 0, done.stderr
    assert "no task instances" in done.stdout
    assert "confusion matrices" in done.stdout and "training:" in done.stdout
    as_json = json.loads(nao_session_here("report", str(log), "--json").stdout)
    (training,) = as_json["training"].values()
    assert set(training["confusion"]) == {"RNA", "RJA", "LANG", "PNT"}
    # issue 20: --csv wrote 0 rows for a receiver log; the codings and the matrices go next to it
    as_csv = nao_session_here("report", str(log), "--csv", str(tmp_path / "m.csv"))
    assert as_csv.returncode == 0, as_csv.stderr
    codings = list(csv.DictReader((tmp_path / "m.codings.csv").open(encoding="utf-8")))
    logged = [e for e in read_log(log).topic("/training") if e["kind"] == "coding"]
    assert len(codings) == len(logged) > 0
    assert [(int(c["customisation"]), c["feature"], int(c["expected"]), int(c["coded"])) for c in codings] == \
        [(c["customisation"], c["feature"], c["expected"], c["coded"]) for c in logged]
    cells = list(csv.DictReader((tmp_path / "m.confusion.csv").open(encoding="utf-8")))
    assert len(cells) == 4 * 16  # every cell of the four 4x4 matrices, zeros included
    for feature, matrix in training["confusion"].items():
        for row, values in enumerate(matrix):
            for column, count in enumerate(values):
                assert {"feature": feature, "configured": str(row), "coded": str(column), "count": str(count)}.items() \
                    <= next(c for c in cells if (c["feature"], c["configured"], c["coded"]) ==
                            (feature, str(row), str(column))).items()
    assert f"trainee codings) to {tmp_path / 'm.codings.csv'}" in as_csv.stdout


# --- mistakes: one clear line, exit 2 ------------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["report", "/nonexistent/x.mcap"], "no such log file"),
    (["fit", "/nonexistent/x.mcap"], "no such log file"),
    (["report", str(STORYTELLING)], "not a readable MCAP"),
    (["report", str(SCENARIOS)], "is a directory"),
])
def test_bad_logs_are_user_errors(args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.mark.parametrize("extra, message", [
    (["--model", "quadratic"], "--model"),
    (["--modes", "explore,relax"], "--modes"),
    (["--modes", "optimal"], "no usable trials"),
])
def test_bad_fit_options_are_user_errors(logs: list[Path], extra: list[str], message: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["fit", str(logs[0]), *extra]) == 2
    assert message in capsys.readouterr().err


def test_a_fit_failing_after_the_mode_filter_says_what_the_filter_kept() -> None:
    profile = Event(PROFILE, 0.0, {"RJA": 2, "RNA": 2, "samples": {}, "assessed": True})
    explore = [_trial(i, 1, 1 + i % 4, "success") for i in range(1, 6)]
    therapy = [_trial(i, t, t, "timeout" if t < 3 else "success", mode="therapy") for i in range(6, 9) for t in (1, 2, 3)]
    log = _log([profile, *explore, *therapy])
    with pytest.raises(UserError) as info:
        fit_logs([log], models=["basic"], modes=["explore"])
    problem = info.value.problem
    assert problem.startswith("JATT, model basic: every trial is a success")
    assert "--modes explore kept 5 of 14 answered JATT trials (explore 5, therapy 9); try --modes explore,therapy" in problem
    with pytest.raises(UserError, match="--modes optimal kept 0 of 14 answered trials .*try --modes optimal,therapy,explore"):
        fit_logs([log], models=["basic"], modes=["optimal"])


def test_too_few_trials_and_unwritable_outputs_are_user_errors(logs: list[Path], tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    few = _log([Event(PROFILE, 0.0, {"RJA": 2, "RNA": 2, "samples": {}, "assessed": True}),
                _trial(1, 1, 2, "timeout"), _trial(1, 2, 3, "success")])
    with pytest.raises(UserError, match="JATT, model basic: 2 trials are too few"):
        fit_logs([few], models=["basic"], modes=["explore"])
    assert cli_main(["fit", *map(str, logs[:20]), "--out", str(tmp_path / "missing" / "p.json")]) == 2
    assert "cannot write" in capsys.readouterr().err
    assert cli_main(["report", str(logs[0]), "--csv", str(tmp_path / "missing" / "m.csv")]) == 2
    assert "cannot write" in capsys.readouterr().err
    done = nao_session_here("report", str(logs[0]), "--json", "--csv", "x.csv")
    assert done.returncode == 2 and "not allowed with" in done.stderr
