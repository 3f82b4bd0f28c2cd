"""Second builds compared with the reference: a subset retrained from scratch, or a full build.

:func:`rebuild` retrains rows of Tables 1-4 in an empty run store (another clone, another
machine) and compares them number by number with the committed ``book/results/<profile>/``;
:func:`compare_build` takes a finished ``make book`` elsewhere and does the same for all of
its numbers. Their records (``book/results/<profile>/rebuilds/*.json``) are listed on the
status page by :func:`rebuild_lines`. Command line: ``python -m smdnets.paper.reference.rebuilds
rebuild|compare ...``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from smdnets.paper.reference.result_files import (
    compare_rows,
    comparison_line,
    read_reference,
    reference_dir,
    results_unchanged,
    rows_records,
    store_dir,
)

__all__ = ["compare_build", "main", "rebuild", "rebuild_lines"]


def rebuild(presets, *, profile: str, seeds, runs_dir=None, reference=None):
    """Retrain and re-evaluate the Tables 1-4 rows of ``presets`` and compare them with a reference.

    A second build of a subset of the book: in an empty ``runs_dir`` (another clone, another
    machine) every run is trained from scratch, so identical numbers mean the recipe reproduces
    bit for bit, not that a cache was read.

    Args:
        presets: preset names that rows of Tables 1-4 train (e.g. ``psm-bimodal-dda10``).
        profile: the profile of the reference.
        seeds: training seeds to rebuild.
        runs_dir: the run store to train into.
        reference: rows.csv of the reference (default: the committed ``book/results/<profile>/``).

    Returns:
        (rows, comparison): this rebuild's rows.csv lines and
        :func:`smdnets.paper.reference.result_files.compare_rows` against the reference lines of the
        same tables, presets and seeds.
    """
    from smdnets.paper.tables import synthetic as synthetic_tables
    from smdnets.paper.tables.synthetic import TABLE_ROWS, reproduce

    presets, seeds = list(dict.fromkeys(presets)), [int(s) for s in seeds]
    known = {p for table in TABLE_ROWS for p in synthetic_tables.presets(table)}
    unknown = [p for p in presets if p not in known]
    if unknown or not presets or not seeds:
        raise ValueError(
            f"rebuild needs presets of Tables 1-4 and seeds; unknown {unknown}, "
            f"seeds {seeds}; valid presets: {sorted(known)}"
        )
    if reference is None:
        reference, _ = read_reference(reference_dir(profile))
        if reference is None:
            raise FileNotFoundError(
                f"no committed reference for profile {profile!r} "
                f"(book/results/{profile}/rows.csv): build it with make book "
                f"PROFILE={profile}"
            )
    frames = {
        table: reproduce(table, profile=profile, seeds=seeds, runs_dir=runs_dir, only=presets)
        for table, table_rows in TABLE_ROWS.items()
        if any(r.preset in presets for r in table_rows)
    }
    rows = rows_records(frames)
    wanted = (
        reference["table"].isin(list(frames))
        & reference["preset"].isin(presets)
        & reference["seed"].astype("int64").isin(seeds)
    )
    return rows, compare_rows(rows, reference[wanted])


def rebuild_lines(profile: str, root: Path | None = None) -> list[str]:
    """Markdown lines of the committed rebuild records (``book/results/<profile>/rebuilds/``)."""
    folder = reference_dir(profile, root)
    if folder is None or not (folder / "rebuilds").is_dir():
        return []
    lines = []
    for path in sorted((folder / "rebuilds").glob("*.json")):
        rec = json.loads(path.read_text())
        full = rec.get("kind") == "build"
        what = f"every row ({len(rec['presets'])} presets)" if full else ", ".join(rec["presets"])
        if rec.get("wall_s") is None:  # a build that saved no record of its times
            cost = "wall time not recorded"
        elif full:
            cost = f"{rec['wall_s'] / 60:.0f} min from make to HTML"
        else:
            cost = f"{rec['wall_s']:.0f} s"
        lines.append(
            f"{'Full build' if full else 'Rebuild'} `{path.stem}` (commit "
            f"`{(rec.get('commit') or '?')[:10]}`, {rec.get('where', 'another clone')}, "
            f"seeds {rec['seeds']}, {what}; {cost}): {rec['line']}"
        )
    return lines


def compare_build(profile: str, runs_dir: Path, reference_folder: Path | None = None) -> dict:
    """A record of a finished full build (``make book``) compared with the reference.

    Args:
        profile: the build's profile.
        runs_dir: its run store (``results-<profile>/`` and ``book_build-<profile>.json``).
        reference_folder: default the committed ``book/results/<profile>/``.

    Returns:
        The record :func:`rebuild_lines` lists (``kind`` ``build``): the comparison, the build's
        commit, wall time from ``make`` to the HTML, phases and machine.
    """
    from smdnets.paper.book.build import build_history

    src = store_dir(profile, runs_dir)
    if not (src / "rows.csv").is_file():
        raise FileNotFoundError(
            f"{src / 'rows.csv'} not found: {runs_dir} holds no finished full build of profile "
            f"{profile!r} (run make book there)"
        )
    folder = reference_folder or reference_dir(profile)
    reference, prov = read_reference(folder)
    if reference is None:
        raise FileNotFoundError(f"no reference results in {folder}: nothing to compare with")
    rows = pd.read_csv(src / "rows.csv")
    comparison = compare_rows(rows, reference)
    history = build_history(Path(runs_dir) / f"book_build-{profile}.json")
    first, last = (history[0], history[-1]) if history else ({}, {})
    # a build that stopped before saving its record: its trainings' own env.json say where
    env = last.get("environment") or _trained_environment(Path(runs_dir))
    return {
        "kind": "build",
        "commit": env.get("git_sha"),
        "reference_commit": prov.get("commit"),
        "profile": profile,
        "presets": sorted(rows["preset"].unique()),
        "seeds": sorted(int(x) for x in rows["seed"].unique()),
        "wall_s": first.get("make_wall_s") or first.get("wall_s"),
        "phases_s": first.get("phases_s"),
        "workers": first.get("workers"),
        "start": first.get("start"),
        "end": last.get("end"),
        "machine": {
            "platform": env.get("platform"),
            "device": env.get("device"),
            "cpu": env.get("cpu"),
            "cpu_capability": env.get("cpu_capability"),
            "cpu_count": last.get("cpu_count"),
        },
        "checks_identical": results_unchanged(src, folder),
        **_comparison_fields(comparison, prov),
    }


def _trained_environment(runs_dir: Path) -> dict:
    """The ``env.json`` of the first run (by name) of a store, {} when none: where its runs
    were trained."""
    for path in sorted(runs_dir.glob("*/env.json")):
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            continue
    return {}


def _comparison_fields(comparison: dict, prov: dict) -> dict:
    return {
        "identical": comparison["identical"],
        "total": comparison["total"],
        "missing": comparison["missing"],
        "new": comparison["new"],
        "differ": comparison["differ"].to_dict("records"),
        "line": comparison_line(comparison, prov),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m smdnets.paper.reference.rebuilds rebuild|compare ...``: rebuild a subset, or take
    a finished full build, and compare it with the committed reference."""
    import argparse
    import time

    from smdnets.engine.experiments import environment
    from smdnets.files import atomic_write_json
    from smdnets.paper.tables.seeds import parse_seeds

    parser = argparse.ArgumentParser(prog="python -m smdnets.paper.reference.rebuilds")
    sub = parser.add_subparsers(dest="command", required=True)
    cmd = sub.add_parser(
        "rebuild", help="retrain rows of Tables 1-4 and compare with the committed reference"
    )
    cmd.add_argument("--profile", default="cpu")
    cmd.add_argument("--preset", action="append", required=True, help="repeat for several")
    cmd.add_argument("--seeds", default="0", help="comma-separated, e.g. 0,1")
    cmd.add_argument("--runs", type=Path, required=True, help="run store (empty: from scratch)")
    cmd.add_argument("--where", default="another clone", help="said beside the line")
    cmd.add_argument("--out", type=Path, help="write the record (JSON) here")
    cmd.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (1: as the book build's workers, so the sums of every "
        "kernel run in the same order)",
    )
    cmp = sub.add_parser(
        "compare", help="compare a finished make book (its run store) with the committed reference"
    )
    cmp.add_argument("--profile", default="cpu")
    cmp.add_argument("--runs", type=Path, required=True, help="the build's run store")
    cmp.add_argument("--where", default="another clone", help="said beside the line")
    cmp.add_argument("--out", type=Path, help="write the record (JSON) here")
    args = parser.parse_args(argv)
    if args.command == "compare":
        record = {**compare_build(args.profile, args.runs), "where": args.where}
        print(record["line"])
        if args.out:
            atomic_write_json(args.out, record)
        return 0 if record["identical"] == record["total"] and record["total"] else 1
    import torch

    from smdnets.engine.runtime import pin_cpu_isa

    pin_cpu_isa()
    torch.set_num_threads(args.threads)
    seeds = parse_seeds(args.seeds, source="--seeds")
    reference, prov = read_reference(reference_dir(args.profile))
    start = time.time()
    rows, comparison = rebuild(
        args.preset, profile=args.profile, seeds=seeds, runs_dir=args.runs, reference=reference
    )
    fields = _comparison_fields(comparison, prov)
    print(fields["line"])
    if args.out:
        env = environment()
        atomic_write_json(
            args.out,
            {
                "commit": env.get("git_sha"),
                "reference_commit": prov.get("commit"),
                "profile": args.profile,
                "presets": args.preset,
                "seeds": list(seeds),
                "where": args.where,
                "threads": args.threads,
                "wall_s": round(time.time() - start, 1),
                "machine": {
                    "platform": env.get("platform"),
                    "device": env.get("device"),
                    "cpu": env.get("cpu"),
                    "cpu_capability": env.get("cpu_capability"),
                },
                **fields,
            },
        )
    return 0 if comparison["identical"] == comparison["total"] and comparison["total"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
