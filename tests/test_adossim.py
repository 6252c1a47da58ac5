"""ADOS-Sim itself (thesis §4.4, fig. 4.8): descriptors → total → DB-MMS vector → GBS per task.

End to end with fixed seeds through the real pipeline and the real command line; the behaviour
database's load-time check against brute force; GBS's tie-break against the enumerated maximum
cliques; the page's server (Host/Origin rules) over real loopback sockets. The page in Chromium is
in tests/test_adossim_page.py.
"""
from __future__ import annotations

import asyncio
import itertools
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.adossim import ados_items as ados
from runtime.adossim import dbmms
from runtime.adossim.gbs import channels_compatible, compatibility_graph, gbs, maximum_cliques
from runtime.adossim.simulator import (BehaviourDatabase, Behaviour, Simulator, Task, default_behaviours_path,
                                       default_model_path, load_behaviour_database, load_tasks,
                                       uncovered_vectors)
from runtime.core.errors import UserError
from tests.conftest import REPO, nao_session, nao_session_here

TABLE_4_1 = [
    ("Free Play", "PLAY"), ("Calling Name", "NAME"), ("Joint Attention", "JATT"), ("Bubble Play", "BUB"),
    ("Anticipation of Routine with Objects", "OBJ"), ("Responsive Social Smile", "SMILE"),
    ("Anticipation of a Social Routine", "SOC"), ("Functional and Symbolic Imitation", "IMIT"),
    ("Birthday Party", "BDAY"), ("Snack Preference", "SNACK"),
]
TABLE_4_3 = {
    "PLAY": "SVOC,STER,GES,ENJ,SHO,PNT,IJA,EXPO,SINT,MAN,RINT", "NAME": "EYE,GAZE,SVOC,STER",
    "JATT": "RJA,EYE,SVOC,STER,ENJ,IJA,QSOV", "BUB": "EXPO,IJA,ENJ,SINT,MAN,RINT", "OBJ": "IJA,ENJ,MAN,RINT",
    "SMILE": "EXPO", "SOC": "GAZE,EYE,EXPO,SVOC,STER,GES,ENJ", "IMIT": "GAZE,ENJ",
    "BDAY": "RINT,ENJ,QSOV,EYE,EXPO,GAZE", "SNACK": "EYE,GES,EXPO,IN,QSOV",
}
TABLE_4_2 = set(ados.algorithm_items(ados.UNION))


@pytest.fixture(scope="module")
def simulator() -> Simulator:
    return Simulator()


# --- data: tables 4.1, 4.3 and the behaviour database --------------------------------------------------------

def test_tasks_are_tables_4_1_and_4_3() -> None:
    tasks = load_tasks()
    assert [(t.name, t.label) for t in tasks] == TABLE_4_1
    assert {t.label: ",".join(t.relevant) for t in tasks} == TABLE_4_3
    assert set(itertools.chain.from_iterable(t.relevant for t in tasks)) == TABLE_4_2   # "includes all of table 4.2"


def test_shipped_database_is_ours_and_covers_every_feature_value() -> None:
    header = default_behaviours_path().read_text(encoding="utf-8").split("[SVOC]")[0]
    assert "OWN WORDS" in header and "nothing here" in header and "ADOS manual wording" in header
    db = load_behaviour_database()
    per_pair = Counter((b.feature, b.value) for b in db.behaviours)
    assert set(per_pair) == {(f, v) for f in TABLE_4_2 for v in (0, 1, 2)}
    assert all(1 <= n <= 8 for n in per_pair.values())
    assert len({b.id for b in db.behaviours}) == len(db.behaviours)
    assert uncovered_vectors(db, load_tasks()) == []


def test_every_task_and_every_feature_vector_has_a_full_compatible_choice_by_gbs() -> None:
    # The load-time check is a world-intersection argument; here the same claim by running GBS
    # on every assignment of the small tasks and on a large sample of the big ones.
    db = load_behaviour_database()
    rng = np.random.default_rng(0)
    for task in load_tasks():
        space = list(itertools.product((0, 1, 2), repeat=len(task.relevant)))
        picks = space if len(space) <= 729 else [space[i] for i in rng.choice(len(space), 600, replace=False)]
        for values in picks:
            candidates = [b for f, v in zip(task.relevant, values) for b in db.candidates(f, v)]
            chosen = gbs(candidates, rng)
            assert sorted(b.feature for b in chosen) == sorted(task.relevant), (task.label, values)


@dataclass(frozen=True)
class _B:
    id: str
    feature: str
    channels: str


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.text(alphabet="xapn", min_size=4, max_size=4), min_size=1, max_size=2),
                min_size=6, max_size=6))
def test_the_load_time_check_agrees_with_brute_force(vectors: list[list[str]]) -> None:
    # Two features × three values with random channel vectors: the check reports a task exactly
    # when some assignment has no pairwise compatible choice (brute force over the choices).
    features = ("EYE", "GAZE")
    behaviours = [Behaviour(f"{f}{v}-{i}", f, v, "t", ch)
                  for k, (f, v) in enumerate(itertools.product(features, (0, 1, 2)))
                  for i, ch in enumerate(vectors[k], 1)]
    db = BehaviourDatabase("test", tuple(behaviours))
    task = Task("Calling Name", "NAME", "", features)
    broken = any(
        not any(channels_compatible(a.channels, b.channels) for a in db.candidates("EYE", x)
                for b in db.candidates("GAZE", y))
        for x, y in itertools.product((0, 1, 2), repeat=2))
    # the check needs every table-4.2 feature; give the others one all-x behaviour
    filler = tuple(Behaviour(f"{f}{v}-1", f, v, "t", "xxxx") for f in TABLE_4_2 - set(features) for v in (0, 1, 2))
    failures = uncovered_vectors(BehaviourDatabase("test", db.behaviours + filler), [task])
    assert bool(failures) == broken
    if failures:
        (_, vector), = failures
        eyes, gazes = db.candidates("EYE", vector.get("EYE", 0)), db.candidates("GAZE", vector.get("GAZE", 0))
        assert set(vector) <= set(features)
        assert not any(channels_compatible(a.channels, b.channels) for a in eyes for b in gazes) or len(vector) == 1


# --- GBS: the one implementation, uniform over maximum cliques --------------------------------------------------

def test_gbs_draws_every_maximum_clique_about_equally_often() -> None:
    candidates = [_B("a1", "A", "xpxx"), _B("a2", "A", "xnxx"), _B("a3", "A", "xxxx"),
                  _B("b1", "B", "xpxp"), _B("b2", "B", "xxxn"), _B("c1", "C", "pxxx"), _B("c2", "C", "nxxp")]
    reference = set(maximum_cliques(compatibility_graph(candidates)))
    draws = Counter(tuple(sorted(c.id for c in gbs(candidates, np.random.default_rng(s)))) for s in range(3000))
    assert set(draws) == reference
    expected = 3000 / len(reference)
    assert all(abs(n - expected) < 5 * expected ** 0.5 for n in draws.values()), draws   # ±5σ of a uniform draw
    assert gbs(candidates) == gbs(candidates)   # no rng: a fixed choice


def test_gbs_handles_an_eleven_feature_task_whose_cliques_are_too_many_to_list() -> None:
    # 4^11 ≈ 4 million maximum cliques: GBS counts and unranks them instead of enumerating.
    candidates = [_B(f"F{i}-{j}", f"F{i}", "xxxx" if j else "xpxx") for i in range(11) for j in range(4)]
    picks = {tuple(c.id for c in gbs(candidates, np.random.default_rng(s))) for s in range(50)}
    assert len(picks) == 50 and all(len(p) == 11 for p in picks)


# --- the pipeline, end to end ---------------------------------------------------------------------------------

CASES = [(2, 1, "none"), (4, 8, "none"), (14, 10, "some"), (3, 5, "some"), (7.5, 3, "none"), (13, 6, "some")]


@pytest.mark.parametrize(("age", "severity", "language"), CASES)
def test_pipeline_end_to_end_with_fixed_seeds(simulator: Simulator, age: float, severity: int, language: str) -> None:
    table = ados.load_severity_table(ados.illustrative_severity_table_path())
    lo, hi = table.total_range(severity, age, language)
    db = simulator.database
    for seed in range(8):
        sim = simulator.simulate(age, severity, language, np.random.default_rng(seed))
        assert sim.total_range == (lo, hi) and lo <= sim.total <= hi
        assert set(sim.features) == TABLE_4_2 and all(v in (0, 1, 2) for v in sim.features.values())
        assert sum(sim.features[f] for f in ados.algorithm_items(language)) == sim.total   # table 4.2's algorithm
        assert [t.task.label for t in sim.tasks] == [label for _, label in TABLE_4_1]
        for obs in sim.tasks:
            assert [b.feature for b in obs.behaviours] == list(obs.task.relevant)   # exactly table 4.3's
            for b in obs.behaviours:
                assert b.value == sim.features[b.feature]
                assert any(c.text == b.text and c.channels == b.channels for c in db.candidates(b.feature, b.value))
            for a, b in itertools.combinations(obs.behaviours, 2):
                assert channels_compatible(a.channels, b.channels), (obs.task.label, a, b)
        again = simulator.simulate(age, severity, language, np.random.default_rng(seed))
        assert again.as_json() == sim.as_json()


def test_totals_are_drawn_uniformly_in_the_range(simulator: Simulator) -> None:
    rng = np.random.default_rng(5)
    totals = Counter(simulator.simulate(4, 8, "none", rng).total for _ in range(300))
    assert set(totals) == {17, 18, 19}      # the illustrative table's range for severity 8, age 4, none
    assert min(totals.values()) > 70        # 100 expected each


def test_the_default_model_is_the_fit_of_the_synthetic_clinic_table_and_says_so() -> None:
    shipped = json.loads(default_model_path().read_text(encoding="utf-8"))
    assert shipped["provenance"] == {"source": "synthetic_clinic.csv", "synthetic": True,
                                     "label": dbmms.SYNTHETIC_LABEL}
    refit = dbmms.fit_csv(REPO / "examples" / "synthetic_clinic.csv", seed=0).model.to_json()
    assert refit == shipped


# --- the command line ------------------------------------------------------------------------------------------

def test_cli_json_has_the_issue_shape_and_a_seed_reproduces_it() -> None:
    args = ("ados-sim", "--age", "4", "--severity", "8", "--speech", "none", "--seed", "11", "--json")
    first = nao_session(*args)
    assert first.returncode == 0, first.stderr
    data = json.loads(first.stdout)
    assert list(data) == ["total", "total_range", "language", "features", "tasks", "model", "conversion"]
    assert data["language"] == "none" and data["total_range"] == [17, 19] and 17 <= data["total"] <= 19
    assert set(data["features"]) == TABLE_4_2
    assert [t["label"] for t in data["tasks"]] == [label for _, label in TABLE_4_1]
    for task in data["tasks"]:
        assert list(task) == ["task", "label", "behaviours"]
        for b in task["behaviours"]:
            assert list(b) == ["feature", "value", "text", "channels"] and b["value"] == data["features"][b["feature"]]
    assert data["model"]["synthetic"] is True and "SYNTHETIC" in data["model"]["label"]
    assert data["conversion"]["illustrative"] is True
    assert nao_session_here(*args).stdout == first.stdout
    other = nao_session_here(*args[:-2], "12", "--json")
    assert json.loads(other.stdout) != data


def test_cli_text_is_laid_out_like_fig_4_9() -> None:
    out = nao_session_here("ados-sim", "--age", "6", "--severity", "4", "--speech", "some", "--seed", "2")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    total_line = next(i for i, line in enumerate(lines) if line.startswith("ADOS total score: "))
    assert "SYNTHETIC" in out.stdout and "ILLUSTRATIVE" in out.stdout
    positions = [lines.index(f"{name} ({label})") for name, label in TABLE_4_1]
    assert total_line < positions[0] and positions == sorted(positions)
    assert lines[positions[5] + 1].startswith("  - ")      # SMILE: its one behaviour (EXPO)
    shown = nao_session_here("ados-sim", "--age", "6", "--severity", "4", "--speech", "some", "--seed", "2",
                             "--features")
    assert "[EXPO=" in shown.stdout and "features (0–2): " in shown.stdout


@pytest.mark.parametrize(("args", "words"), [
    (("--age", "1", "--severity", "5", "--speech", "none"), "--age: age must be 2–14"),
    (("--age", "15", "--severity", "5", "--speech", "none"), "--age: age must be 2–14"),
    (("--age", "4", "--severity", "0", "--speech", "none"), "--severity: severity must be a whole number 1–10"),
    (("--age", "4", "--severity", "11", "--speech", "some"), "severity must be a whole number 1–10"),
    (("--age", "four", "--severity", "5", "--speech", "some"), "expected a number of years"),
    (("--age", "4", "--severity", "5", "--speech", "many"), "invalid choice"),
    (("--age", "4", "--severity", "5"), "missing --speech"),
    (("--serve", "0", "--age", "4"), "--age go with a single run"),
    (("--serve", "0", "--host", "0.0.0.0"), "reachable from the network"),
])
def test_cli_bad_input_exits_2_with_a_clear_message(args: tuple[str, ...], words: str) -> None:
    out = nao_session_here("ados-sim", *args)
    assert out.returncode == 2 and words in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_cli_bad_files_exit_2_naming_file_and_problem(tmp_path: Path) -> None:
    base = ("ados-sim", "--age", "4", "--severity", "8", "--speech", "none")
    # a conversion table without rows for these descriptors
    table = tmp_path / "table.csv"
    table.write_text("language,age_min,age_max,total_min,total_max,severity\nsome,2,14,0,28,5\n", encoding="utf-8")
    out = nao_session_here(*base, "--conversion", str(table))
    assert out.returncode == 2 and f"{table}: no rows for language 'none' at age 4" in out.stderr
    # a model without the algorithm's features
    model = dbmms.load_model(default_model_path())
    keep = [model.index(f) for f in ("LANG", "RNA", "PNT")]
    small = dbmms.ProfileModel(tuple(model.labels[j] for j in keep), tuple(model.marginals[j] for j in keep),
                               model.correlation[np.ix_(keep, keep)], model.spearman[np.ix_(keep, keep)], 279)
    small.save(tmp_path / "small.json")
    out = nao_session_here(*base, "--model", str(tmp_path / "small.json"))
    assert out.returncode == 2 and "small.json: the model lacks SVOC, GES" in out.stderr and "table 4.2" in out.stderr
    # behaviour files: missing values, bad channels, and one that cannot serve some feature vector
    text = default_behaviours_path().read_text(encoding="utf-8")
    cases = {
        "missing": (text.replace("[SHO]", "[SHO_GONE]"), "SHO_GONE: not a feature of table 4.2"),
        "channels": (text.replace('channels = "xnxx" }', 'channels = "xnx" }', 1), 'channels: a channel vector is 4 letters'),
        "toml": (text + "\n[[[", "not valid TOML"),
    }
    for name, (content, words) in cases.items():
        path = tmp_path / f"{name}.toml"
        path.write_text(content, encoding="utf-8")
        out = nao_session_here(*base, "--behaviours", str(path))
        assert out.returncode == 2 and str(path) in out.stderr and words in out.stderr, (name, out.stderr)
    clash = tmp_path / "clash.toml"
    clash.write_text(_only_vectors(text, {("EYE", 2): "xnxx", ("GAZE", 0): "xpxx"}), encoding="utf-8")
    out = nao_session_here(*base, "--behaviours", str(clash))
    assert out.returncode == 2 and "task NAME: no pairwise compatible choice of behaviours for Calling Name when" in out.stderr
    assert "EYE=2" in out.stderr and "GAZE=0" in out.stderr and "task SOC" in out.stderr and "task BDAY" in out.stderr


def _only_vectors(text: str, pairs: dict[tuple[str, int], str]) -> str:
    """The shipped file with every behaviour of these (feature, value) pairs given one channel vector."""
    import re
    out, feature, value = [], "", -1
    for line in text.splitlines():
        if m := re.match(r"\[(\w+)\]", line):
            feature = m.group(1)
        if m := re.match(r"(\d) = \[", line):
            value = int(m.group(1))
        if (feature, value) in pairs and "channels = " in line:
            line = re.sub(r'channels = "\w+"', f'channels = "{pairs[feature, value]}"', line)
        out.append(line)
    return "\n".join(out) + "\n"


def test_cli_uses_a_clinic_behaviour_file(tmp_path: Path) -> None:
    text = default_behaviours_path().read_text(encoding="utf-8").replace(
        "Child does not show objects to anyone.", "Child keeps every toy to themselves (clinic wording).")
    path = tmp_path / "clinic.toml"
    path.write_text(text, encoding="utf-8")
    texts = set()
    for seed in range(30):
        out = nao_session_here("ados-sim", "--age", "5", "--severity", "10", "--speech", "none", "--seed", str(seed),
                               "--behaviours", str(path), "--json")
        assert out.returncode == 0, out.stderr
        data = json.loads(out.stdout)
        texts |= {b["text"] for t in data["tasks"] for b in t["behaviours"] if b["feature"] == "SHO"}
    assert "Child keeps every toy to themselves (clinic wording)." in texts


# --- the page's server, over loopback (no browser: the browser test is test_adossim_page.py) -------------------

def test_server_refuses_foreign_hosts_and_origins_and_answers_errors(simulator: Simulator) -> None:
    import aiohttp

    from runtime.adossim.server import AdosSimServer

    async def main() -> None:
        server = AdosSimServer(simulator, port=0, seed=1)
        await server.start()
        base = f"http://127.0.0.1:{server.port}"
        body = {"age": "4", "severity": "8", "speech": "none"}
        try:
            async with aiohttp.ClientSession() as http:
                async def post(payload: Any, **headers: str) -> tuple[int, Any]:
                    async with http.post(f"{base}/simulate", json=payload, headers=headers) as r:
                        return r.status, await r.json()

                status, answer = await post(body, Origin=base)
                assert status == 200 and 17 <= answer["total"] <= 19 and len(answer["tasks"]) == 10
                assert (await post(body, Host="evil.example:80"))[0] == 403          # DNS rebinding
                assert (await post(body, Origin="http://evil.example"))[0] == 403    # another site's page
                status, answer = await post({**body, "age": "20"})
                assert status == 400 and answer["field"] == "age" and "2–14" in answer["error"]
                status, answer = await post({**body, "severity": "high"})
                assert status == 400 and answer["field"] == "severity"
                status, answer = await post({**body, "speech": "lots"})
                assert status == 400 and answer["field"] == "speech"
                async with http.post(f"{base}/simulate", data="age=4") as r:
                    assert r.status == 415
                async with http.post(f"{base}/simulate", data=b"x" * 10_000,
                                     headers={"Content-Type": "application/json"}) as r:
                    assert r.status == 413
                async with http.get(f"{base}/") as r:
                    page = await r.text()
                    assert r.status == 200 and "Start simulation" in page
                    assert "script-src 'self'" in r.headers["Content-Security-Policy"]
                async with http.get(f"{base}/../simulator.py") as r:
                    assert r.status == 404
        finally:
            await server.close()

    asyncio.run(main())


def test_server_refuses_a_network_address_unless_asked(simulator: Simulator) -> None:
    from runtime.adossim.server import AdosSimServer

    with pytest.raises(UserError, match="--allow-network"):
        AdosSimServer(simulator, host="0.0.0.0", port=0)
    AdosSimServer(simulator, host="0.0.0.0", port=0, allow_network=True)   # allowed when asked (not started)
