"""The ADOS-2 Module 1 features, scoring algorithm and (user-supplied) severity conversion.

Implemented once, used both for the descriptor constraint ψ of DB-MMS (`runtime.adossim.dbmms`) and
for reporting. Sources: thesis table A.3 (the 34 Module 1 features, their labels and code
ranges) and table 4.2 (the 16 features the scoring algorithm uses, 14 per language ability).

Table 4.2 in the text we have is garbled by extraction; its reading here is the one consistent
with everything else the thesis states: 16 features, 14 per language ability, 12 common to both
(§4.2.3), subtotal ranges Comm. 0–6, Soc. 0–16, RRB 0–10 over the 16 (§4.2.2), and the revised
ADOS algorithm (Gotham et al. 2007) the thesis cites: 'none' (few to no words) leaves out
Pointing (PNT) and Stereotyped/Idiosyncratic Use of Words (STER); 'some' (some words) leaves out
Response to Joint Attention (RJA) and Intonation (IN).

Codes are mapped to algorithm scores 0–2 before summing: 0, 1, 2 stay, 3 and 4 become 2 (§4.1.1:
'values greater than 2 all count the same'); the special codes 7, 8, 9 count 0, as on the ADOS-2
algorithm forms. Sampled vectors never contain special codes.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.core.errors import UserError


@dataclass(frozen=True)
class Feature:
    """One ADOS Module 1 feature (an ADOS 'code'): label, name, ADOS-2 item and code range 0..max_code."""

    label: str
    name: str
    item: str
    category: str
    max_code: int


_A = "Language and Communication"
_B = "Reciprocal Social Interaction"
_C = "Play"
_D = "Stereotyped Behaviors and Restricted Interests"
_E = "Other Abnormal Behaviors"

# Table A.3, in its order. The ADOS-2 item numbers (A1..E3) follow the Module 1 protocol order.
FEATURES: tuple[Feature, ...] = (
    Feature("LANG", "Overall Level of Non-echoed Language", "A1", _A, 4),
    Feature("SVOC", "Frequency of Vocalization Directed to Others", "A2", _A, 3),
    Feature("IN", "Intonation of Vocalizations or Verbalizations", "A3", _A, 4),
    Feature("ECHO", "Immediate Echolalia", "A4", _A, 3),
    Feature("STER", "Stereotyped/Idiosyncratic Use of Words or Phrases", "A5", _A, 3),
    Feature("OTHR", "Use of Other's Body to Communicate", "A6", _A, 2),
    Feature("PNT", "Pointing", "A7", _A, 3),
    Feature("GES", "Gestures", "A8", _A, 2),
    Feature("EYE", "Unusual Eye Contact", "B1", _B, 2),
    Feature("SML", "Responsive Social Smile", "B2", _B, 3),
    Feature("EXPO", "Facial Expressions Directed to Others", "B3", _B, 2),
    Feature("GAZE", "Integration of Gaze and Other Behaviors During Social Overtures", "B4", _B, 3),
    Feature("ENJ", "Shared Enjoyment in Interaction", "B5", _B, 2),
    Feature("RNA", "Response to Name", "B6", _B, 3),
    Feature("REQ", "Requesting", "B7", _B, 3),
    Feature("GIV", "Giving", "B8", _B, 2),
    Feature("SHO", "Showing", "B9", _B, 2),
    Feature("IJA", "Spontaneous Initiation of Joint Attention", "B10", _B, 2),
    Feature("RJA", "Response to Joint Attention", "B11", _B, 3),
    Feature("QSOV", "Quality of Social Overtures", "B12", _B, 3),
    Feature("SOVE", "Amount of Social Overtures/Maintenance of Attention: Examiner", "B13a", _B, 3),
    Feature("SOVP", "Amount of Social Overtures/Maintenance of Attention: Parent/Caregiver", "B13b", _B, 3),
    Feature("QSR", "Quality of Social Response", "B14", _B, 3),
    Feature("ENG", "Level of Engagement", "B15", _B, 3),
    Feature("QRAP", "Overall Quality of Rapport", "B16", _B, 3),
    Feature("PLY", "Functional Play With Objects", "C1", _C, 3),
    Feature("IMG", "Imagination/Creativity", "C2", _C, 3),
    Feature("SINT", "Unusual Sensory Interest in Play Material/Person", "D1", _D, 2),
    Feature("MAN", "Hand and Finger and Other Complex Mannerisms", "D2", _D, 2),
    Feature("INJ", "Self-Injurious Behavior", "D3", _D, 2),
    Feature("RINT", "Unusually Repetitive Interests or Stereotyped Behaviors", "D4", _D, 3),
    Feature("OVR", "Overactivity", "E1", _E, 2),
    Feature("TNT", "Tantrums, Aggression, Negative or Disruptive Behaviors", "E2", _E, 2),
    Feature("ANX", "Anxiety", "E3", _E, 2),
)

LABELS: tuple[str, ...] = tuple(f.label for f in FEATURES)
SPECIAL_CODES: frozenset[int] = frozenset({7, 8, 9})
LANGUAGES: tuple[str, ...] = ("none", "some")
UNION = "union"  # all 16 features of table 4.2: the space of figs. 4.3 and 4.10, not an ADOS total
SUBTOTALS: tuple[str, ...] = ("Comm.", "Soc.", "RRB")

# Table 4.2: subtotal groups over the 16 scoring features, and what each language ability leaves out.
_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Comm.", ("SVOC", "PNT", "GES")),
    ("Soc.", ("EYE", "EXPO", "GAZE", "ENJ", "SHO", "IJA", "RJA", "QSOV")),
    ("RRB", ("IN", "STER", "SINT", "MAN", "RINT")),
)
_EXCLUDED: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("none", ("PNT", "STER")),
    ("some", ("RJA", "IN")),
    (UNION, ()),
)


def feature(label: str) -> Feature:
    """The feature with this table A.3 label (exact, upper case)."""
    for f in FEATURES:
        if f.label == label:
            return f
    raise KeyError(label)


def label_for_item(item: str) -> str | None:
    """The table A.3 label of an ADOS-2 Module 1 item number such as ``A7`` (None if unknown)."""
    item = item.strip().upper()
    return next((f.label for f in FEATURES if f.item.upper() == item), None)


def _check_language(language: str) -> None:
    if language not in (*LANGUAGES, UNION):
        raise ValueError(f"language must be one of {', '.join((*LANGUAGES, UNION))}, not {language!r}")


def subtotal_items(language: str) -> dict[str, tuple[str, ...]]:
    """The features of each subtotal (Comm., Soc., RRB) for a language ability ('none', 'some')."""
    _check_language(language)
    excluded = dict(_EXCLUDED)[language]
    return {name: tuple(x for x in items if x not in excluded) for name, items in _GROUPS}


def algorithm_items(language: str) -> tuple[str, ...]:
    """The 14 features (16 for 'union') summed into the total, in table 4.2 order."""
    return tuple(x for items in subtotal_items(language).values() for x in items)


def language_from_lang_code(lang_code: int) -> str:
    """The ADOS-2 rule for choosing the Module 1 algorithm from item A1 (LANG).

    A1 of 3 or 4 (few or no words) → 'none'; 0–2 → 'some'. Not stated in the thesis, which takes
    language ability as an independent descriptor; used only where asked (``language='auto'``).
    """
    return "none" if lang_code >= 3 else "some"


def algorithm_score(code: int) -> int:
    """An ADOS code mapped to its 0–2 algorithm score (3, 4 → 2; special 7, 8, 9 → 0)."""
    if code in SPECIAL_CODES:
        return 0
    if code < 0 or code > 4:
        raise ValueError(f"not an ADOS code: {code}")
    return min(code, 2)


_SCORE_OF_CODE = np.array([0, 1, 2, 2, 2, -1, -1, 0, 0, 0], dtype=np.int16)  # codes 5, 6 do not exist
_SCORE_OF_CODE.setflags(write=False)


def algorithm_scores(codes: np.ndarray) -> np.ndarray:
    """Vectorised `algorithm_score` for an integer array of codes (any shape)."""
    codes = np.asarray(codes)
    if codes.size == 0:
        return codes.astype(np.int16)
    lo, hi = int(codes.min()), int(codes.max())
    if lo >= 0 and hi <= 4:  # the common case (sampled vectors): no special codes
        clipped: np.ndarray = np.minimum(codes, 2)  # numpy types a ufunc's result as Any
        return clipped.astype(np.int16)
    if lo < 0 or hi > 9:
        raise ValueError(f"not an ADOS code: {lo if lo < 0 else hi}")
    scores: np.ndarray = _SCORE_OF_CODE[codes]
    if (scores < 0).any():
        raise ValueError("not an ADOS code: 5 or 6")
    return scores


@dataclass(frozen=True)
class Score:
    """Result of the scoring algorithm: the total Σ and the three subtotals."""

    language: str
    total: int
    comm: int
    soc: int
    rrb: int

    def as_dict(self) -> dict[str, int | str]:
        return {"language": self.language, "total": self.total, "Comm.": self.comm, "Soc.": self.soc, "RRB": self.rrb}


def score(codes: Mapping[str, int], language: str) -> Score:
    """Score one child's codes (label → code) with the Module 1 algorithm of `language`.

    Every feature the algorithm uses must be present; extra features are ignored.
    """
    groups = subtotal_items(language)
    missing = [x for items in groups.values() for x in items if x not in codes]
    if missing:
        raise ValueError(f"the '{language}' algorithm needs {', '.join(missing)}")
    sums = [sum(algorithm_score(int(codes[x])) for x in groups[name]) for name in SUBTOTALS]
    return Score(language, sum(sums), *sums)


def _column_indices(labels: Sequence[str], items: Iterable[str]) -> list[int]:
    index = {label: i for i, label in enumerate(labels)}
    missing = [x for x in items if x not in index]
    if missing:
        raise ValueError(f"missing {', '.join(missing)}")
    return [index[x] for x in items]


def score_matrix(codes: np.ndarray, labels: Sequence[str], language: str) -> np.ndarray:
    """Score many children at once: ``codes`` is (n, M) with columns named by ``labels``.

    Returns an (n, 4) int array: total, Comm., Soc., RRB. ``language`` may also be 'auto'
    (per row, by the LANG code, see `language_from_lang_code`).
    """
    codes = np.asarray(codes)
    if language == "auto":
        lang_col = _column_indices(labels, ["LANG"])[0]
        none_rows = codes[:, lang_col] >= 3
        out = score_matrix(codes, labels, "some")
        if none_rows.any():
            out[none_rows] = score_matrix(codes[none_rows], labels, "none")
        return out
    groups = subtotal_items(language)
    try:
        cols = {name: _column_indices(labels, groups[name]) for name in SUBTOTALS}
    except ValueError as exc:
        raise ValueError(f"the '{language}' algorithm needs features the data lacks: {exc}") from None
    out = np.empty((codes.shape[0], 4), dtype=np.int16)
    for k, name in enumerate(SUBTOTALS, start=1):
        out[:, k] = algorithm_scores(codes[:, cols[name]]).sum(axis=1)
    out[:, 0] = out[:, 1:].sum(axis=1)
    return out


def max_subtotals(language: str) -> dict[str, int]:
    """Largest possible subtotal values (2 per item), e.g. 'none' → Comm. 4, Soc. 16, RRB 8."""
    return {name: 2 * len(items) for name, items in subtotal_items(language).items()}


# --------------------------------------------------------------------------- severity conversion

SEVERITY_COLUMNS: tuple[str, ...] = ("language", "age_min", "age_max", "total_min", "total_max", "severity")


@dataclass(frozen=True)
class SeverityRow:
    language: str
    age_min: int
    age_max: int
    total_min: int
    total_max: int
    severity: int


@dataclass(frozen=True)
class SeverityTable:
    """A conversion table (age, language ability, total range) → severity 1–10, supplied by the user.

    Ages are whole years: a row applies to a child whose age, rounded down, is in age_min..age_max.
    """

    rows: tuple[SeverityRow, ...]
    source: str

    def _cell(self, age: float, language: str) -> list[SeverityRow]:
        years = math.floor(age)
        return [r for r in self.rows if r.language == language and r.age_min <= years <= r.age_max]

    def total_range(self, severity: int, age: float, language: str) -> tuple[int, int]:
        """The total-score range that maps to `severity` for this age and language (§4.2 reversed)."""
        cell = self._cell(age, language)
        if not cell:
            raise UserError(f"no rows for language '{language}' at age {age:g}", file=self.source)
        hits = [r for r in cell if r.severity == severity]
        if not hits:
            have = sorted({r.severity for r in cell})
            raise UserError(
                f"severity {severity} does not occur for language '{language}' at age {age:g} "
                f"(the table has {', '.join(map(str, have))})",
                file=self.source,
            )
        return min(r.total_min for r in hits), max(r.total_max for r in hits)

    def severity(self, total: int, age: float, language: str) -> int:
        """The severity of a total score for this age and language."""
        for r in self._cell(age, language):
            if r.total_min <= total <= r.total_max:
                return r.severity
        raise UserError(f"total {total} is not covered for language '{language}' at age {age:g}", file=self.source)


def _int_cell(text: str, column: str, path: Path, line: int, lo: int, hi: int) -> int:
    try:
        value = int(text.strip())
    except ValueError:
        raise UserError(
            f"{column} must be a whole number, not {text.strip()!r}", file=path, where=f"line {line}, column {column}"
        ) from None
    if not lo <= value <= hi:
        raise UserError(f"{column} {value} is outside {lo}–{hi}", file=path, where=f"line {line}, column {column}")
    return value


def load_severity_table(path: str | Path) -> SeverityTable:
    """Read a severity conversion CSV (columns `SEVERITY_COLUMNS`; lines starting with # are comments)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise UserError(f"cannot read severity conversion table: {exc.strerror}", file=path) from None
    lines = [
        (n, line)
        for n, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise UserError("empty severity conversion table", file=path)
    header_line, header = lines[0]
    columns = [c.strip().lower() for c in next(csv.reader([header]))]
    if sorted(columns) != sorted(SEVERITY_COLUMNS):
        raise UserError(
            f"columns must be {', '.join(SEVERITY_COLUMNS)} (got {', '.join(columns)})",
            file=path,
            where=f"line {header_line}",
        )
    rows: list[SeverityRow] = []
    for n, line in lines[1:]:
        cells = next(csv.reader([line]))
        if len(cells) != len(columns):
            raise UserError(f"{len(cells)} cells, the header has {len(columns)}", file=path, where=f"line {n}")
        cell = dict(zip(columns, cells, strict=True))  # lengths checked just above
        language = cell["language"].strip().lower()
        if language not in LANGUAGES:
            raise UserError(
                f"language must be 'none' or 'some', not {language!r}", file=path, where=f"line {n}, column language"
            )
        r = SeverityRow(
            language,
            _int_cell(cell["age_min"], "age_min", path, n, 0, 120),
            _int_cell(cell["age_max"], "age_max", path, n, 0, 120),
            _int_cell(cell["total_min"], "total_min", path, n, 0, 28),
            _int_cell(cell["total_max"], "total_max", path, n, 0, 28),
            _int_cell(cell["severity"], "severity", path, n, 1, 10),
        )
        if r.age_min > r.age_max or r.total_min > r.total_max:
            raise UserError("a range has its minimum above its maximum", file=path, where=f"line {n}")
        for other in rows:
            if (
                other.language == r.language
                and other.age_min <= r.age_max
                and r.age_min <= other.age_max
                and other.total_min <= r.total_max
                and r.total_min <= other.total_max
            ):
                raise UserError(
                    "overlaps an earlier row for the same language, ages and totals", file=path, where=f"line {n}"
                )
        rows.append(r)
    return SeverityTable(tuple(rows), str(path))


def illustrative_severity_table_path() -> Path:
    """The shipped example table. ILLUSTRATIVE numbers, not the published calibrated table."""
    from importlib.resources import files

    return Path(str(files("runtime.adossim") / "severity_conversion_ILLUSTRATIVE.csv"))
