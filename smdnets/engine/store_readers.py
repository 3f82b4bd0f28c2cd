"""What the engine reads from a run directory, each file checked: results, the log, the config.

Each reader checks its file (:mod:`smdnets.engine.store`: the file's own check and the
manifest's size and sha256), retried while another process may be mid-update
(:func:`~smdnets.engine.store.retried`). A derived file that fails is a cache miss (a
:class:`~smdnets.engine.store.StoreWarning`, and an empty result that is recomputed), a record
one is a warning, a primary one a :class:`~smdnets.engine.store.StoreError` naming the fix.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pandas as pd

from smdnets.engine.store import (
    PRIMARY,
    StoreError,
    StoreWarning,
    load_checked,
    read_manifest,
    retried,
    row_problems,
)

__all__ = [
    "check_primary",
    "drop_broken_summary",
    "read_config",
    "read_json",
    "read_metrics",
    "read_per_image",
    "read_train_log",
]


def _warn(problems: list[str]) -> None:
    for message in problems:
        warnings.warn(f"run store: {message}", StoreWarning, stacklevel=4)


def read_json(run_dir: Path, name: str) -> dict:
    """A derived JSON file of a run (``{}`` when absent or failing its check, with a warning).

    Args:
        run_dir: the run directory.
        name: e.g. ``timings.json``.
    """
    run_dir = Path(run_dir)

    def attempt():
        manifest, problem = read_manifest(run_dir)
        data, bad = load_checked(run_dir, name, manifest)
        problems = [p for p in (problem, bad) if p]
        return data or {}, [f"{p}; treated as a cache miss, recomputed" for p in problems]

    data, problems = retried(run_dir, attempt)
    _warn(problems)
    return data


def read_metrics(run_dir: Path, *, warn: bool = True) -> dict[str, dict]:
    """``metrics.json`` of a run without the evaluations whose files fail their checks.

    An evaluation counts only when ``metrics.json`` and ``per_image.csv`` pass their checks and
    the latter holds its ``n_images`` rows with every metric column; the others are cache
    misses (recomputed by :meth:`smdnets.engine.experiments.Run.evaluate`), each with a warning.

    Args:
        run_dir: the run directory.
        warn: False: no warnings and no retry (a first look before a locked one that warns).
    """
    run_dir = Path(run_dir)

    def attempt():
        manifest, problem = read_manifest(run_dir)
        problems = [problem] if problem else []
        metrics, bad = load_checked(run_dir, "metrics.json", manifest)
        if bad:
            bad += "; treated as a cache miss, its evaluations are recomputed"
            return {}, [*problems, bad]
        if not metrics:
            return {}, problems
        path = run_dir / "per_image.csv"
        rows, bad = load_checked(run_dir, "per_image.csv", manifest)
        if bad:
            problems.append(f"{bad}; treated as a cache miss, its evaluations are recomputed")
        missing = row_problems(path, metrics, rows)
        if not bad:
            problems += [f"{p}; treated as a cache miss, recomputed" for p in missing.values()]
        return {k: v for k, v in metrics.items() if k not in missing}, problems

    if not warn:
        return attempt()[0]
    metrics, problems = retried(run_dir, attempt)
    _warn(problems)
    return metrics


def read_per_image(run_dir: Path, *, warn: bool = True) -> pd.DataFrame:
    """``per_image.csv`` of a run (an empty frame when absent or failing, with a warning).

    Args:
        run_dir: the run directory.
        warn: False: no warning and no retry (a file :func:`read_metrics` warned about).
    """
    run_dir = Path(run_dir)

    def attempt():
        manifest, problem = read_manifest(run_dir)
        rows, bad = load_checked(run_dir, "per_image.csv", manifest)
        problems = [p for p in (problem, bad) if p]
        rows = pd.DataFrame() if rows is None else rows
        return rows, [f"{p}; its evaluations are recomputed when next asked for" for p in problems]

    if not warn:
        return attempt()[0]
    rows, problems = retried(run_dir, attempt)
    _warn(problems)
    return rows


def read_train_log(run_dir: Path) -> pd.DataFrame:
    """``train_log.csv`` of a run (an empty frame when absent or failing, with a warning)."""
    run_dir = Path(run_dir)

    def attempt():
        manifest, problem = read_manifest(run_dir)
        log, bad = load_checked(run_dir, "train_log.csv", manifest)
        problems = [problem] if problem else []
        if bad:
            problems.append(f"{bad}; a record of the training, only retraining remakes it")
        return (pd.DataFrame() if log is None else log), problems

    log, problems = retried(run_dir, attempt)
    _warn(problems)
    return log


def _primary_error(run_dir: Path, problem: str) -> StoreError:
    return StoreError(
        f"run store: {problem}; it is a primary file of the run, which nothing can recompute: "
        f"restore it from a copy, or delete the run directory {run_dir} to retrain"
    )


def check_primary(run_dir: Path) -> None:
    """Raise :class:`StoreError` when ``config.json`` or ``checkpoint.pt`` fails its check.

    Args:
        run_dir: the run directory; absent files pass (a run not trained yet), unless the
            manifest lists them.
    """
    run_dir = Path(run_dir)

    def attempt():
        manifest, _ = read_manifest(run_dir)
        return None, [p for name in PRIMARY if (p := load_checked(run_dir, name, manifest)[1])]

    _, problems = retried(run_dir, attempt)
    if problems:
        raise _primary_error(run_dir, problems[0])


def read_config(run_dir: Path):
    """The :class:`~smdnets.engine.config.ExperimentConfig` of a trained run directory.

    Raises:
        StoreError: no ``config.json`` (not a run directory), or one failing its check.
    """
    from smdnets.engine.config import from_dict

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise StoreError(f"{run_dir} is not a run directory (no config.json); train one first")
    check_primary(run_dir)
    return from_dict(json.loads((run_dir / "config.json").read_text()))


def drop_broken_summary(run_dir: Path) -> bool:
    """Delete ``summary.json`` when it fails its check (a warning names it); training then
    rebuilds it from the checkpoint without a step. Call it holding the run's lock.

    Returns:
        whether it was deleted.
    """
    run_dir = Path(run_dir)
    manifest, _ = read_manifest(run_dir)
    _, bad = load_checked(run_dir, "summary.json", manifest)
    if bad is None:
        return False
    (run_dir / "summary.json").unlink(missing_ok=True)
    _warn([f"{bad}; deleted, rebuilt from checkpoint.pt"])
    return True
