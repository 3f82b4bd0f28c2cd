"""``smdnets store verify``: every run of a store checked, like ``git fsck``.

Each run directory gets the checks of :mod:`smdnets.engine.store` (every file, the manifest's
sizes and checksums, the per-image rows of each evaluation) and two more: ``config.json`` trains
the run key in the directory's name, and a finished run has its checkpoint. One line per
problem; ``repair=True`` deletes the derived files that fail, so that they are recomputed on
next use, and never a primary file or a record. A run another process holds (training or
evaluating) is skipped with a line saying so.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from smdnets.engine.store import (
    DERIVED,
    LISTED,
    MANIFEST,
    PRIMARY,
    RECORDS,
    StoreError,
    kind,
    load_checked,
    locked,
    read_manifest,
    row_problems,
    write_manifest,
)

__all__ = ["Problem", "check_run", "run_dirs", "verify"]


@dataclass(frozen=True)
class Problem:
    """One file of a run that fails its check."""

    run_dir: Path
    name: str
    reason: str  # starts with the file's path

    @property
    def kind(self) -> str:
        return kind(self.name)

    def fix(self, repaired: bool = False) -> str:
        """What to do about it (or what ``--repair`` did)."""
        if self.kind == "primary":
            return "restore the file from a copy, or delete the run directory to retrain"
        if self.kind == "record":
            return "restore the file from a copy (only retraining remakes it)"
        if repaired and self.name == MANIFEST:
            return (
                "rewritten for the primary files and the records (the records, env.json "
                "and train_log.csv, unverified); every result deleted, recomputed on next "
                "use"
            )
        if repaired:
            return "deleted: recomputed on next use"
        return "a cache miss, recomputed on next use (--repair deletes it)"


def run_dirs(root: Path) -> list[Path]:
    """The run directories of a store: its folders (and those of its sub-stores, e.g. the
    KITTI store ``kitti2015-<tag>/``) that hold a file of a run."""
    names = (*PRIMARY, *DERIVED, *RECORDS, MANIFEST)
    out = []
    for folder in sorted(p for p in Path(root).iterdir() if p.is_dir()):
        if any((folder / n).exists() for n in names):
            out.append(folder)
        else:
            out += [f for f in sorted(folder.iterdir()) if any((f / n).exists() for n in names)]
    return out


def check_run(run_dir: Path) -> list[Problem]:
    """Every problem of one run directory (all files, the manifest, the config's key)."""
    run_dir = Path(run_dir)
    manifest, problem = read_manifest(run_dir)
    if problem is None and manifest is None:
        problem = (
            f"{run_dir / MANIFEST} is missing: the run is unverified (its results are "
            "recomputed from the checkpoint when next used)"
        )
    problems = [Problem(run_dir, MANIFEST, problem)] if problem else []
    content = {}
    for name in (*PRIMARY, *RECORDS, *DERIVED):
        content[name], bad = load_checked(run_dir, name, manifest)
        if bad:
            problems.append(Problem(run_dir, name, bad))
    if content["metrics.json"] and "per_image.csv" not in {p.name for p in problems}:
        rows = content["per_image.csv"]
        missing = row_problems(run_dir / "per_image.csv", content["metrics.json"], rows)
        problems += [Problem(run_dir, "per_image.csv", p) for p in missing.values()]
    if content["config.json"] and re.fullmatch(r".+-[0-9a-f]{10}", run_dir.name):
        from smdnets.engine.config import config_hash, from_dict

        key, named = (
            config_hash(from_dict(content["config.json"]), scope="train"),
            run_dir.name[-10:],
        )
        if key != named:
            reason = f"{run_dir / 'config.json'} trains run key {key}, the directory's is {named}"
            problems.append(Problem(run_dir, "config.json", reason))
    summary = content["summary.json"]
    if summary and summary.get("finished") and not (run_dir / "checkpoint.pt").is_file():
        reason = f"{run_dir / 'checkpoint.pt'} is missing (summary.json says the run finished)"
        problems.append(Problem(run_dir, "checkpoint.pt", reason))
    return problems


def _repair(run_dir: Path, problems: list[Problem]) -> set[str]:
    """Delete the failing derived files of a run (metrics.json and per_image.csv go together:
    they are one cache); returns the names deleted.

    A run without a manifest loses every derived file (its results are recomputed from the
    checkpoint: nothing unverified is blessed); a new manifest then lists its primary files
    once their own checks pass (``config.json`` trains the directory's run key, the checkpoint
    opens) and its records, which it cannot verify (the repair's line says so).
    """
    names = {p.name for p in problems if p.kind == "derived"}
    lost = any(p.name == MANIFEST for p in problems)  # missing or unreadable
    if lost:
        names |= {n for n in DERIVED if (run_dir / n).exists()} | {MANIFEST}
    if names & {"metrics.json", "per_image.csv"}:
        names |= {"metrics.json", "per_image.csv"}
    for name in names:
        (run_dir / name).unlink(missing_ok=True)
    if not lost:
        write_manifest(run_dir, sorted(names & set(LISTED)))
    elif not any(p.kind == "primary" for p in problems):
        write_manifest(run_dir, [n for n in (*PRIMARY, *RECORDS) if (run_dir / n).is_file()])
    else:  # a failing primary file: no manifest vouches for the run until it is restored
        names.discard(MANIFEST)
    return names


def verify(root: Path, *, repair: bool = False) -> tuple[list[str], int]:
    """Check every run of a store, like ``git fsck``: one line per problem.

    Args:
        root: the run store.
        repair: delete the derived files that fail (recomputed on next use); primary files and
            records are never deleted.
    Returns:
        (the lines to print, the number of problems left unrepaired).
    """
    root = Path(root)
    if not root.is_dir():
        raise StoreError(f"no run store at {root}; give the store's folder (default ./runs)")
    lines, found, left, runs = [], 0, 0, run_dirs(root)
    for run_dir in runs:
        where = run_dir.relative_to(root)
        try:
            with locked(run_dir, wait=False):
                problems = check_run(run_dir)
                deleted = _repair(run_dir, problems) if repair else set()
        except BlockingIOError:
            lines.append(f"{where}: busy (another process holds its lock), not checked")
            continue
        except OSError:  # a read-only store: check without the lock, repair nothing
            problems, deleted = check_run(run_dir), set()
        for p in problems:
            fixed = p.name in deleted
            found, left = found + 1, left + (not fixed)
            reason = p.reason.replace(str(run_dir), str(where), 1)
            lines.append(f"{p.kind}: {reason}; {p.fix(fixed)}")
    state = f"{found} problem(s), {found - left} repaired" if found else "no problems"
    lines.append(f"checked {len(runs)} run(s) in {root}: {state}")
    return lines, left
