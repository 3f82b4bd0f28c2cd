"""The committed reference plan and its shards, as the book reads them.

``book/results/<profile>/plan.json`` is the plan frozen before its trainings ran (seeds, test
pairs, the shards and their evaluations, the commit and training-path hash it was frozen at,
the sizing output it came from). ``book/results/<profile>/shards/`` holds the committed shards
(:mod:`smdnets.paper.reference.shards`) and ``shards/manifest.json`` their sha256. This module
answers the book's questions from them:

- :func:`reference_evaluation`: a table row's evaluation for one seed (what
  :func:`smdnets.paper.tables.synthetic.evaluate_row` would compute after training);
- :func:`figure_entry`, :func:`train_log`: a shard's figure values and training curve;
- :func:`progress`, :func:`complete_seeds`: how much of the plan is committed (the book says
  "interim (k of N shards)" until it is complete, and reads the seeds whose shards are all
  committed).

A shard joins them through :func:`smdnets.paper.reference.acceptance.add_shard` (the one writer),
after :func:`smdnets.paper.reference.acceptance.acceptance` said it belongs to the plan.

Every shard read is checked against the manifest (a failing one is an error naming the file).
``SMDNETS_SHARDS=off`` makes every question here answer "not committed".
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import pandas as pd

from smdnets.engine import experiments
from smdnets.engine.config import config_hash
from smdnets.paper.reference.shard_format import portable_key, read_shard, shards_enabled

__all__ = [
    "MANIFEST",
    "RESULTS_ENV",
    "PLAN",
    "SHARDS",
    "cached_json",
    "complete_seeds",
    "figure_entry",
    "load",
    "manifest",
    "plan",
    "progress",
    "reference_evaluation",
    "interim",
    "label",
    "results_dir",
    "shard_file",
    "shard_for",
    "weighted",
    "shards_dir",
    "train_log",
]

PLAN, SHARDS, MANIFEST = "plan.json", "shards", "manifest.json"


#: A folder holding ``<profile>/plan.json`` and ``<profile>/shards/`` to read instead of the
#: repository's ``book/results/`` (tests, or a plan kept elsewhere).
RESULTS_ENV = "SMDNETS_RESULTS_ROOT"


def results_dir(profile: str) -> Path | None:
    """``$SMDNETS_RESULTS_ROOT/<profile>/``, else ``book/results/<profile>/`` of the source
    repository (None outside one)."""
    import os

    from smdnets.paper.book.repository import source_root

    root = os.environ.get(RESULTS_ENV, "").strip()
    if root:
        return Path(root) / profile
    repo = source_root()
    return None if repo is None else repo / "book" / "results" / profile


def shards_dir(profile: str) -> Path | None:
    """``book/results/<profile>/shards/`` (None outside a source repository)."""
    folder = results_dir(profile)
    return None if folder is None else folder / SHARDS


def plan(profile: str) -> dict | None:
    """The frozen plan of ``profile`` (``plan.json``), or None when it has none."""
    folder = results_dir(profile)
    path = None if folder is None else folder / PLAN
    if path is None or not path.is_file():
        return None
    return cached_json(path)


@lru_cache(maxsize=16)
def _read_json_cached(path: str, stamp: tuple) -> dict:
    return json.loads(Path(path).read_text())


def cached_json(path: Path) -> dict:
    """A JSON file of the results folder, parsed once per version of it (its mtime and size)."""
    st = path.stat()
    return _read_json_cached(str(path), (st.st_mtime_ns, st.st_size))


def manifest(profile: str) -> dict:
    """``{shard file relative to shards/: {"sha256", "bytes", ...}}`` ({} when none)."""
    folder = shards_dir(profile)
    path = None if folder is None else folder / MANIFEST
    if path is None or not path.is_file():
        return {}
    return cached_json(path).get("shards", {})


def shard_file(name: str) -> str:
    """The file of shard ``name`` (``<preset>/seed<k>``) relative to ``shards/``."""
    return f"{name}.json.gz"


@lru_cache(maxsize=512)
def _load(path: str, sha: str) -> dict:
    return read_shard(Path(path), sha256=sha)


def load(profile: str, name: str) -> dict | None:
    """The committed shard ``<preset>/seed<k>`` (checked), or None when it is not committed."""
    if not shards_enabled():
        return None
    entry = manifest(profile).get(shard_file(name))
    if entry is None:
        return None
    return _load(str(shards_dir(profile) / shard_file(name)), entry["sha256"])


@lru_cache(maxsize=64)
def _owners(profile: str, stamp: tuple) -> dict:
    """{(train hash, seed): shard name} of the plan's shards (from ``plan.json``)."""
    frozen = plan(profile) or {}
    return {(s["train_hash"], int(s["seed"])): s["name"] for s in frozen.get("shards", [])}


def shard_for(config, profile: str) -> str | None:
    """The name of the plan's shard that trains ``config`` (None if the plan has none)."""
    folder = results_dir(profile)
    path = None if folder is None else folder / PLAN
    if path is None or not path.is_file():
        return None
    st = path.stat()
    owners = _owners(profile, (st.st_mtime_ns, st.st_size))
    return owners.get((config_hash(config, scope="train"), int(config.optim.seed)))


def reference_evaluation(row, *, profile: str, seed: int, overrides=None) -> dict | None:
    """A table row's evaluation for one seed, read from the committed shard of its run:
    ``{"metrics": {...}, "per_image": frame (column ``eval`` first, then ``name``), "key":
    the evaluation key}``; None when that shard or evaluation is not committed (then the caller
    trains). Only the plan's own configs qualify: ``overrides`` other than the fine-tuning
    plan's data keys make it None."""
    if not shards_enabled() or plan(profile) is None:
        return None
    extra = {k: v for k, v in (overrides or {}).items() if not k.startswith("data.")}
    if extra:
        return None
    config = experiments.resolve(row.preset, profile, {"optim.seed": seed, **(overrides or {})})
    name = shard_for(config, profile)
    shard = load(profile, name) if name else None
    if shard is None:
        return None
    run = experiments.Run(dir=Path("."), config=config)
    key = run.evaluation_key(
        split=row.eval_split,
        postprocess=row.postprocess,
        resolution=row.resolution,
        dataset=row.dataset,
        dataset_kw=row.dataset_kw or None,
    )
    entry = shard["evaluations"].get(portable_key(key))
    if entry is None:
        return None
    per_image = pd.DataFrame(entry["per_image"])  # JSON keeps no column order: name first
    if "name" in per_image:
        per_image["name"] = per_image["name"].astype(str)
        per_image = per_image[["name", *[c for c in per_image.columns if c != "name"]]]
    per_image.insert(0, "eval", key)
    return {"metrics": dict(entry["metrics"]), "per_image": per_image, "key": key}


def figure_entry(fig: str, preset: str, seed: int, *, profile: str, params: dict) -> dict | None:
    """A shard's values of figure ``fig`` for ``preset`` / ``seed`` when they were computed at
    ``params``; None otherwise (then the caller computes them from the run)."""
    if not shards_enabled() or plan(profile) is None:
        return None
    config = experiments.resolve(preset, profile, {"optim.seed": seed})
    name = shard_for(config, profile)
    shard = load(profile, name) if name else None
    entry = (shard or {}).get("figures", {}).get(fig)
    if entry is None or entry.get("params") != params:
        return None
    return entry


def train_log(preset: str, seed: int, *, profile: str, overrides=None) -> pd.DataFrame | None:
    """The training curve of the committed shard that trains ``preset`` / ``seed``, or None."""
    config = experiments.resolve(preset, profile, {"optim.seed": seed, **(overrides or {})})
    name = shard_for(config, profile)
    shard = load(profile, name) if name else None
    return None if shard is None else pd.DataFrame(shard["train_log"])


def progress(profile: str) -> tuple[int, int]:
    """(committed shards, shards of the plan); (0, 0) without a plan."""
    frozen = plan(profile)
    if frozen is None:
        return 0, 0
    have = manifest(profile) if shards_enabled() else {}
    names = [s["name"] for s in frozen["shards"]]
    return sum(shard_file(n) in have for n in names), len(names)


def complete_seeds(profile: str) -> tuple[int, ...]:
    """The plan's seeds whose shards are all committed, in order."""
    frozen = plan(profile)
    if frozen is None or not shards_enabled():
        return ()
    have = manifest(profile)
    out = []
    for seed in frozen["seeds"]:
        names = [s["name"] for s in frozen["shards"] if int(s["seed"]) == int(seed)]
        if names and all(shard_file(n) in have for n in names):
            out.append(int(seed))
    return tuple(out)


def interim(profile: str = "cpu") -> str:
    """``"interim (k of N shards)"`` while the plan of ``profile`` is incomplete, else ``""``
    (also ``""`` without a plan: a preview profile has no reference to be partial of)."""
    k, n = progress(profile)
    return f"interim ({k} of {n} shards)" if n and k < n else ""


def label(verdict: str, profile: str = "cpu") -> str:
    """A verdict as the book prints it: ``"held, interim (12 of 192 shards)"`` while the plan
    of ``profile`` is incomplete (no optional stopping: a partial plan's verdicts say so)."""
    tag = interim(profile)
    return f"{verdict}, {tag}" if tag and verdict else verdict


def weighted(profile: str) -> list[dict]:
    """The committed shards that carry their model's weights (the book's figure runs)."""
    frozen = plan(profile) or {}
    have = manifest(profile)
    return [s for s in frozen.get("shards", []) if "weights" in have.get(shard_file(s["name"]), {})]
