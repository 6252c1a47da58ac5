"""Realistic simulated-child profiles: ADOS-Sim's DB-MMS (thesis §4.2, algorithm 5).

Pipeline:

1. `read_clinic_csv` + `fit_model`: from a clinic's table of ADOS Module 1 codes, the marginals
   and the correlation matrix of the features — and nothing else (§4.2.3: privacy is the point).
   Blanks and special codes are replaced by random codes in the feature's range (§4.2.1) and
   counted in the report.
2. `mean_mapping_params`: the mean mapping method of Kaiser, Träger & Leisch (2011), as in R's
   ``orddata::rmvord``: Gaussian thresholds from the marginals; for every pair of features the
   latent (normal) correlation whose discretisation has the target covariance, found by linear
   interpolation over a grid of 201 latent correlations in [-1, 1] of bivariate-normal
   probabilities; the latent matrix made positive definite (nearest correlation matrix, Higham
   2002, like ``Matrix::nearPD``) if it is not.
3. `db_mms`: draw latent normals, cut them at the thresholds, keep the vectors that satisfy the
   descriptor constraint ψ (rejection), until m are accepted. The acceptance rate is reported,
   and a ψ too rare to reach within a draw budget raises `RareConstraintError` instead of looping.

Also here: `kmeans_l1` (data-driven descriptors, §4.5.1) and `receiver_profile_from_sample`, the
entry point of the receiver scenario's ``--profile sampled:MODEL.json[,total=A-B]``.

numpy is imported at module level (it is light); scipy only inside the functions that need it.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from runtime.adossim import ados_items as ados
from runtime.core.errors import UserError

MODEL_FORMAT = "nao-session/ados-profile-model"
MODEL_VERSION = 1
MIN_CHILDREN = 10
MARGINALS = ("uniform", "data")
NON_FEATURE_COLUMNS = frozenset({"ID", "AGE", "SEX", "GENDER", "LANGUAGE"})
MISSING_TOKENS = frozenset({"", "NA", "N/A", "NAN", "."})
GRID_SIZE = 201  # latent correlations -1, -0.99, ..., 1 (orddata's grid)
DEFAULT_MAX_DRAWS = 10_000_000
PILOT_DRAWS = 200_000
RECEIVER_FEATURES = ("RNA", "RJA", "LANG", "PNT")


class RareConstraintError(UserError):
    """ψ is impossible or too rare to reach the requested number of samples within the budget."""

    def __init__(self, problem: str, *, drawn: int = 0, accepted: int = 0) -> None:
        super().__init__(problem)
        self.drawn = drawn
        self.accepted = accepted


# =========================================================================== reading clinic data


@dataclass(frozen=True)
class ClinicTable:
    """A clinic CSV as read: codes (n, M) with -1 where blank, and the special codes as found."""

    labels: tuple[str, ...]
    codes: np.ndarray  # int16; -1 = blank; 7/8/9 = special code
    ignored_columns: tuple[str, ...]
    source: str
    synthetic: bool = False  # the file's name or a comment line says SYNTHETIC

    @property
    def n(self) -> int:
        return int(self.codes.shape[0])


SYNTHETIC_LABEL = "SYNTHETIC DATA - not real children"


def _says_synthetic(path: Path, comments: Sequence[str]) -> bool:
    """True when the CSV's file name or one of its comment lines says it is synthetic."""
    return "synthetic" in path.name.lower() or any("synthetic" in line.lower() for line in comments)


def provenance_note(source: str, synthetic: bool) -> dict[str, Any]:
    """What a model records of where its aggregates came from: the CSV's file name (never a row)."""
    note: dict[str, Any] = {"source": source, "synthetic": synthetic}
    if synthetic:
        note["label"] = SYNTHETIC_LABEL
    return note


def _sniff_delimiter(header_line: str) -> str:
    return ";" if header_line.count(";") > header_line.count(",") else ","


def _parse_code(text: str, label: str, max_code: int, path: Path, line: int) -> int:
    token = text.strip()
    if token.upper() in MISSING_TOKENS:
        return -1
    where = f"line {line}, column {label}"
    try:
        number = float(token)
    except ValueError:
        raise UserError(
            f"{token!r} is not an ADOS code (whole number 0–{max_code}, a special code 7/8/9, or blank)",
            file=path,
            where=where,
        ) from None
    if not math.isfinite(number) or number != int(number):
        raise UserError(
            f"{token!r} is not a whole number: ADOS codes are 0–{max_code} (or special 7/8/9, or blank)",
            file=path,
            where=where,
        )
    code = int(number)
    if code in ados.SPECIAL_CODES and code > max_code:
        return code
    if not 0 <= code <= max_code:
        raise UserError(
            f"code {code} is out of range: {label} takes 0–{max_code} (table A.3) or a special code 7/8/9",
            file=path,
            where=where,
        )
    return code


def _check_header(columns: list[str], path: Path, line: int) -> tuple[list[int], list[str], list[str]]:
    """Indices and labels of the feature columns, and the ignored non-feature columns."""
    feature_idx: list[int] = []
    labels: list[str] = []
    ignored: list[str] = []
    seen: set[str] = set()
    for i, raw in enumerate(columns):
        name = raw.strip().upper()
        if not name:
            raise UserError(f"column {i + 1} has no name", file=path, where=f"line {line}")
        if name in seen:
            raise UserError(f"column {name} appears twice", file=path, where=f"line {line}")
        seen.add(name)
        if name in NON_FEATURE_COLUMNS:
            ignored.append(name)
            continue
        if name not in ados.LABELS:
            hint = ados.label_for_item(name)
            extra = f" (ADOS item {name} is labelled {hint} in table A.3)" if hint else ""
            raise UserError(
                f"unknown column {raw.strip()!r}{extra}: columns must be table A.3 labels "
                f"({', '.join(ados.LABELS)}) or one of {', '.join(sorted(NON_FEATURE_COLUMNS))}, which are ignored",
                file=path,
                where=f"line {line}",
            )
        feature_idx.append(i)
        labels.append(name)
    if len(labels) < 2:
        raise UserError("at least two feature columns (table A.3 labels) are needed", file=path, where=f"line {line}")
    return feature_idx, labels, ignored


def read_clinic_csv(path: str | Path) -> ClinicTable:
    """Read and check a table of ADOS Module 1 codes, one child a row, columns named by table A.3.

    Lines starting with ``#`` are comments. Blanks (also NA, N/A, NaN, '.') and the special codes
    7, 8, 9 are kept as found (-1 for blank); any other value outside the feature's range of
    table A.3 is an error naming its line and column. Columns ID, AGE, SEX, GENDER, LANGUAGE are
    read past and never stored.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise UserError(f"cannot read clinic table: {exc.strerror}", file=path) from None
    except UnicodeDecodeError:
        raise UserError("not a text (UTF-8) CSV file", file=path) from None
    all_lines = text.splitlines()
    lines = [
        (n, line) for n, line in enumerate(all_lines, start=1) if line.strip() and not line.lstrip().startswith("#")
    ]
    comments = [line for line in all_lines if line.lstrip().startswith("#")]
    if not lines:
        raise UserError("empty clinic table: expected a header of table A.3 labels, then one child a row", file=path)
    header_no, header_line = lines[0]
    delimiter = _sniff_delimiter(header_line)
    columns = next(csv.reader([header_line], delimiter=delimiter))
    feature_idx, labels, ignored = _check_header(columns, path, header_no)
    max_codes = [ados.feature(label).max_code for label in labels]
    rows: list[list[int]] = []
    for n, line in lines[1:]:
        cells = next(csv.reader([line], delimiter=delimiter))
        if len(cells) != len(columns):
            raise UserError(
                f"{len(cells)} cells, but the header has {len(columns)} columns", file=path, where=f"line {n}"
            )
        rows.append(
            [
                _parse_code(cells[i], label, mx, path, n)
                for i, label, mx in zip(feature_idx, labels, max_codes, strict=True)
            ]
        )
    if len(rows) < MIN_CHILDREN:
        raise UserError(
            f"{len(rows)} children; at least {MIN_CHILDREN} are needed (correlations from fewer are noise, "
            "and the aggregates of very few children come close to revealing them)",
            file=path,
        )
    order = sorted(range(len(labels)), key=lambda k: ados.LABELS.index(labels[k]))  # table A.3 order
    codes = np.array(rows, dtype=np.int16)[:, order]
    return ClinicTable(
        tuple(labels[k] for k in order), codes, tuple(ignored), str(path), _says_synthetic(path, comments)
    )


@dataclass(frozen=True)
class Preprocessing:
    """What §4.2.1's handling did: per feature, blanks and special codes replaced by random codes."""

    blanks: dict[str, int]
    special: dict[str, dict[int, int]]
    seed: int | None

    @property
    def replaced(self) -> int:
        return sum(self.blanks.values()) + sum(sum(v.values()) for v in self.special.values())

    def as_json(self) -> dict[str, Any]:
        return {
            "method": "blanks and special codes replaced by uniformly random codes in the feature's range (thesis §4.2.1)",
            "blanks": self.blanks,
            "special_codes": {k: {str(c): n for c, n in v.items()} for k, v in self.special.items()},
            "seed": self.seed,
        }


def replace_missing(table: ClinicTable, seed: int | None = 0) -> tuple[np.ndarray, Preprocessing]:
    """§4.2.1: replace blanks and special codes with uniformly random codes in range; report counts."""
    rng = np.random.default_rng(seed)
    codes = table.codes.copy()
    blanks: dict[str, int] = {}
    special: dict[str, dict[int, int]] = {}
    for j, label in enumerate(table.labels):
        column = codes[:, j]
        bad = (column < 0) | (column > ados.feature(label).max_code)
        if not bad.any():
            continue
        if bad.all():
            raise UserError(
                f"column {label} has no valid code at all (only blanks or special codes)", file=table.source
            )
        n_blank = int((column < 0).sum())
        if n_blank:
            blanks[label] = n_blank
        found = {int(c): int((column == c).sum()) for c in sorted(ados.SPECIAL_CODES) if (column == c).any()}
        if found:
            special[label] = found
        column[bad] = rng.integers(0, ados.feature(label).max_code + 1, size=int(bad.sum()))
    return codes, Preprocessing(blanks, special, seed)


# =========================================================================== the model


@dataclass(frozen=True)
class ProfileModel:
    """What DB-MMS needs of a clinic's data: per-feature marginals and the correlation matrix.

    `correlation` is Pearson's on the codes: the quantity mean mapping reproduces. `spearman`
    (as in the thesis' fig. 4.4) is kept for reporting only.
    """

    labels: tuple[str, ...]
    marginals: tuple[tuple[float, ...], ...]  # P(code = 0..max_code) per feature
    correlation: np.ndarray
    spearman: np.ndarray
    n_children: int
    constant: tuple[str, ...] = ()
    preprocessing: dict[str, Any] = field(default_factory=dict)
    source: str = ""  # the clinic CSV's file name (provenance; never its rows)
    synthetic: bool = False

    @property
    def provenance(self) -> dict[str, Any]:
        return provenance_note(self.source, self.synthetic)

    def provenance_line(self) -> str:
        """'fitted on X.csv (N children)', with the SYNTHETIC label when the data were synthetic."""
        where = f"fitted on {self.source}" if self.source else "fitted on an unnamed table"
        label = f" - {SYNTHETIC_LABEL}" if self.synthetic else ""
        return f"{where} ({self.n_children} children){label}"

    @property
    def max_codes(self) -> tuple[int, ...]:
        return tuple(len(p) - 1 for p in self.marginals)

    def index(self, label: str) -> int:
        return self.labels.index(label)

    def marginals_for(self, which: str) -> list[np.ndarray]:
        """The marginals to sample with: 'data' (the clinic's) or 'uniform' over each range (algorithm 5)."""
        if which == "data":
            return [np.asarray(p, dtype=float) for p in self.marginals]
        if which == "uniform":
            return [np.full(len(p), 1.0 / len(p)) for p in self.marginals]
        raise UserError(f"marginals must be 'data' or 'uniform', not {which!r}")

    def to_json(self) -> dict[str, Any]:
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "instrument": "ADOS-2 Module 1 (thesis table A.3 labels)",
            "note": "aggregates only: marginals and correlations of the clinic's codes; no child's row is stored",
            "provenance": self.provenance,
            "n_children": self.n_children,
            "features": [
                {"label": label, "max_code": len(p) - 1, "marginal": [round(x, 12) for x in p]}
                for label, p in zip(self.labels, self.marginals, strict=True)
            ],
            "correlation": {"method": "pearson", "matrix": np.round(self.correlation, 12).tolist()},
            "spearman": {"method": "spearman (reporting only)", "matrix": np.round(self.spearman, 12).tolist()},
            "constant_features": list(self.constant),
            "preprocessing": self.preprocessing,
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n", encoding="utf-8")


def _correlations(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[int]]:
    from scipy.stats import rankdata

    x = codes.astype(float)
    constant = [j for j in range(x.shape[1]) if np.ptp(x[:, j]) == 0]

    def corr(values: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.corrcoef(values, rowvar=False)
        c = np.nan_to_num(c, nan=0.0)
        np.fill_diagonal(c, 1.0)
        clipped: np.ndarray = np.clip((c + c.T) / 2, -1.0, 1.0)
        return clipped

    return corr(x), corr(np.apply_along_axis(rankdata, 0, x)), constant


def fit_model(
    codes: np.ndarray,
    labels: Sequence[str],
    *,
    preprocessing: dict[str, Any] | None = None,
    source: str = "",
    synthetic: bool = False,
) -> ProfileModel:
    """Marginals and correlations of complete codes (n, M) whose columns are table A.3 `labels`."""
    codes = np.asarray(codes)
    labels = tuple(labels)
    marginals = []
    for j, label in enumerate(labels):
        counts = np.bincount(codes[:, j], minlength=ados.feature(label).max_code + 1)
        marginals.append(tuple(float(c) / codes.shape[0] for c in counts))
    pearson, spearman, constant = _correlations(codes)
    return ProfileModel(
        labels,
        tuple(marginals),
        pearson,
        spearman,
        int(codes.shape[0]),
        tuple(labels[j] for j in constant),
        preprocessing or {},
        source,
        synthetic,
    )


@dataclass(frozen=True)
class ClinicFit:
    model: ProfileModel
    table: ClinicTable
    preprocessing: Preprocessing

    def report_lines(self) -> list[str]:
        t, p = self.table, self.preprocessing
        lines = [f"{t.n} children, {len(t.labels)} features: {' '.join(t.labels)}"]
        if t.synthetic:
            lines.append(f"{SYNTHETIC_LABEL} (the CSV says so; the model is labelled synthetic)")
        if t.ignored_columns:
            lines.append(f"ignored columns (not stored): {', '.join(t.ignored_columns)}")
        if p.replaced:
            lines.append(f"§4.2.1 handling: {p.replaced} entries replaced by random codes in range (seed {p.seed})")
            for label in t.labels:
                parts = []
                if label in p.blanks:
                    parts.append(f"{p.blanks[label]} blank")
                for code, count in p.special.get(label, {}).items():
                    parts.append(f"{count} special code {code}")
                if parts:
                    lines.append(f"  {label}: {', '.join(parts)}")
            heavy = [lb for lb in t.labels if (p.blanks.get(lb, 0) + sum(p.special.get(lb, {}).values())) > 0.2 * t.n]
            if heavy:
                lines.append(
                    f"warning: more than 20% replaced in {', '.join(heavy)}: their correlations are diluted towards 0"
                )
        else:
            lines.append("no blanks or special codes")
        if self.model.constant:
            lines.append(f"warning: constant in the data (correlations set to 0): {', '.join(self.model.constant)}")
        return lines


def fit_csv(path: str | Path, *, seed: int | None = 0) -> ClinicFit:
    """Read a clinic CSV, apply §4.2.1's handling, and fit the model (marginals + correlations)."""
    table = read_clinic_csv(path)
    codes, prep = replace_missing(table, seed)
    model = fit_model(
        codes, table.labels, preprocessing=prep.as_json(), source=Path(path).name, synthetic=table.synthetic
    )
    return ClinicFit(model, table, prep)


def _matrix(value: Any, m: int, path: Path, key: str) -> np.ndarray:
    matrix = value.get("matrix") if isinstance(value, dict) else value
    try:
        array = np.array(matrix, dtype=float)
    except (TypeError, ValueError):
        raise UserError(f"{key} is not a numeric matrix", file=path, where=key) from None
    if array.shape != (m, m) or not np.all(np.isfinite(array)):
        raise UserError(f"{key} must be a {m}×{m} matrix of numbers", file=path, where=key)
    if (
        not np.allclose(array, array.T, atol=1e-9)
        or not np.allclose(np.diag(array), 1)
        or np.abs(array).max() > 1 + 1e-9
    ):
        raise UserError(
            f"{key} is not a correlation matrix (symmetric, unit diagonal, entries in [-1, 1])", file=path, where=key
        )
    return array


def load_model(path: str | Path) -> ProfileModel:
    """Read a model written by `ProfileModel.save` (``profiles fit``), checking it."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"cannot read profile model: {exc.strerror}", file=path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"not a JSON profile model ({exc})", file=path) from None
    if not isinstance(data, dict) or data.get("format") != MODEL_FORMAT:
        raise UserError(
            f'not a profile model (expected "format": "{MODEL_FORMAT}"; make one with `nao-session profiles fit`)',
            file=path,
        )
    if data.get("version") != MODEL_VERSION:
        raise UserError(f"unsupported model version {data.get('version')!r}", file=path, where="version")
    features = data.get("features")
    if not isinstance(features, list) or len(features) < 2:
        raise UserError("features must list at least two features", file=path, where="features")
    labels, marginals = [], []
    for i, f in enumerate(features):
        where = f"features[{i}]"
        if not isinstance(f, dict) or f.get("label") not in ados.LABELS:
            raise UserError("each feature needs a table A.3 label", file=path, where=where)
        label = f["label"]
        p = f.get("marginal")
        mx = ados.feature(label).max_code
        if (
            not isinstance(p, list)
            or len(p) != mx + 1
            or not all(isinstance(x, (int, float)) and x >= 0 for x in p)
            or abs(sum(p) - 1) > 1e-6
        ):
            raise UserError(
                f"marginal of {label} must be {mx + 1} probabilities summing to 1", file=path, where=f"{where}.marginal"
            )
        if label in labels:
            raise UserError(f"{label} appears twice", file=path, where=where)
        labels.append(label)
        marginals.append(tuple(float(x) / sum(p) for x in p))
    m = len(labels)
    correlation = _matrix(data.get("correlation"), m, path, "correlation")
    spearman = _matrix(data.get("spearman", np.eye(m).tolist()), m, path, "spearman")
    n = data.get("n_children")
    source, synthetic = _read_provenance(data.get("provenance"), path)
    return ProfileModel(
        tuple(labels),
        tuple(marginals),
        correlation,
        spearman,
        int(n) if isinstance(n, int) else 0,
        tuple(data.get("constant_features", [])),
        data.get("preprocessing", {}),
        source,
        synthetic,
    )


def _read_provenance(value: Any, path: Path) -> tuple[str, bool]:
    """(source CSV name, synthetic) of a model's provenance note; models written before it have none."""
    if value is None:
        return "", False
    if (
        not isinstance(value, dict)
        or not isinstance(value.get("source", ""), str)
        or not isinstance(value.get("synthetic", False), bool)
    ):
        raise UserError(
            'provenance must be {"source": "CSV name", "synthetic": true|false}', file=path, where="provenance"
        )
    return value.get("source", ""), value.get("synthetic", False)


# =========================================================================== mean mapping


def bvn_cdf(h: np.ndarray, k: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """P(X ≤ h, Y ≤ k) for standard bivariate normals with correlation rho (vectorised, exact).

    Owen's (1956) formula with Owen's T function; closed forms at rho = ±1.
    """
    from scipy.special import ndtr, owens_t

    h, k, rho = np.broadcast_arrays(np.asarray(h, float), np.asarray(k, float), np.asarray(rho, float))
    out = np.empty(h.shape)
    hi = rho >= 1.0
    lo = rho <= -1.0
    mid = ~(hi | lo)
    out[hi] = ndtr(np.minimum(h[hi], k[hi]))
    out[lo] = np.maximum(ndtr(h[lo]) + ndtr(k[lo]) - 1.0, 0.0)
    hm = np.where(h[mid] == 0.0, 1e-15, h[mid])  # the formula is continuous; avoid 0/0
    km = np.where(k[mid] == 0.0, 1e-15, k[mid])
    r = rho[mid]
    s = np.sqrt((1.0 - r) * (1.0 + r))
    beta = np.where(hm * km > 0, 0.0, 0.5)
    out[mid] = (
        0.5 * (ndtr(hm) + ndtr(km))
        - owens_t(hm, (km - r * hm) / (hm * s))
        - owens_t(km, (hm - r * km) / (km * s))
        - beta
    )
    return np.clip(out, 0.0, 1.0)


def thresholds(marginal: np.ndarray) -> np.ndarray:
    """Gaussian cut points: code c is drawn when t[c-1] < z ≤ t[c] (step 1 of mean mapping)."""
    from scipy.special import ndtri

    cumulative = np.cumsum(marginal)[:-1]
    cuts: np.ndarray = ndtri(np.clip(cumulative, 0.0, 1.0))  # a ufunc: typed as returning Any
    return cuts


def _moments(marginal: np.ndarray) -> tuple[float, float]:
    values = np.arange(len(marginal))
    mean = float(values @ marginal)
    return mean, float(np.sqrt(max(((values - mean) ** 2) @ marginal, 0.0)))


def nearest_correlation(
    a: np.ndarray, *, tol: float = 1e-10, max_iter: int = 1000, eig_floor: float = 1e-8
) -> np.ndarray:
    """Nearest correlation matrix (Higham 2002, alternating projections with Dykstra's correction),
    then eigenvalues floored at ``eig_floor × the largest`` and the diagonal rescaled to 1, as
    ``Matrix::nearPD(corr = TRUE)`` does, so the result is strictly positive definite."""
    y = (a + a.T) / 2
    ds = np.zeros_like(y)
    for _ in range(max_iter):
        r = y - ds
        w, v = np.linalg.eigh(r)
        x = (v * np.maximum(w, 0.0)) @ v.T
        ds = x - r
        y_new = x.copy()
        np.fill_diagonal(y_new, 1.0)
        if np.linalg.norm(y_new - y, "fro") <= tol * max(1.0, float(np.linalg.norm(y, "fro"))):
            y = y_new
            break
        y = y_new
    w, v = np.linalg.eigh((y + y.T) / 2)
    w = np.maximum(w, eig_floor * w.max())
    y = (v * w) @ v.T
    d = np.sqrt(np.diag(y))
    y = y / np.outer(d, d)
    symmetric: np.ndarray = (y + y.T) / 2
    return symmetric


@dataclass(frozen=True)
class MeanMappingParams:
    """Everything sampling needs, computed once (algorithm 5, line 4)."""

    labels: tuple[str, ...]
    marginals: tuple[np.ndarray, ...]
    cuts: tuple[np.ndarray, ...]
    latent: np.ndarray
    cholesky: np.ndarray
    target: np.ndarray
    clipped: tuple[tuple[str, str, float, float], ...]  # (a, b, target, reachable bound)
    repaired: bool
    repair_change: float  # max |Δ| to the latent matrix made positive definite

    def summary(self) -> dict[str, Any]:
        return {
            "latent_repaired_to_positive_definite": self.repaired,
            "latent_max_change": round(self.repair_change, 6),
            "unreachable_pairs": [
                {"pair": [a, b], "target": round(t, 4), "reachable": round(r, 4)} for a, b, t, r in self.clipped
            ],
        }


def _pair_covariance_grid(
    ti: np.ndarray, tj: np.ndarray, fi: np.ndarray, fj: np.ndarray, grid: np.ndarray
) -> np.ndarray:
    """Cov(X_i, X_j) of the discretised pair for every latent correlation in `grid`, for a stack of
    pairs: ti (P, a), tj (P, b), fi (P, a), fj (P, b) → (P, G). Uses Cov = Σ_cd Φ2(t_c, t_d; r) − F_c F_d."""
    h = np.clip(ti, -9.0, 9.0)[:, :, None, None]
    k = np.clip(tj, -9.0, 9.0)[:, None, :, None]
    r = grid[None, None, None, :]
    phi2 = bvn_cdf(h, k, r)
    cov: np.ndarray = phi2.sum(axis=(1, 2)) - (fi.sum(axis=1) * fj.sum(axis=1))[:, None]
    return cov


def mean_mapping_params(
    correlation: np.ndarray, marginals: Sequence[np.ndarray], labels: Sequence[str]
) -> MeanMappingParams:
    """Steps 1 and 2 of mean mapping: thresholds, and the latent correlation matrix by interpolation."""
    m = len(marginals)
    marginals = tuple(np.asarray(p, float) / np.sum(p) for p in marginals)
    cuts = tuple(thresholds(p) for p in marginals)
    cumul = tuple(np.cumsum(p)[:-1] for p in marginals)
    sds = [_moments(p)[1] for p in marginals]
    grid = np.linspace(-1.0, 1.0, GRID_SIZE)
    latent = np.eye(m)
    clipped: list[tuple[str, str, float, float]] = []
    pairs = [(i, j) for i in range(m) for j in range(i + 1, m) if sds[i] > 0 and sds[j] > 0]
    by_shape: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for i, j in pairs:
        by_shape.setdefault((len(cuts[i]), len(cuts[j])), []).append((i, j))
    for group in by_shape.values():
        ti = np.array([cuts[i] for i, _ in group])
        tj = np.array([cuts[j] for _, j in group])
        fi = np.array([cumul[i] for i, _ in group])
        fj = np.array([cumul[j] for _, j in group])
        covs = _pair_covariance_grid(ti, tj, fi, fj, grid)
        for (i, j), cov in zip(group, covs, strict=True):  # covs has one row per pair of the group
            target = correlation[i, j] * sds[i] * sds[j]
            cov = np.maximum.accumulate(cov)  # monotone in r (Slepian); guards rounding
            if target <= cov[0] or target >= cov[-1]:
                bound = cov[0] if target <= cov[0] else cov[-1]
                r = -1.0 if target <= cov[0] else 1.0
                if abs(target - bound) > 1e-9:
                    clipped.append((labels[i], labels[j], float(correlation[i, j]), float(bound / (sds[i] * sds[j]))))
            else:
                r = float(np.interp(target, cov, grid))
            latent[i, j] = latent[j, i] = r
    repaired = False
    change = 0.0
    if np.linalg.eigvalsh(latent).min() < 1e-8:
        fixed = nearest_correlation(latent)
        change = float(np.abs(fixed - latent).max())
        latent, repaired = fixed, True
    return MeanMappingParams(
        tuple(labels),
        marginals,
        cuts,
        latent,
        np.linalg.cholesky(latent),
        np.asarray(correlation, float),
        tuple(clipped),
        repaired,
        change,
    )


def _cut(z: np.ndarray, cuts: Sequence[np.ndarray]) -> np.ndarray:
    """Latent rows (k, n) → codes (k, n): the number of thresholds below each value."""
    out = np.zeros(z.shape, dtype=np.int8)
    for j, cut in enumerate(cuts):
        row = out[j]
        for t in np.asarray(cut, dtype=np.float32):
            row += z[j] > t
    return out


def mean_mapping_sample(params: MeanMappingParams, n: int, rng: np.random.Generator) -> np.ndarray:
    """Steps 3 and 4: latent normals with the latent correlation, cut at the thresholds → (n, M) int8.

    Works feature-major (M, n) for speed and returns the transposed view.
    """
    m = len(params.labels)
    z = params.cholesky.astype(np.float32) @ rng.standard_normal((m, n), dtype=np.float32)
    return _cut(z, params.cuts).T


@dataclass(frozen=True)
class _StagedSampler:
    """Mean mapping in two stages when ψ reads only some features (`columns`): with those features
    first, the Cholesky factor is lower triangular, so their latent values need only their own
    normals. The other features are drawn for accepted vectors only, from the same joint law."""

    head: tuple[int, ...]
    rest: tuple[int, ...]
    chol: np.ndarray  # float32, of the latent matrix permuted head + rest
    cuts: tuple[np.ndarray, ...]

    @classmethod
    def build(cls, params: MeanMappingParams, head: Sequence[int]) -> _StagedSampler:
        rest = tuple(j for j in range(len(params.labels)) if j not in set(head))
        perm = [*head, *rest]
        chol = np.linalg.cholesky(params.latent[np.ix_(perm, perm)]).astype(np.float32)
        return cls(tuple(head), rest, chol, tuple(params.cuts[j] for j in perm))

    def draw_head(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        k = len(self.head)
        e = rng.standard_normal((k, n), dtype=np.float32)
        return e, _cut(self.chol[:k, :k] @ e, self.cuts[:k])

    def complete(self, e_head: np.ndarray, codes_head: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        k, n = e_head.shape
        out = np.empty((len(self.head) + len(self.rest), n), dtype=np.int8)
        out[list(self.head)] = codes_head
        if self.rest:
            e_rest = rng.standard_normal((len(self.rest), n), dtype=np.float32)
            z_rest = self.chol[k:, :k] @ e_head + self.chol[k:, k:] @ e_rest
            out[list(self.rest)] = _cut(z_rest, self.cuts[k:])
        return out.T


# =========================================================================== descriptor constraint ψ


class Constraint(Protocol):
    """ψ(f, D): a Boolean per sampled vector."""

    def __call__(self, codes: np.ndarray, labels: Sequence[str]) -> np.ndarray: ...

    def describe(self) -> str: ...


@dataclass(frozen=True)
class TotalRange:
    """ψ: Σ_min ≤ total ≤ Σ_max under the Module 1 algorithm of `language` ('none', 'some', or
    'auto': per vector, by its LANG code, as the ADOS-2 chooses the algorithm)."""

    language: str
    lo: int
    hi: int

    def __post_init__(self) -> None:
        if self.language not in (*ados.LANGUAGES, "auto"):
            raise UserError(f"language must be none, some or auto, not {self.language!r}")
        if not 0 <= self.lo <= self.hi <= 28:
            raise UserError(f"total range {self.lo}-{self.hi} must lie within 0-28 with min ≤ max")

    def __call__(self, codes: np.ndarray, labels: Sequence[str]) -> np.ndarray:
        totals = ados.score_matrix(codes, labels, self.language)[:, 0]
        return (totals >= self.lo) & (totals <= self.hi)

    def columns(self, labels: Sequence[str]) -> list[int]:
        """Indices of the features ψ reads (lets `db_mms` draw the others only for accepted vectors)."""
        needed = set(
            ados.algorithm_items(ados.UNION) if self.language == "auto" else ados.algorithm_items(self.language)
        )
        if self.language == "auto":
            needed.add("LANG")
        return [j for j, label in enumerate(labels) if label in needed]

    def describe(self) -> str:
        span = f"= {self.lo}" if self.lo == self.hi else f"in {self.lo}–{self.hi}"
        return f"total ({self.language}) {span}"

    def check_reachable(self, labels: Sequence[str], marginals: Sequence[np.ndarray]) -> None:
        """Raise `RareConstraintError` if no vector the marginals allow can satisfy ψ."""
        languages = ados.LANGUAGES if self.language == "auto" else (self.language,)
        support = {label: np.flatnonzero(np.asarray(p) > 0) for label, p in zip(labels, marginals, strict=True)}
        for language in languages:
            items = ados.algorithm_items(language)
            missing = [x for x in items if x not in support]
            if missing:
                raise UserError(
                    f"the model lacks {', '.join(missing)}, which the '{language}' algorithm needs for a total"
                )
        spans = []
        for language in languages:
            items = ados.algorithm_items(language)
            spans.append(
                (sum(min(int(support[x].min()), 2) for x in items), sum(min(int(support[x].max()), 2) for x in items))
            )
        if all(hi < self.lo or lo > self.hi for lo, hi in spans):
            reach = ", ".join(f"{a}–{b}" for a, b in spans)
            raise RareConstraintError(
                f"ψ is impossible: with these marginals the total can only be {reach}, not {self.lo}–{self.hi}"
            )


def parse_total_range(text: str | int | tuple[int, int] | Sequence[int]) -> tuple[int, int]:
    """'12-16', '14', 14 or (12, 16) → (12, 16)."""
    if isinstance(text, int):
        return text, text
    if not isinstance(text, str):
        lo, hi = (int(x) for x in text)
        return lo, hi
    parts = text.strip().replace("–", "-").split("-")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise UserError(f"total range must look like A-B or A (whole numbers 0-28), not {text!r}") from None
    if len(values) not in (1, 2):
        raise UserError(f"total range must look like A-B, not {text!r}")
    lo, hi = values[0], values[-1]
    if not 0 <= lo <= hi <= 28:  # checked here too, so a --profile names the option (TotalRange checks again)
        raise UserError(f"total range {text.strip()!r} must lie within 0-28 with min ≤ max")
    return lo, hi


# =========================================================================== DB-MMS


@dataclass(frozen=True)
class SampleResult:
    labels: tuple[str, ...]
    codes: np.ndarray  # (m, M) int8, every row satisfying ψ
    drawn: int
    accepted_in_draws: int
    constraint: str | None
    marginals: str
    params: MeanMappingParams

    @property
    def acceptance_rate(self) -> float:
        return self.accepted_in_draws / self.drawn if self.drawn else 1.0

    def rows(self) -> list[dict[str, int]]:
        return [dict(zip(self.labels, map(int, row), strict=True)) for row in self.codes]


def _as_rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def db_mms(
    model: ProfileModel,
    m: int,
    psi: Constraint | Callable[[np.ndarray, Sequence[str]], np.ndarray] | None = None,
    *,
    marginals: str = "uniform",
    seed: int | np.random.Generator | None = None,
    max_draws: int = DEFAULT_MAX_DRAWS,
    params: MeanMappingParams | None = None,
    first_batch: int | None = None,
) -> SampleResult:
    """Algorithm 5: m feature vectors with the model's correlations that satisfy ψ.

    Draws in batches sized from the running acceptance rate. Raises `RareConstraintError` when ψ
    is impossible under the marginals, or when (after a pilot of `PILOT_DRAWS`) reaching m would
    take more than `max_draws` draws — instead of looping. `first_batch` sizes the first draw
    (default: enough for thousands of samples); ADOS-Sim, which wants one vector at a time, draws
    a small first batch and lets the running acceptance rate size the next ones.
    """
    if m < 1:
        raise UserError(f"the number of samples must be at least 1, not {m}")
    rng = _as_rng(seed)
    if params is None:
        params = mean_mapping_params(model.correlation, model.marginals_for(marginals), model.labels)
    labels = params.labels
    if psi is not None and hasattr(psi, "check_reachable"):
        psi.check_reachable(labels, params.marginals)
    describe = (
        psi.describe() if psi is not None and hasattr(psi, "describe") else ("custom ψ" if psi is not None else None)
    )
    if psi is None:
        chunks = [mean_mapping_sample(params, min(250_000, m - start), rng) for start in range(0, m, 250_000)]
        codes = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
        return SampleResult(labels, codes, m, m, None, marginals, params)
    head = list(psi.columns(labels)) if hasattr(psi, "columns") else list(range(len(labels)))
    staged = _StagedSampler.build(params, head)
    head_labels = [labels[j] for j in head]
    kept: list[np.ndarray] = []
    accepted = drawn = 0
    batch = min(first_batch or max(4 * m, 20_000), 250_000, max_draws)
    while accepted < m:
        e_head, codes_head = staged.draw_head(batch, rng)
        ok = np.asarray(psi(codes_head.T, head_labels), dtype=bool)
        drawn += batch
        hits = int(ok.sum())
        if hits:
            kept.append(staged.complete(e_head[:, ok], codes_head[:, ok], rng))
            accepted += hits
        if accepted >= m:
            break
        rate = accepted / drawn
        projected = drawn + ((m - accepted) / rate if rate > 0 else math.inf)
        if drawn >= max_draws or (drawn >= PILOT_DRAWS and projected > max_draws):
            how = f"about {projected:,.0f} draws" if math.isfinite(projected) else "more draws than any budget"
            raise RareConstraintError(
                f"ψ ({describe}) is too rare: {accepted:,} of {drawn:,} draws accepted (rate {rate:.2g}); "
                f"{m:,} samples would take {how}, over the budget of {max_draws:,}. "
                "Widen the total range, change the marginals, or raise the budget.",
                drawn=drawn,
                accepted=accepted,
            )
        need = (m - accepted) / rate * 1.2 if rate > 0 else 4 * batch
        batch = int(min(max(need, 20_000), 250_000, max_draws - drawn))
    return SampleResult(labels, np.concatenate(kept)[:m], drawn, accepted, describe, marginals, params)


def sample_correlation_rmse(codes: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """RMSE and max |error| of the sample (Pearson) correlation against `target`, off-diagonal (fig. 4.5)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.nan_to_num(np.corrcoef(codes.astype(float), rowvar=False))
    iu = np.triu_indices(target.shape[0], 1)
    err = c[iu] - target[iu]
    return float(np.sqrt(np.mean(err**2))), float(np.abs(err).max())


# =========================================================================== data-driven descriptors (§4.5.1)


@dataclass(frozen=True)
class KMeansResult:
    centroids: np.ndarray  # (k, d), ordered by increasing coordinate sum
    labels: np.ndarray  # (n,) class of each point
    cost: float  # Σ L1 distance to the own centroid
    sizes: tuple[int, ...]


def _l1(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    distances: np.ndarray = np.abs(points[:, None, :] - centres[None, :, :]).sum(axis=2)
    return distances


def _kmeanspp(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    centres = [points[rng.integers(len(points))]]
    nearest = _l1(points, np.array(centres))[:, 0]
    for _ in range(1, k):
        total = nearest.sum()
        idx = rng.integers(len(points)) if total == 0 else rng.choice(len(points), p=nearest / total)
        centres.append(points[idx])
        nearest = np.minimum(nearest, np.abs(points - points[idx]).sum(axis=1))
    return np.array(centres, dtype=float)


def kmeans_l1(
    points: np.ndarray, k: int, *, trials: int = 100, max_iter: int = 1000, seed: int | None = 0
) -> KMeansResult:
    """K-means with L1 distance (so centroids are component-wise medians, as MATLAB's 'cityblock'),
    k-means++ starts (probability ∝ L1 distance), best of `trials` runs."""
    points = np.asarray(points, dtype=float)
    if k < 1:
        raise UserError(f"--k must be at least 1, not {k}")
    if len(np.unique(points, axis=0)) < k:
        raise UserError(f"only {len(np.unique(points, axis=0))} distinct points: cannot form {k} classes")
    rng = np.random.default_rng(seed)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for _ in range(max(1, trials)):
        centres = _kmeanspp(points, k, rng)
        assign = np.full(len(points), -1)
        for _ in range(max_iter):
            dist = _l1(points, centres)
            new = dist.argmin(axis=1)
            if np.array_equal(new, assign):
                break
            assign = new
            for c in range(k):
                members = points[assign == c]
                if len(members):
                    centres[c] = np.median(members, axis=0)
                else:  # empty class: restart it at the point farthest from its centroid
                    far = dist[np.arange(len(points)), assign].argmax()
                    centres[c] = points[far]
                    assign[far] = c
        cost = float(_l1(points, centres)[np.arange(len(points)), assign].sum())
        if best is None or cost < best[0] - 1e-12:
            best = (cost, centres.copy(), assign.copy())
    assert best is not None  # the first of the max(1, trials) runs always sets it
    cost, centres, assign = best
    order = np.lexsort((centres[:, 0], centres.sum(axis=1)))
    remap = np.empty(k, dtype=int)
    remap[order] = np.arange(k)
    labels = remap[assign]
    return KMeansResult(centres[order], labels, cost, tuple(int((labels == c).sum()) for c in range(k)))


def subtotal_points(codes: np.ndarray, labels: Sequence[str], language: str) -> np.ndarray:
    """(n, 3) Comm., Soc., RRB per child, for `language` in none, some, union (table 4.2's 16) or auto."""
    try:
        return ados.score_matrix(codes, labels, language)[:, 1:].astype(float)
    except ValueError as exc:
        raise UserError(str(exc)) from None


# =========================================================================== the receiver scenario


def parse_sampled_profile(spec: str) -> tuple[Path, tuple[int, int] | None]:
    """``sampled:MODEL.json[,total=A-B]`` → (model path, total range or None)."""
    if not spec.startswith("sampled:"):
        raise UserError(f"a sampled profile looks like sampled:MODEL.json[,total=A-B], not {spec!r}")
    path, *options = spec[len("sampled:") :].split(",")
    if not path:
        raise UserError("sampled: needs a model file, e.g. sampled:clinic.model.json")
    total: tuple[int, int] | None = None
    for option in options:
        key, _, value = option.partition("=")
        if key.strip() != "total" or not value:
            raise UserError(f"unknown option {option!r} in {spec!r} (only total=A-B)")
        total = parse_total_range(value)
    return Path(path), total


def receiver_profile_from_sample(
    model_path: str | Path,
    total_range: str | int | tuple[int, int] | None = None,
    seed: int | np.random.Generator | None = None,
    *,
    language: str = "auto",
    marginals: str = "uniform",
) -> dict[str, Any]:
    """One DB-MMS child for the receiver tasks (chapter 5): its RNA, RJA, LANG, PNT (0–3).

    The four features are Module 1 items B6 (RNA, Response to Name, 0–3), B11 (RJA, Response to
    Joint Attention, 0–3), A1 (LANG, Overall Level of Non-echoed Language, 0–4, capped at 3 for
    the robot's four LANG behaviours) and A7 (PNT, Pointing, 0–3). With `total_range`, ψ is the
    total under `language` ('auto' picks the algorithm from the sampled LANG, as the ADOS-2 does).
    Returns the four values plus the full vector, its total/subtotals and the acceptance rate.
    """
    model = load_model(model_path)
    missing = [x for x in RECEIVER_FEATURES if x not in model.labels]
    if missing:
        raise UserError(f"the model lacks {', '.join(missing)}, which the receiver profile needs", file=model_path)
    psi = TotalRange(language, *parse_total_range(total_range)) if total_range is not None else None
    result = db_mms(model, 1, psi, marginals=marginals, seed=seed)
    vector = result.rows()[0]
    scoring = language if psi is not None else "auto"
    scored: dict[str, Any] = {}
    try:
        row = ados.score_matrix(result.codes[:1], model.labels, scoring)[0]
        lang = ados.language_from_lang_code(vector["LANG"]) if scoring == "auto" else scoring
        scored = {
            "language": lang,
            "total": int(row[0]),
            "subtotals": dict(zip(ados.SUBTOTALS, map(int, row[1:]), strict=True)),
        }
    except ValueError:
        pass  # the model lacks some scoring features (and there was no total range): no total to report
    return {
        "RNA": vector["RNA"],
        "RJA": vector["RJA"],
        "LANG": min(vector["LANG"], 3),
        "PNT": vector["PNT"],
        "vector": vector,
        **scored,
        "constraint": result.constraint,
        "acceptance_rate": result.acceptance_rate,
        "marginals": marginals,
        "model": str(model_path),
        "provenance": model.provenance,
    }


def format_receiver_profile(profile: Mapping[str, Any]) -> str:
    """One line for the operator: 'RNA=1 RJA=3 LANG=2 PNT=0 (sampled from m.json, total 14 (some))'."""
    core = " ".join(f"{k}={profile[k]}" for k in RECEIVER_FEATURES)
    extra = f", total {profile['total']} ({profile['language']})" if "total" in profile else ""
    synthetic = ", SYNTHETIC data" if profile.get("provenance", {}).get("synthetic") else ""
    return f"{core} (sampled from {Path(str(profile.get('model', ''))).name}{extra}{synthetic})"
