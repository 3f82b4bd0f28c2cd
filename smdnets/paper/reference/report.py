"""The verdicts of a build as one markdown report: every claim, every check, the plan's forecast.

What the status page shows, as text for a terminal, an issue or a closing note, read from a
build's ``checks.csv`` (the run store's ``results-<profile>/`` after ``make book``, or the
committed ``book/results/<profile>/``)::

    python -m smdnets.paper.reference.report --profile cpu
    python -m smdnets.paper.reference.report --checks runs/results-cpu/checks.csv --out report.md

Verdicts say "interim (k of N shards)" while the profile's frozen plan is incomplete.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from smdnets.paper.book.page_blocks import markdown_table

# markdown_table is imported for this module's users too; it is documented in page_blocks.
__all__ = ["default_checks", "main", "report_markdown"]


def default_checks(profile: str, *, runs_dir=None) -> Path:
    """The newest verdicts of ``profile``: this machine's last book build (the run store's
    ``results-<profile>/checks.csv``) if there is one, else the committed reference's."""
    from smdnets.paper.reference.result_files import reference_dir, store_dir

    built = store_dir(profile, runs_dir) / "checks.csv"
    if built.is_file():
        return built
    committed = reference_dir(profile)
    if committed is None or not (committed / "checks.csv").is_file():
        raise FileNotFoundError(
            f"no checks.csv for profile {profile!r}: neither {built} (run `make book "
            f"PROFILE={profile}`) nor book/results/{profile}/checks.csv exists"
        )
    return committed / "checks.csv"


def report_markdown(checks_csv: Path, *, profile: str, pilot_csv: Path | None = None) -> str:
    """The report: each claim's verdict and check counts, every check (effect, 90 % interval,
    the paper's effect, verdict, magnitude, seeds, pairs), and the frozen plan's forecast beside
    the outcome (:func:`smdnets.paper.reference.plan_page.forecast_outcome`).

    Args:
        checks_csv: a build's ``checks.csv``
            (:func:`smdnets.paper.reference.result_files.checks_records`).
        profile: the profile that made it (its plan decides the interim marks).
        pilot_csv: the pilot's ``checks.csv`` whose spread sized the plan (default
            ``book/results/<profile>/pilot/checks.csv``; no forecast section without one).
    """
    from smdnets.paper.book.landing import by_claim
    from smdnets.paper.book.status_page import check_lines
    from smdnets.paper.reference.committed import interim, label
    from smdnets.paper.reference.plan_page import forecast_outcome
    from smdnets.paper.reference.result_files import reference_dir

    checks_csv = Path(checks_csv)
    if not checks_csv.is_file():
        raise FileNotFoundError(f"{checks_csv} does not exist: give a build's checks.csv")
    checks = pd.read_csv(checks_csv)
    claims = by_claim(checks_csv)
    claims["verdict"] = [label(v, profile) for v in claims["verdict"]]
    tag = interim(profile)
    title = f"# Verdicts of profile `{profile}`" + (f", {tag}" if tag else "")
    parts = [
        title,
        f"From `{checks_csv}`: {len(checks)} checks of {len(claims)} claims.",
        "## Claims",
        markdown_table(claims, index=True),
        "## Every check",
        "Relative effect `mean(A) / mean(B) - 1` with its 90 % interval over seeds and test "
        "pairs; *paper*: the same effect on the paper's printed numbers.",
        markdown_table(check_lines(checks, profile=profile)),
    ]
    if pilot_csv is None:
        folder = reference_dir(profile)
        pilot_csv = None if folder is None else folder / "pilot" / "checks.csv"
    if pilot_csv is not None and Path(pilot_csv).is_file():
        outcome, text = forecast_outcome(profile, checks, pilot=pd.read_csv(pilot_csv))
        table = pd.crosstab(outcome["plan"], outcome["verdict"], margins=True)
        parts += [
            "## The plan's forecast beside the outcome",
            text,
            markdown_table(table, index=True),
        ]
    return "\n\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="cpu", help="the profile of the build (cpu)")
    parser.add_argument(
        "--checks",
        type=Path,
        help="a build's checks.csv (default: runs/results-<profile>/, else book/results/)",
    )
    parser.add_argument("--pilot", type=Path, help="the pilot's checks.csv (the plan's sizing)")
    parser.add_argument("--runs-dir", type=Path, help="run store (default $SMDNETS_RUNS, ./runs)")
    parser.add_argument("--out", type=Path, help="write the report here instead of stdout")
    args = parser.parse_args(argv)
    try:
        checks = args.checks or default_checks(args.profile, runs_dir=args.runs_dir)
        text = report_markdown(checks, profile=args.profile, pilot_csv=args.pilot)
    except FileNotFoundError as err:
        parser.error(str(err))
    if args.out is None:
        print(text, end="")
    else:
        from smdnets.files import atomic_write_bytes

        atomic_write_bytes(args.out, text.encode())
        print(f"[report] {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
