"""DB-MMS profiles: ADOS scoring, clinic CSV handling, mean mapping, ψ rejection, K-means, CLI."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.adossim import ados_items as ados

from runtime.adossim import dbmms as profiles
from runtime.cli.main import main as cli_main
from runtime.core.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "synthetic_clinic.csv"
COMMON_12 = tuple(x for x in ados.algorithm_items("none") if x in ados.algorithm_items("some"))


@pytest.fixture(scope="module")
def model() -> profiles.ProfileModel:
    return profiles.fit_csv(EXAMPLE).model


@pytest.fixture(scope="module")
def uniform_params(model: profiles.ProfileModel) -> profiles.MeanMappingParams:
    return profiles.mean_mapping_params(model.correlation, model.marginals_for("uniform"), model.labels)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory: pytest.TempPathFactory, model: profiles.ProfileModel) -> Path:
    path = tmp_path_factory.mktemp("model") / "clinic.model.json"
    model.save(path)
    return path


def write_csv(path: Path, header: list[str], rows: list[list[object]], comments: tuple[str, ...] = ()) -> Path:
    lines = [*comments, ",".join(header), *(",".join(str(c) for c in row) for row in rows)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def good_rows(n: int = 12, labels: tuple[str, ...] = ("LANG", "PNT", "GES", "RNA"), seed: int = 0) -> list[list[int]]:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 3, size=n)
    return [[int(min(b + rng.integers(0, 2), ados.feature(x).max_code)) for x in labels] for b in base]


# ----------------------------------------------------------------------------- the ADOS algorithm


def _vector(**codes: int) -> dict[str, int]:
    v = {label: 0 for label in ados.LABELS}
    v.update(codes)
    return v


HAND = _vector(SVOC=3, PNT=3, GES=1, EYE=2, EXPO=0, GAZE=3, ENJ=1, SHO=2, IJA=1, RJA=2, QSOV=1,
               IN=4, STER=1, SINT=2, MAN=0, RINT=3, LANG=4, RNA=3, ECHO=3, TNT=2)


def test_algorithm_items_per_language() -> None:
    none, some = ados.algorithm_items("none"), ados.algorithm_items("some")
    assert len(none) == len(some) == 14
    assert len(COMMON_12) == 12
    assert set(none) - set(some) == {"RJA", "IN"} and set(some) - set(none) == {"PNT", "STER"}
    assert len(ados.algorithm_items(ados.UNION)) == 16
    assert ados.max_subtotals(ados.UNION) == {"Comm.": 6, "Soc.": 16, "RRB": 10}  # §4.2.2's ranges
    assert sum(ados.max_subtotals("none").values()) == sum(ados.max_subtotals("some").values()) == 28
    assert [f.label for f in ados.FEATURES][:3] == ["LANG", "SVOC", "IN"] and len(ados.FEATURES) == 34


def test_scores_hand_computed_none() -> None:
    # Comm.: SVOC 3→2, GES 1                          = 3
    # Soc.: EYE 2, EXPO 0, GAZE 3→2, ENJ 1, SHO 2, IJA 1, RJA 2, QSOV 1 = 11
    # RRB: IN 4→2, SINT 2, MAN 0, RINT 3→2              = 6
    assert ados.score(HAND, "none") == ados.Score("none", 20, 3, 11, 6)


def test_scores_hand_computed_some() -> None:
    # Comm.: SVOC 3→2, PNT 3→2, GES 1                 = 5
    # Soc.: EYE 2, EXPO 0, GAZE 3→2, ENJ 1, SHO 2, IJA 1, QSOV 1 = 9
    # RRB: STER 1, SINT 2, MAN 0, RINT 3→2              = 5
    assert ados.score(HAND, "some") == ados.Score("some", 19, 5, 9, 5)
    assert ados.score(HAND, ados.UNION).total == 23


def test_special_codes_count_zero_and_bad_codes_fail() -> None:
    assert ados.score(_vector(SVOC=8, GES=7, EYE=9, SHO=2), "none").total == 2
    assert [ados.algorithm_score(c) for c in (0, 1, 2, 3, 4, 7, 8, 9)] == [0, 1, 2, 2, 2, 0, 0, 0]
    with pytest.raises(ValueError):
        ados.algorithm_score(5)
    with pytest.raises(ValueError):
        ados.algorithm_scores(np.array([0, 6]))
    with pytest.raises(ValueError, match="needs"):
        ados.score({"SVOC": 1}, "none")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 4), min_size=34, max_size=34), st.sampled_from(["none", "some", "union", "auto"]))
def test_score_matrix_agrees_with_score(codes: list[int], language: str) -> None:
    vector = {f.label: min(c, f.max_code) for f, c in zip(ados.FEATURES, codes)}
    row = ados.score_matrix(np.array([list(vector.values())]), ados.LABELS, language)[0]
    lang = ados.language_from_lang_code(vector["LANG"]) if language == "auto" else language
    s = ados.score(vector, lang)
    assert row.tolist() == [s.total, s.comm, s.soc, s.rrb]


# ----------------------------------------------------------------------------- severity conversion


def test_illustrative_severity_table_round_trips() -> None:
    path = ados.illustrative_severity_table_path()
    assert "ILLUSTRATIVE" in path.name and "INVENTED" in path.read_text().splitlines()[0]
    table = ados.load_severity_table(path)
    for r in table.rows:
        assert table.total_range(r.severity, r.age_min, r.language) == (r.total_min, r.total_max)
        assert table.severity(r.total_max, r.age_max, r.language) == r.severity
    for language in ados.LANGUAGES:  # every cell covers 0..28
        assert {table.severity(t, 4.5, language) for t in range(29)} == set(range(1, 11))
    with pytest.raises(UserError, match="no rows"):
        table.total_range(5, 40, "none")


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("language,age_min,age_max,total_min,total_max\nnone,2,2,0,3\n", "columns must be"),
        ("language,age_min,age_max,total_min,total_max,severity\nnone,2,2,0,3,11\n", "severity 11"),
        ("language,age_min,age_max,total_min,total_max,severity\nnone,2,2,0,3,1\nnone,2,2,3,5,2\n", "overlaps"),
        ("language,age_min,age_max,total_min,total_max,severity\nsome words,2,2,0,3,1\n", "language must be"),
        ("language,age_min,age_max,total_min,total_max,severity\nnone,2,x,0,3,1\n", "whole number"),
    ],
)
def test_bad_severity_tables(tmp_path: Path, body: str, match: str) -> None:
    path = tmp_path / "conv.csv"
    path.write_text(body)
    with pytest.raises(UserError, match=match) as info:
        ados.load_severity_table(path)
    assert info.value.file == str(path)


# ----------------------------------------------------------------------------- clinic CSV


def test_example_is_synthetic_and_fits(model: profiles.ProfileModel) -> None:
    assert "SYNTHETIC" in EXAMPLE.read_text().splitlines()[0]
    assert len(model.labels) == 29 and model.n_children == 279
    for p, label in zip(model.marginals, model.labels):
        assert len(p) == ados.feature(label).max_code + 1 and abs(sum(p) - 1) < 1e-9
    assert np.allclose(model.correlation, model.correlation.T) and np.allclose(np.diag(model.correlation), 1)


def test_blanks_and_special_codes_are_replaced_and_reported(tmp_path: Path) -> None:
    rows = good_rows(20)
    rows[3][1] = ""      # blank PNT
    rows[4][1] = "NA"    # blank PNT
    rows[5][0] = 8       # special LANG
    rows[6][2] = 7       # special GES
    path = write_csv(tmp_path / "c.csv", ["LANG", "PNT", "GES", "RNA"], rows)
    result = profiles.fit_csv(path, seed=3)
    assert result.preprocessing.blanks == {"PNT": 2}
    assert result.preprocessing.special == {"LANG": {8: 1}, "GES": {7: 1}}
    assert result.preprocessing.replaced == 4
    text = "\n".join(result.report_lines())
    assert "PNT: 2 blank" in text and "LANG: 1 special code 8" in text
    codes, _ = profiles.replace_missing(result.table, seed=3)
    assert codes.min() >= 0 and all(codes[:, j].max() <= ados.feature(x).max_code for j, x in enumerate(result.table.labels))
    assert result.model.preprocessing["blanks"] == {"PNT": 2}


@pytest.mark.parametrize(
    ("mutate", "match", "where"),
    [
        (lambda h, r: h.__setitem__(2, "FOO"), "unknown column 'FOO'", "line 1"),
        (lambda h, r: h.__setitem__(1, "A7"), "ADOS item A7 is labelled PNT", "line 1"),
        (lambda h, r: h.__setitem__(1, "LANG"), "appears twice", "line 1"),
        (lambda h, r: r[10].__setitem__(2, 3), "code 3 is out of range: GES takes 0–2", "line 12, column GES"),
        (lambda h, r: r[0].__setitem__(0, 5), "code 5 is out of range: LANG takes 0–4", "line 2, column LANG"),
        (lambda h, r: r[1].__setitem__(3, -1), "out of range", "line 3, column RNA"),
        (lambda h, r: r[2].__setitem__(1, "1.5"), "not a whole number", "line 4, column PNT"),
        (lambda h, r: r[2].__setitem__(1, "two"), "not an ADOS code", "line 4, column PNT"),
        (lambda h, r: r[4].append(1), "5 cells, but the header has 4", "line 6"),
    ],
)
def test_bad_clinic_csv_errors_name_the_place(tmp_path: Path, mutate, match: str, where: str) -> None:  # noqa: ANN001
    header, rows = ["LANG", "PNT", "GES", "RNA"], [[str(c) for c in r] for r in good_rows(12)]
    mutate(header, rows)
    path = write_csv(tmp_path / "bad.csv", header, rows)
    with pytest.raises(UserError, match=match) as info:
        profiles.read_clinic_csv(path)
    assert info.value.where == where and info.value.file == str(path)


def test_csv_whole_file_problems(tmp_path: Path) -> None:
    few = write_csv(tmp_path / "few.csv", ["LANG", "PNT"], [[1, 2]] * 5)
    with pytest.raises(UserError, match="at least 10"):
        profiles.read_clinic_csv(few)
    empty = tmp_path / "empty.csv"
    empty.write_text("# only a comment\n")
    with pytest.raises(UserError, match="empty"):
        profiles.read_clinic_csv(empty)
    blank_col = write_csv(tmp_path / "blank.csv", ["LANG", "PNT"], [[1, ""]] * 12)
    with pytest.raises(UserError, match="PNT has no valid code"):
        profiles.fit_csv(blank_col)
    with pytest.raises(UserError, match="cannot read"):
        profiles.read_clinic_csv(tmp_path / "missing.csv")
    one = write_csv(tmp_path / "one.csv", ["ID", "LANG"], [["a", 1]] * 12)
    with pytest.raises(UserError, match="at least two feature columns"):
        profiles.read_clinic_csv(one)


def test_semicolons_comments_ignored_columns_and_order(tmp_path: Path) -> None:
    rows = good_rows(12, ("RNA", "LANG", "PNT"))
    path = tmp_path / "semi.csv"
    path.write_text("# exported\nid;age;rna;lang;pnt\n" + "".join(f"c{i};4;{a};{b};{c}\n" for i, (a, b, c) in enumerate(rows)))
    table = profiles.read_clinic_csv(path)
    assert table.labels == ("LANG", "PNT", "RNA")  # table A.3 order
    assert table.ignored_columns == ("ID", "AGE")
    assert table.codes[:, 2].tolist() == [r[0] for r in rows]


def test_model_stores_aggregates_only(tmp_path: Path) -> None:
    labels = ("LANG", "PNT", "GES", "RNA")
    rows = good_rows(40, labels, seed=5)
    a = profiles.fit_csv(write_csv(tmp_path / "a.csv", ["ID", *labels], [[f"kid-id-{i}", *r] for i, r in enumerate(rows)]))
    b = profiles.fit_csv(write_csv(tmp_path / "b.csv", ["ID", *labels], [[f"x{i}", *r] for i, r in enumerate(rows[::-1])]))
    a.model.save(tmp_path / "a.json")
    b.model.save(tmp_path / "b.json")
    text_a = (tmp_path / "a.json").read_text()
    data, data_b = json.loads(text_a), json.loads((tmp_path / "b.json").read_text())
    assert data.pop("provenance") == {"source": "a.csv", "synthetic": False}
    assert data_b.pop("provenance") == {"source": "b.csv", "synthetic": False}
    assert data == data_b  # row order and IDs leave no trace
    assert set(data) == {"format", "version", "instrument", "note", "n_children", "features", "correlation",
                         "spearman", "constant_features", "preprocessing"}
    assert "kid-id" not in text_a
    loaded = profiles.load_model(tmp_path / "a.json")
    assert loaded.labels == labels and np.allclose(loaded.correlation, a.model.correlation)


def test_synthetic_data_is_labelled_in_the_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    labels = ("LANG", "PNT", "GES", "RNA")
    rows = good_rows(12, labels)
    by_comment = write_csv(tmp_path / "clinic.csv", list(labels), rows, comments=("# Synthetic data, made up",))
    by_name = write_csv(tmp_path / "my_SYNTHETIC_set.csv", list(labels), rows)
    real = write_csv(tmp_path / "real.csv", list(labels), rows, comments=("# clinic 2020",))
    for path, synthetic in [(by_comment, True), (by_name, True), (real, False)]:
        assert cli_main(["profiles", "fit", str(path), "--out", str(tmp_path / "m.json")]) == 0
        fit_out = capsys.readouterr().out
        text = (tmp_path / "m.json").read_text()
        note = json.loads(text)["provenance"]
        assert note["source"] == path.name and note["synthetic"] is synthetic
        assert ("SYNTHETIC DATA" in text) is synthetic and ("SYNTHETIC DATA" in fit_out) is synthetic
        assert profiles.load_model(tmp_path / "m.json").synthetic is synthetic
        assert cli_main(["profiles", "sample", str(tmp_path / "m.json"), "--n", "2", "--seed", "1"]) == 0
        first = capsys.readouterr().out.splitlines()[0]
        assert first.startswith(f"model: fitted on {path.name} (12 children)")
        assert ("SYNTHETIC DATA - not real children" in first) is synthetic
    assert "made up" not in text and "clinic 2020" not in text  # comments themselves are not stored
    data = json.loads(text)
    del data["provenance"]  # a model written before the provenance note still loads
    (tmp_path / "old.json").write_text(json.dumps(data))
    assert profiles.load_model(tmp_path / "old.json").source == ""
    data["provenance"] = "x"
    (tmp_path / "old.json").write_text(json.dumps(data))
    with pytest.raises(UserError, match="provenance"):
        profiles.load_model(tmp_path / "old.json")


def test_bad_model_files(tmp_path: Path, model_file: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(UserError, match="not a JSON"):
        profiles.load_model(bad)
    bad.write_text('{"format": "something else"}')
    with pytest.raises(UserError, match="not a profile model"):
        profiles.load_model(bad)
    data = json.loads(model_file.read_text())
    data["correlation"]["matrix"][0][1] = 3.0
    bad.write_text(json.dumps(data))
    with pytest.raises(UserError, match="correlation"):
        profiles.load_model(bad)


# ----------------------------------------------------------------------------- mean mapping


def test_bvn_cdf_matches_scipy() -> None:
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(7)
    h, k, r = rng.normal(size=40) * 1.5, rng.normal(size=40) * 1.5, rng.uniform(-0.98, 0.98, size=40)
    h[:5] = 0.0
    k[3:8] = 0.0
    got = profiles.bvn_cdf(h, k, r)
    ref = [multivariate_normal(mean=[0, 0], cov=[[1, c], [c, 1]]).cdf([a, b]) for a, b, c in zip(h, k, r)]
    assert np.max(np.abs(got - ref)) < 1e-6
    assert profiles.bvn_cdf(0.3, 0.1, 1.0) == pytest.approx(0.5398278, abs=1e-6)
    assert profiles.bvn_cdf(-0.2, 0.5, -1.0) == pytest.approx(0.1122028, abs=1e-6)


def test_latent_correlation_reproduces_the_target_exactly() -> None:
    """For one pair, the discretised latent normal has the target (Pearson) correlation."""
    p1, p2 = np.array([0.5, 0.3, 0.2]), np.array([0.1, 0.2, 0.3, 0.4])
    for target in (-0.4, 0.2, 0.7):
        params = profiles.mean_mapping_params(np.array([[1, target], [target, 1]]), [p1, p2], ["GES", "PNT"])
        r = params.latent[0, 1]
        t1, t2 = np.clip(params.cuts[0], -9, 9), np.clip(params.cuts[1], -9, 9)
        cov = sum(profiles.bvn_cdf(a, b, r) - p1[: i + 1].sum() * p2[: j + 1].sum()
                  for i, a in enumerate(t1) for j, b in enumerate(t2))
        sd1 = np.sqrt(np.arange(3) ** 2 @ p1 - (np.arange(3) @ p1) ** 2)
        sd2 = np.sqrt(np.arange(4) ** 2 @ p2 - (np.arange(4) @ p2) ** 2)
        assert cov / (sd1 * sd2) == pytest.approx(target, abs=2e-4)
        assert abs(r) > abs(target)  # discretisation attenuates: the latent correlation is larger


def test_nearest_correlation_higham_example() -> None:
    a = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [0.0, 1.0, 1.0]])
    x = profiles.nearest_correlation(a)
    expected = np.array([[1, 0.7607, 0.1573], [0.7607, 1, 0.7607], [0.1573, 0.7607, 1]])  # Higham (2002)
    assert np.allclose(x, expected, atol=2e-4)
    assert np.linalg.eigvalsh(x).min() > 0


def test_not_positive_definite_and_unreachable_targets_are_reported() -> None:
    bad = np.array([[1.0, 0.9, -0.9], [0.9, 1.0, 0.9], [-0.9, 0.9, 1.0]])
    uniform = [np.full(3, 1 / 3)] * 3
    params = profiles.mean_mapping_params(bad, uniform, ["GES", "EYE", "ENJ"])
    assert params.repaired and np.linalg.eigvalsh(params.latent).min() > 0
    skewed = [np.array([0.9, 0.05, 0.05]), np.array([0.05, 0.05, 0.9])]
    params = profiles.mean_mapping_params(np.array([[1, 0.95], [0.95, 1]]), skewed, ["GES", "EYE"])
    assert params.clipped and params.clipped[0][:2] == ("GES", "EYE") and params.clipped[0][3] < 0.95


def test_correlations_converge_as_n_grows(model: profiles.ProfileModel, capsys: pytest.CaptureFixture[str]) -> None:
    """Fig. 4.5: the 12 features common to both algorithms, uniform marginals, RMSE vs N."""
    idx = [model.index(x) for x in COMMON_12]
    target = model.correlation[np.ix_(idx, idx)]
    sub = dataclasses.replace(model, labels=COMMON_12, marginals=tuple(model.marginals[i] for i in idx),
                              correlation=target, spearman=target)
    params = profiles.mean_mapping_params(target, sub.marginals_for("uniform"), COMMON_12)
    table = {}
    for n in (100, 1_000, 10_000):
        runs = [profiles.sample_correlation_rmse(profiles.db_mms(sub, n, params=params, seed=s).codes, target) for s in range(5)]
        table[n] = tuple(float(np.mean(v)) for v in zip(*runs))
    with capsys.disabled():
        print("\nM=12, uniform marginals: N, mean RMSE, mean max|err| over 5 seeds:",
              {n: (round(a, 4), round(b, 4)) for n, (a, b) in table.items()})
    assert table[100][0] > table[1_000][0] > table[10_000][0]
    assert table[10_000][0] < 0.012 and table[10_000][1] < 0.04
    assert table[100][0] / table[10_000][0] > 5  # ~1/sqrt(N): a factor 10 in theory


def test_marginals_match(model: profiles.ProfileModel, uniform_params: profiles.MeanMappingParams) -> None:
    codes = profiles.db_mms(model, 40_000, params=uniform_params, seed=11).codes
    for j, p in enumerate(uniform_params.marginals):
        freq = np.bincount(codes[:, j], minlength=len(p)) / len(codes)
        assert np.max(np.abs(freq - p)) < 0.012, model.labels[j]
    data = profiles.db_mms(model, 40_000, marginals="data", seed=12).codes
    for j, p in enumerate(model.marginals):
        freq = np.bincount(data[:, j], minlength=len(p)) / len(data)
        assert np.max(np.abs(freq - np.array(p))) < 0.012, model.labels[j]


# ----------------------------------------------------------------------------- ψ and rejection


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(["none", "some", "auto"]), st.integers(2, 26), st.integers(0, 3), st.integers(0, 2**16))
def test_every_accepted_sample_satisfies_psi(model: profiles.ProfileModel, uniform_params: profiles.MeanMappingParams,
                                             language: str, lo: int, width: int, seed: int) -> None:
    psi = profiles.TotalRange(language, lo, min(28, lo + width))
    result = profiles.db_mms(model, 200, psi, params=uniform_params, seed=seed)
    totals = ados.score_matrix(result.codes, result.labels, language)[:, 0]
    assert len(result.codes) == 200
    assert ((totals >= psi.lo) & (totals <= psi.hi)).all()
    assert 0 < result.acceptance_rate <= 1 and result.drawn >= 200
    for row in result.rows()[:20]:  # and the scalar scorer agrees
        lang = ados.language_from_lang_code(row["LANG"]) if language == "auto" else language
        assert psi.lo <= ados.score(row, lang).total <= psi.hi


class _AcceptAllReadingSome:
    """ψ that accepts everything but declares it reads only a few features: exercises the staged draw."""

    def __call__(self, codes: np.ndarray, labels: list[str]) -> np.ndarray:
        assert list(labels) == ["SVOC", "GES", "EYE", "SINT"]
        return np.ones(len(codes), dtype=bool)

    def columns(self, labels: list[str]) -> list[int]:
        return [labels.index(x) for x in ("SVOC", "GES", "EYE", "SINT")]

    def describe(self) -> str:
        return "all"


def test_staged_draw_keeps_the_joint_law(model: profiles.ProfileModel, uniform_params: profiles.MeanMappingParams) -> None:
    """Drawing ψ's features first and the rest only for accepted vectors changes nothing."""
    result = profiles.db_mms(model, 30_000, _AcceptAllReadingSome(), params=uniform_params, seed=5)
    assert result.acceptance_rate == 1.0 and result.codes.shape == (30_000, 29)
    rmse, worst = profiles.sample_correlation_rmse(result.codes, model.correlation)
    assert rmse < 0.012 and worst < 0.04
    for j, p in enumerate(uniform_params.marginals):
        assert np.max(np.abs(np.bincount(result.codes[:, j], minlength=len(p)) / 30_000 - p)) < 0.015


def test_impossible_psi_fails_at_once(model: profiles.ProfileModel) -> None:
    zero = dataclasses.replace(model, marginals=tuple(tuple([1.0] + [0.0] * (len(p) - 1)) for p in model.marginals))
    with pytest.raises(profiles.RareConstraintError, match="impossible") as info:
        profiles.db_mms(zero, 10, profiles.TotalRange("none", 5, 9), marginals="data")
    assert info.value.drawn == 0


def test_too_rare_psi_says_so_instead_of_looping(model: profiles.ProfileModel, uniform_params: profiles.MeanMappingParams) -> None:
    with pytest.raises(profiles.RareConstraintError, match="too rare") as info:
        profiles.db_mms(model, 10, lambda codes, labels: np.zeros(len(codes), bool), params=uniform_params, max_draws=300_000)
    assert info.value.accepted == 0 and info.value.drawn <= 300_000
    with pytest.raises(profiles.RareConstraintError, match="rate"):
        profiles.db_mms(model, 200_000, profiles.TotalRange("none", 28, 28), params=uniform_params, max_draws=400_000)


def test_psi_needs_the_scoring_features(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "few.csv", ["LANG", "PNT", "GES", "RNA"], good_rows(12))
    small = profiles.fit_csv(path).model
    with pytest.raises(UserError, match="lacks"):
        profiles.db_mms(small, 5, profiles.TotalRange("none", 2, 4))


# ----------------------------------------------------------------------------- K-means (§4.5.1)


def test_kmeans_l1_finds_separated_classes() -> None:
    rng = np.random.default_rng(3)
    centres = np.array([[1, 3, 1], [3, 8, 5], [6, 13, 5]])
    points = np.vstack([c + rng.integers(-1, 2, size=(60, 3)) for c in centres])
    result = profiles.kmeans_l1(points, 3, trials=10, seed=1)
    assert np.allclose(result.centroids, centres)  # medians of symmetric noise
    assert result.sizes == (60, 60, 60)
    for c in range(3):
        assert np.allclose(np.median(points[result.labels == c], axis=0), result.centroids[c])
    single = profiles.kmeans_l1(points, 3, trials=1, seed=2)
    assert result.cost <= single.cost
    with pytest.raises(UserError, match="distinct"):
        profiles.kmeans_l1(np.zeros((5, 3)), 2)


# ----------------------------------------------------------------------------- the receiver scenario


def test_receiver_profile_from_sample(model_file: Path) -> None:
    profile = profiles.receiver_profile_from_sample(model_file, "12-16", seed=4)
    assert {"RNA", "RJA", "LANG", "PNT", "vector", "total", "language"} <= set(profile)
    assert all(0 <= profile[k] <= 3 for k in profiles.RECEIVER_FEATURES)
    assert profile["LANG"] == min(profile["vector"]["LANG"], 3)
    assert 12 <= profile["total"] <= 16
    assert profile["language"] == ados.language_from_lang_code(profile["vector"]["LANG"])
    assert profiles.receiver_profile_from_sample(model_file, (12, 16), seed=4) == profile
    unconstrained = [profiles.receiver_profile_from_sample(model_file, seed=s) for s in range(8)]
    assert any(p["vector"]["LANG"] == 4 for p in unconstrained)  # LANG is 0-4 in Module 1 ...
    assert all(p["LANG"] == min(p["vector"]["LANG"], 3) <= 3 for p in unconstrained)  # ... capped at 3
    assert "RNA=" in profiles.format_receiver_profile(profile)
    assert profile["provenance"]["synthetic"] is True and "SYNTHETIC" in profiles.format_receiver_profile(profile)


def test_receiver_profile_errors_and_spec(tmp_path: Path) -> None:
    assert profiles.parse_sampled_profile("sampled:m.json,total=12-16") == (Path("m.json"), (12, 16))
    assert profiles.parse_sampled_profile("sampled:m.json") == (Path("m.json"), None)
    with pytest.raises(UserError):
        profiles.parse_sampled_profile("sampled:m.json,age=3")
    path = write_csv(tmp_path / "c.csv", ["LANG", "PNT", "GES", "SVOC"], good_rows(12, ("LANG", "PNT", "GES", "SVOC")))
    profiles.fit_csv(path).model.save(tmp_path / "m.json")
    with pytest.raises(UserError, match="RNA"):
        profiles.receiver_profile_from_sample(tmp_path / "m.json")


# ----------------------------------------------------------------------------- CLI


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "runtime.cli.main", *args], capture_output=True, text=True, env=env, timeout=60)


def test_cli_fit_sample_real_process(tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    fit = run_cli("profiles", "fit", str(EXAMPLE), "--out", str(out))
    assert fit.returncode == 0, fit.stderr
    assert "IN: 8 blank, 4 special code 8" in fit.stdout and out.exists()
    assert json.loads(out.read_text())["provenance"] == {
        "source": "synthetic_clinic.csv", "synthetic": True, "label": "SYNTHETIC DATA - not real children"}
    sample = run_cli("profiles", "sample", str(out), "--n", "50", "--language", "none", "--total", "10-12", "--seed", "1", "--json")
    assert sample.returncode == 0, sample.stderr
    data = json.loads(sample.stdout)
    assert len(data["samples"]) == 50 and 0 < data["acceptance_rate"] < 1
    assert data["provenance"]["synthetic"] is True
    assert all(10 <= s["total"] <= 12 for s in data["samples"])


def test_cli_bad_csv_exits_2_with_one_line(tmp_path: Path) -> None:
    rows = [[str(c) for c in r] for r in good_rows(12)]
    rows[10][2] = "3"
    path = write_csv(tmp_path / "bad.csv", ["LANG", "PNT", "GES", "RNA"], rows)
    result = run_cli("profiles", "fit", str(path))
    assert result.returncode == 2
    assert result.stderr.strip() == f"nao-session: error: {path}: line 12, column GES: code 3 is out of range: GES takes 0–2 (table A.3) or a special code 7/8/9"
    assert "Traceback" not in result.stderr


def test_cli_sample_modes_and_errors(model_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    conv = str(ados.illustrative_severity_table_path())
    out = tmp_path / "s.csv"
    assert cli_main(["profiles", "sample", str(model_file), "--n", "20", "--language", "some", "--severity", "8",
                     "--age", "4", "--conversion", conv, "--seed", "2", "--csv", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "acceptance rate" in printed and "total 16–18" in printed
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == list(profiles.load_model(model_file).labels) and len(lines) == 21
    codes = np.array([list(map(int, line.split(","))) for line in lines[1:]])
    assert (ados.score_matrix(codes, lines[0].split(","), "some")[:, 0] >= 16).all()
    assert cli_main(["profiles", "sample", str(model_file), "--n", "3", "--seed", "1"]) == 0
    assert "acceptance rate 1" in capsys.readouterr().out
    for bad, message in [
        (["--n", "3", "--total", "10-12"], "need --language"),
        (["--n", "3", "--language", "none", "--severity", "4"], "needs --age"),
        (["--n", "3", "--language", "auto", "--severity", "4", "--age", "3", "--conversion", conv], "per language"),
        (["--n", "3", "--language", "none", "--total", "30"], "within 0-28"),
        (["--n", "3", "--language", "none", "--total", "ab"], "A-B"),
        (["--n", "100000", "--language", "none", "--total", "28", "--max-draws", "300000"], "too rare"),
    ]:
        assert cli_main(["profiles", "sample", str(model_file), *bad]) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        cli_main(["profiles", "sample", str(model_file), "--n", "0"])
    assert info.value.code == 2
    assert cli_main(["profiles", "sample", str(tmp_path / "nope.json"), "--n", "1"]) == 2


def test_cli_classes(model_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["profiles", "classes", str(model_file), "--k", "4", "--trials", "5", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert len(data["classes"]) == 4 and data["axes"] == ["Comm.", "Soc.", "RRB"]
    assert sum(c["size"] for c in data["classes"]) == 1000
    assert cli_main(["profiles", "classes", str(EXAMPLE), "--k", "4", "--trials", "5", "--space", "features"]) == 0
    assert "class 4:" in capsys.readouterr().out
