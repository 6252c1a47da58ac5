"""`nao-session profiles fit | sample | classes`: realistic simulated-child profiles (DB-MMS).

See docs/profiles.md. The heavy lifting is in `runtime.adossim.dbmms` and `runtime.adossim.ados_items`, imported
inside the handlers so `nao-session --help` stays fast.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path
from typing import Any

from runtime.core.errors import UserError


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, not {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def seed_argument(text: str) -> int:
    """argparse type of a --seed: a whole number ≥ 0 (ados-sim uses it too)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed is a whole number ≥ 0, not {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"a seed is a whole number ≥ 0, not {value}")
    return value


def _age(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"an age in years, not {text!r}") from None
    if not 0 <= value <= 120:
        raise argparse.ArgumentTypeError(f"an age in years, not {value:g}")
    return value


def add_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    profiles = subparsers.add_parser(
        "profiles",
        help="realistic simulated-child profiles from a clinic's ADOS data (DB-MMS)",
        description="Fit a privacy-preserving model (marginals + correlations) to a clinic's ADOS Module 1 codes, "
        "sample realistic feature vectors from it with DB-MMS, or find data-driven classes. See docs/profiles.md.",
    )
    sub = profiles.add_subparsers(dest="profiles_command", metavar="SUBCOMMAND")

    def show_help(args: argparse.Namespace) -> int:  # `profiles` without a subcommand
        profiles.print_help()
        return 2

    profiles.set_defaults(handler=show_help)

    fit = sub.add_parser(
        "fit",
        help="marginals and correlation matrix from a clinic CSV (no rows stored)",
        description="Read a table of ADOS Module 1 codes (one child a row, columns named by the labels of "
        "thesis table A.3) and store only the marginals and correlations DB-MMS needs.",
    )
    fit.add_argument("csv", metavar="CLINIC.csv", type=Path)
    fit.add_argument(
        "--out", metavar="MODEL.json", type=Path, help="where to write the model (default: CLINIC.model.json)"
    )
    fit.add_argument(
        "--seed",
        type=seed_argument,
        default=0,
        help="seed of the random codes that replace blanks and special codes (§4.2.1; default 0)",
    )
    fit.set_defaults(handler=_fit)

    sample = sub.add_parser(
        "sample",
        help="DB-MMS: sample feature vectors satisfying a descriptor constraint",
        description="Sample N feature vectors with the model's correlations (mean mapping) and keep those "
        "satisfying ψ: the total under the language ability's algorithm in a range (rejection).",
    )
    sample.add_argument("model", metavar="MODEL.json", type=Path)
    sample.add_argument("--n", type=_positive_int, required=True, help="number of vectors to return")
    sample.add_argument(
        "--language",
        choices=("none", "some", "auto"),
        help="language ability whose algorithm scores the total ('auto': per vector, from its LANG code)",
    )
    target = sample.add_mutually_exclusive_group()
    target.add_argument("--total", metavar="A-B", help="ψ: total score in A..B (or exactly A)")
    target.add_argument(
        "--severity", type=int, metavar="S", help="ψ: total range of severity S (needs --age and --conversion)"
    )
    sample.add_argument("--age", type=_age, metavar="Y", help="age in years, for --severity")
    sample.add_argument(
        "--conversion",
        type=Path,
        metavar="TABLE.csv",
        help="severity conversion table (example, ILLUSTRATIVE numbers: runtime/adossim/severity_conversion_ILLUSTRATIVE.csv)",
    )
    sample.add_argument(
        "--marginals",
        choices=("uniform", "data"),
        default="uniform",
        help="feature marginals: uniform over each range as algorithm 5 (default) or the data's",
    )
    sample.add_argument("--seed", type=seed_argument, help="random seed (default: fresh randomness)")
    sample.add_argument(
        "--max-draws",
        type=_positive_int,
        default=None,
        help="give up when ψ would need more draws than this (default 10,000,000)",
    )
    out = sample.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print one JSON object (samples, acceptance rate, settings)")
    out.add_argument(
        "--csv", metavar="FILE", help="write the samples as CSV (columns: the model's table A.3 labels); - for stdout"
    )
    sample.set_defaults(handler=_sample)

    classes = sub.add_parser(
        "classes",
        help="data-driven descriptors: K-means (L1, k-means++) centroids",
        description="K-means with L1 distance and k-means++ starts on a clinic CSV or on vectors sampled "
        "from a model (thesis §4.5.1), printing the class centroids.",
    )
    classes.add_argument("source", metavar="MODEL_OR_CSV", type=Path)
    classes.add_argument("--k", type=_positive_int, default=4, help="number of classes (default 4)")
    classes.add_argument(
        "--space",
        choices=("subtotals", "features"),
        default="subtotals",
        help="cluster in the Comm./Soc./RRB space (D^data,lo, default) or the full feature space (D^data,hi)",
    )
    classes.add_argument(
        "--language",
        choices=("union", "none", "some", "auto"),
        default="union",
        help="subtotals over table 4.2's 16 features as figs. 4.3/4.10 (union, default), one language's 14, or auto by LANG",
    )
    classes.add_argument(
        "--n", type=_positive_int, default=1000, help="vectors to sample when given a model (default 1000)"
    )
    classes.add_argument(
        "--marginals", choices=("uniform", "data"), default="uniform", help="marginals when sampling from a model"
    )
    classes.add_argument(
        "--trials", type=_positive_int, default=100, help="k-means++ restarts, best kept (default 100)"
    )
    classes.add_argument("--max-iter", type=_positive_int, default=1000, help="iterations per trial (default 1000)")
    classes.add_argument("--seed", type=seed_argument, default=0, help="random seed (default 0)")
    classes.add_argument("--json", action="store_true", help="print JSON")
    classes.set_defaults(handler=_classes)


# --------------------------------------------------------------------------- fit


def _fit(args: argparse.Namespace) -> int:
    from runtime.adossim import dbmms as profiles

    result = profiles.fit_csv(args.csv, seed=args.seed)
    out: Path = args.out or args.csv.with_suffix(".model.json")
    if out.resolve() == args.csv.resolve():
        raise UserError("--out would overwrite the clinic table itself", file=out)
    try:
        result.model.save(out)
    except OSError as exc:
        raise UserError(f"cannot write the model: {exc.strerror}", file=out) from None
    for line in result.report_lines():
        print(line)
    print(
        f"wrote {out}: marginals and a {len(result.model.labels)}×{len(result.model.labels)} correlation matrix only, no rows"
    )
    return 0


# --------------------------------------------------------------------------- sample


def _constraint(args: argparse.Namespace) -> tuple[Any, str | None]:
    from runtime.adossim import ados_items as ados
    from runtime.adossim import dbmms as profiles

    wants_total = args.total is not None or args.severity is not None
    if (args.age is not None or args.conversion is not None) and args.severity is None:
        raise UserError("--age and --conversion go with --severity")
    if not wants_total:
        return None, None
    if args.language is None:
        raise UserError("--total and --severity need --language none|some (which algorithm scores the total)")
    if args.total is not None:
        try:
            return profiles.TotalRange(args.language, *profiles.parse_total_range(args.total)), None
        except UserError as exc:
            raise UserError(exc.problem, where="--total") from None
    if args.age is None or args.conversion is None:
        raise UserError("--severity needs --age Y and --conversion TABLE.csv")
    if args.language == "auto":
        raise UserError("--severity needs --language none or some: the conversion table is per language ability")
    if not 1 <= args.severity <= 10:
        raise UserError(f"--severity must be 1-10, not {args.severity}")
    table = ados.load_severity_table(args.conversion)
    lo, hi = table.total_range(args.severity, args.age, args.language)
    note = f"severity {args.severity}, age {args.age:g}, language {args.language} → total {lo}–{hi} ({args.conversion})"
    return profiles.TotalRange(args.language, lo, hi), note


def _summary(result: Any, note: str | None, model: Any) -> list[str]:
    lines = [f"model: {model.provenance_line()}"]
    if note:
        lines.append(note)
    psi = result.constraint or "none (unconstrained)"
    lines.append(
        f"DB-MMS: {len(result.codes)} samples, {len(result.labels)} features, marginals {result.marginals}, ψ: {psi}"
    )
    lines.append(
        f"acceptance rate {result.acceptance_rate:.4g} ({result.accepted_in_draws:,} of {result.drawn:,} draws satisfied ψ)"
    )
    p = result.params
    if p.repaired:
        lines.append(
            f"note: the latent correlation matrix was not positive definite; repaired (max change {p.repair_change:.3g})"
        )
    if p.clipped:
        pairs = ", ".join(f"{a}-{b} {t:+.2f}→{r:+.2f}" for a, b, t, r in p.clipped[:8])
        more = f" and {len(p.clipped) - 8} more" if len(p.clipped) > 8 else ""
        lines.append(
            f"note: {len(p.clipped)} target correlations unreachable with these marginals, clipped: {pairs}{more}"
        )
    return lines


def _scores(result: Any, language: str | None) -> Any:
    from runtime.adossim import ados_items as ados

    lang = language or ("auto" if "LANG" in result.labels else None)
    if lang is None:
        return None, None
    try:
        return lang, ados.score_matrix(result.codes, result.labels, lang)
    except ValueError:
        return None, None


def _sample(args: argparse.Namespace) -> int:
    from runtime.adossim import dbmms as profiles

    psi, note = _constraint(args)
    model = profiles.load_model(args.model)
    result = profiles.db_mms(
        model,
        args.n,
        psi,
        marginals=args.marginals,
        seed=args.seed,
        max_draws=args.max_draws or profiles.DEFAULT_MAX_DRAWS,
    )
    lang, scores = _scores(result, args.language)
    if args.json:
        samples = result.rows()
        if scores is not None:
            for row, s in zip(samples, scores, strict=True):
                row.update({"total": int(s[0]), "Comm.": int(s[1]), "Soc.": int(s[2]), "RRB": int(s[3])})
        payload = {
            "model": str(args.model),
            "provenance": model.provenance,
            "n": len(samples),
            "labels": list(result.labels),
            "marginals": result.marginals,
            "constraint": result.constraint,
            "conversion": note,
            "scored_with": lang,
            "acceptance_rate": result.acceptance_rate,
            "drawn": result.drawn,
            "accepted_in_draws": result.accepted_in_draws,
            "seed": args.seed,
            "mean_mapping": result.params.summary(),
            "samples": samples,
        }
        json.dump(payload, sys.stdout)
        sys.stdout.write("\n")
        return 0
    if args.csv:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(result.labels)
        writer.writerows(result.codes.tolist())
        if args.csv == "-":
            sys.stdout.write(buffer.getvalue())
            for line in _summary(result, note, model):
                print(line, file=sys.stderr)
            return 0
        try:
            Path(args.csv).write_text(buffer.getvalue(), encoding="utf-8")
        except OSError as exc:
            raise UserError(f"cannot write samples: {exc.strerror}", file=args.csv) from None
        for line in _summary(result, note, model):
            print(line)
        print(f"wrote {len(result.codes)} samples to {args.csv}")
        return 0
    for line in _summary(result, note, model):
        print(line)
    extra = ["total", "Comm.", "Soc.", "RRB"] if scores is not None else []
    header = [*result.labels, *extra]
    widths = [max(len(h), 2) for h in header]
    if scores is not None:
        print(f"(totals scored with the '{lang}' algorithm)")
    print(" ".join(h.rjust(w) for h, w in zip(header, widths, strict=True)))
    for i, row in enumerate(result.codes.tolist()):
        values = row + (scores[i].tolist() if scores is not None else [])
        print(" ".join(str(v).rjust(w) for v, w in zip(values, widths, strict=True)))
    return 0


# --------------------------------------------------------------------------- classes


def _classes(args: argparse.Namespace) -> int:
    import numpy as np

    from runtime.adossim import ados_items as ados
    from runtime.adossim import dbmms as profiles

    if args.source.suffix.lower() == ".json":
        model = profiles.load_model(args.source)
        result = profiles.db_mms(model, args.n, None, marginals=args.marginals, seed=args.seed)
        codes, labels = result.codes, result.labels
        origin = (
            f"{len(codes)} vectors sampled by DB-MMS from {args.source} (marginals {args.marginals}, seed {args.seed}; "
            f"{model.provenance_line()})"
        )
    else:
        table = profiles.read_clinic_csv(args.source)
        codes, prep = profiles.replace_missing(table, args.seed)
        labels = table.labels
        origin = f"{len(codes)} children of {args.source}" + (
            f" ({prep.replaced} blanks/special codes replaced, §4.2.1)" if prep.replaced else ""
        )
        origin += f" - {profiles.SYNTHETIC_LABEL}" if table.synthetic else ""
    if args.space == "subtotals":
        points = profiles.subtotal_points(codes, labels, args.language)
        axes = list(ados.SUBTOTALS)
    else:
        points = np.asarray(codes, dtype=float)
        axes = list(labels)
    km = profiles.kmeans_l1(points, args.k, trials=args.trials, max_iter=args.max_iter, seed=args.seed)
    if args.json:
        json.dump(
            {
                "source": str(args.source),
                "points": len(points),
                "space": args.space,
                "language": args.language if args.space == "subtotals" else None,
                "axes": axes,
                "k": args.k,
                "trials": args.trials,
                "seed": args.seed,
                "cost_l1": km.cost,
                "classes": [{"centroid": c.tolist(), "size": s} for c, s in zip(km.centroids, km.sizes, strict=True)],
            },
            sys.stdout,
        )
        sys.stdout.write("\n")
        return 0
    space = f"Comm./Soc./RRB space ({args.language})" if args.space == "subtotals" else f"{len(axes)}-feature space"
    print(f"K-means, L1 distance, k-means++ starts, best of {args.trials} trials: {args.k} classes in the {space}")
    print(f"data: {origin}; total L1 cost {km.cost:g}")
    for c, (centroid, size) in enumerate(zip(km.centroids, km.sizes, strict=True), start=1):
        values = ", ".join(f"{v:g}" for v in centroid)
        print(f"class {c}: ⟨{values}⟩  ({size} points)")
    if args.space == "features":
        print(f"(vector order: {' '.join(axes)})")
    else:
        print("(vector order: Comm., Soc., RRB)")
    return 0
