"""Reference results: the numbers of one build written as files, and every later build compared.

A book build writes ``rows.csv`` (one line per table row, seed and metric), ``checks.csv`` (one
line per check of a claim, with its verdict, effect, interval, sample sizes, the paper's effect
and the magnitude reading of :func:`smdnets.paper.stats.verdicts.magnitude`) and ``provenance.json``
(commit, times per phase, machine, versions, seeds, test pairs). The files of one from-scratch
``make book`` are committed under ``book/results/<profile>/``; a later build compares its own
rows with them (:func:`compare_rows`) and the status page says "N of N numbers identical to
the reference build of <commit>" or lists what moved and by how much.

The build writes into the run store (``<runs>/results-<profile>/``) while the notebooks run and
:func:`publish` copies the files to ``book/results/<profile>/`` at the end of a full build, so a
partial or failed build never overwrites the committed reference.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from smdnets.engine import experiments
from smdnets.paper.reference.shard_format import portable_key

__all__ = [
    "CHECK_COLUMNS",
    "MEASURED",
    "ROW_COLUMNS",
    "checks_records",
    "compare_rows",
    "comparison_line",
    "portable_key",
    "publish",
    "read_reference",
    "results_unchanged",
    "reference_dir",
    "rows_records",
    "store_dir",
    "write_store_results",
]

ROW_COLUMNS = [
    "table",
    "preset",
    "variant",
    "mode",
    "backbone",
    "seed",
    "evaluation_key",
    "metric",
    "value",
]
CHECK_COLUMNS = [
    "claim",
    "check_id",
    "label",
    "kind",
    "tolerance",
    "verdict",
    "effect",
    "lo",
    "hi",
    "n_seeds",
    "n_images",
    "paper_effect",
    "magnitude",
    "added",
    "var_seed",
    "var_images",
]
#: Results files of a build, in ``<runs>/results-<profile>/`` and ``book/results/<profile>/``.
FILES = ("rows.csv", "checks.csv", "provenance.json")
#: Checks on a quantity this machine measures (peak memory): checks.csv keeps their verdict
#: but not their numbers, which differ from machine to machine and would make a reproducing
#: build rewrite the committed files (the status page shows this build's measurement).
MEASURED = frozenset({"fig5.memory"})
#: Relative difference under which two numbers count as identical (bit-identical rebuilds give
#: 0; the CSV round trip of a float64 is exact with ``repr`` formatting).
IDENTICAL = 0.0


def rows_records(frames: dict) -> pd.DataFrame:
    """rows.csv: one line per reproduced table row, seed and metric (:data:`ROW_COLUMNS`).

    Args:
        frames: {table: long frame} of :func:`smdnets.paper.book.status_data.reproduced_frames` (a
            str value, the reason a real table is missing, is skipped).
    """
    records = []
    for table, frame in frames.items():
        if isinstance(frame, str) or not len(frame):
            continue
        for rec in frame.to_dict("records"):
            for seed, key, value in zip(rec["seeds"], rec["eval_keys"], rec["seed_values"]):
                records.append(
                    {
                        "table": table,
                        "preset": rec["preset"],
                        "variant": rec["variant"],
                        "mode": rec["mode"],
                        "backbone": rec["backbone"],
                        "seed": seed,
                        "evaluation_key": portable_key(key),
                        "metric": rec["metric"],
                        "value": value,
                    }
                )
    return pd.DataFrame(records, columns=ROW_COLUMNS)


def checks_records(claims, *, paper=None, added=frozenset()) -> pd.DataFrame:
    """checks.csv: one line per check of every claim (:data:`CHECK_COLUMNS`).

    Args:
        claims: :class:`smdnets.paper.tables.claims.Claim` objects
            (:func:`~smdnets.paper.book.status_data.status_claims`).
        paper: {(check id, label): the paper's relative effect}; default
            :func:`smdnets.paper.book.status_data.paper_effects`.
        added: check ids that are not the paper's own comparisons (marked ``added``).
    """
    from smdnets.paper.book.status_data import CLAIM_NUMBER, paper_effects
    from smdnets.paper.stats.verdicts import magnitude

    paper = paper_effects() if paper is None else paper
    records = []
    for claim in claims:
        for check in claim.checks:
            p = paper.get((claim.id, check.label), float("nan"))
            if claim.id in MEASURED:  # the verdict only: the numbers are this machine's
                nan = float("nan")
                check = replace(check, effect=nan, lo=nan, hi=nan, var_seed=nan, var_images=nan)
            records.append(
                {
                    "claim": CLAIM_NUMBER.get(claim.id, 0),
                    "check_id": claim.id,
                    "label": check.label,
                    "kind": check.kind,
                    "tolerance": check.tolerance,
                    "verdict": check.verdict,
                    "effect": check.effect,
                    "lo": check.lo,
                    "hi": check.hi,
                    "n_seeds": check.n_seeds,
                    "n_images": check.n_images,
                    "paper_effect": p,
                    "magnitude": magnitude(check.lo, check.hi, p),
                    "added": claim.id in added,
                    "var_seed": check.var_seed,
                    "var_images": check.var_images,
                }
            )
    return pd.DataFrame(records, columns=CHECK_COLUMNS)


def store_dir(profile: str, runs_dir=None) -> Path:
    """Where a build writes its results: ``<runs>/results-<profile>/``."""
    return experiments.runs_root(runs_dir) / f"results-{profile}"


def reference_dir(profile: str, root: Path | None = None) -> Path | None:
    """``book/results/<profile>/`` of the source repository (None outside one)."""
    from smdnets.paper.book.repository import source_root

    root = root or source_root()
    return None if root is None else Path(root) / "book" / "results" / profile


def _write_csv(path: Path, frame: pd.DataFrame) -> None:
    from smdnets.files import atomic_write_text

    # float repr round-trips exactly: a rebuild compares equal to the last digit
    atomic_write_text(path, frame.to_csv(index=False, float_format=None))


def write_store_results(frames: dict, claims, *, profile: str, runs_dir=None, added=()) -> Path:
    """Write rows.csv and checks.csv of this build into :func:`store_dir`; returns the folder."""
    out = store_dir(profile, runs_dir)
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / "rows.csv", rows_records(frames))
    _write_csv(out / "checks.csv", checks_records(claims, added=frozenset(added)))
    return out


def read_reference(folder: Path | None) -> tuple[pd.DataFrame | None, dict]:
    """(rows, provenance) of a results folder; (None, {}) when it has none."""
    if folder is None or not (folder / "rows.csv").is_file():
        return None, {}
    rows = pd.read_csv(folder / "rows.csv")
    missing = [c for c in ROW_COLUMNS if c not in rows.columns]
    if missing:
        raise ValueError(
            f"{folder / 'rows.csv'} lacks the columns {missing}: it is not a "
            f"results file of this version; rebuild it with make book"
        )
    path = folder / "provenance.json"
    return rows, (json.loads(path.read_text()) if path.is_file() else {})


_KEY = ["table", "preset", "variant", "seed", "evaluation_key", "metric"]


def compare_rows(rows: pd.DataFrame, reference: pd.DataFrame) -> dict:
    """Compare a build's rows with the reference rows, number by number.

    Returns:
        dict with ``identical`` (numbers equal to the last digit, NaN equal to NaN), ``total``
        (numbers in the reference), ``differ`` (frame: key, value, reference, relative
        difference), ``missing`` (reference numbers this build lacks) and ``new`` (numbers the
        reference lacks).
    """
    a = rows.assign(seed=rows["seed"].astype("int64"))
    b = reference.assign(seed=reference["seed"].astype("int64"))
    merged = a.merge(b, on=_KEY, how="outer", suffixes=("", "_ref"), indicator=True)
    both = merged[merged["_merge"] == "both"]
    x, y = both["value"].to_numpy(float), both["value_ref"].to_numpy(float)
    same = (x == y) | (np.isnan(x) & np.isnan(y))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(x - y) / np.abs(y)
    differ = both[~same].assign(relative=rel[~same])
    cols = [*_KEY, "value", "value_ref", "relative"]
    return {
        "identical": int(same.sum()),
        "total": int(len(b)),
        "differ": differ[cols].rename(columns={"value_ref": "reference"}).reset_index(drop=True),
        "missing": int((merged["_merge"] == "right_only").sum()),
        "new": int((merged["_merge"] == "left_only").sum()),
    }


def comparison_line(result: dict | None, provenance: dict) -> str:
    """Markdown: "N of N numbers identical to the reference build of <commit>" or what moved."""
    if result is None:
        return (
            "No committed reference results for this profile: this build's files are the "
            "first (`book/results/<profile>/` after a full `make book`)."
        )
    commit = (provenance.get("commit") or "?")[:10]
    head = (
        f"**{result['identical']} of {result['total']} numbers identical** to the "
        f"reference build of `{commit}`"
    )
    moved = result["differ"]
    extra = []
    if len(moved):
        worst = moved.sort_values("relative", ascending=False).head(5)
        items = ", ".join(
            f"{r.preset} seed {r.seed} {r.metric} {r.value:.4g} vs {r.reference:.4g}"
            for r in worst.itertuples()
        )
        rel = moved["relative"].replace([np.inf], np.nan)
        extra.append(
            f"{len(moved)} differ (largest relative difference "
            f"{100 * float(rel.max()):.3g} %: {items})"
        )
    if result["missing"]:
        extra.append(f"{result['missing']} reference numbers missing in this build")
    if result["new"]:
        extra.append(f"{result['new']} numbers not in the reference")
    return head + ("; " + "; ".join(extra) if extra else ".")


def publish(profile: str, *, runs_dir=None, history=(), root=None) -> Path | None:
    """Copy this build's results into ``book/results/<profile>/`` with its provenance.

    Called at the end of a full book build (every notebook executed); when rows.csv and
    checks.csv equal the committed ones byte for byte nothing is written, so the reference keeps
    the provenance of the build that made it. ``history``: the builds
    recorded in the run store (:func:`smdnets.paper.book.build.build_history`), oldest first:
    the first trained the runs (its times are the from-scratch cost), the last wrote these
    numbers. Returns the folder, or None when the build wrote no results (the status page did
    not run).
    """
    src, dst = store_dir(profile, runs_dir), reference_dir(profile, root)
    if dst is None or not (src / "rows.csv").is_file():
        return None
    from smdnets.files import atomic_write_bytes, atomic_write_json

    if results_unchanged(src, dst):  # the reference keeps the provenance of the build that made it
        return dst
    rows = pd.read_csv(src / "rows.csv")
    # full builds only: an --html-only or --only build trained nothing and timed no notebook
    full = {"trainings and evaluations", "notebooks", "html"}
    history = [b for b in history if full <= set(b.get("phases_s") or {})] or list(history)
    first, last = (history[0], history[-1]) if history else ({}, {})
    env = last.get("environment", {})
    provenance = {
        "commit": env.get("git_sha"),
        "profile": profile,
        "seeds": sorted({int(s) for s in rows["seed"].dropna()}),
        "test_pairs": _test_pairs(src),
        "numbers": int(len(rows)),
        "start": first.get("start"),
        "end": last.get("end"),
        "wall_s": first.get("make_wall_s") or first.get("wall_s"),
        "phases_s": first.get("phases_s"),
        "workers": first.get("workers"),
        "machine": {
            "platform": env.get("platform"),
            "cpu_count": last.get("cpu_count"),
            "device": env.get("device"),
        },
        "torch": env.get("torch"),
        "python": env.get("python"),
        "trained_at_commit": first.get("environment", {}).get("git_sha"),
        "builds": history,
    }
    dst.mkdir(parents=True, exist_ok=True)
    for name in FILES[:2]:
        atomic_write_bytes(dst / name, (src / name).read_bytes())
    atomic_write_json(dst / "provenance.json", provenance)
    return dst


def results_unchanged(src: Path, dst: Path) -> bool:
    """Both results files of ``src`` are byte-identical to those of ``dst``."""
    return all(
        (dst / name).is_file() and (src / name).read_bytes() == (dst / name).read_bytes()
        for name in FILES[:2]
    )


def _test_pairs(folder: Path) -> dict:
    checks = pd.read_csv(folder / "checks.csv")
    out = {}
    for cid, group in checks.groupby("check_id"):
        n = group["n_images"].dropna()
        if len(n) and math.isfinite(float(n.max())):
            out[cid] = int(n.max())
    return out
