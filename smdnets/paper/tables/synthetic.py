"""Which runs make which row of the paper's tables, and the reproduced tables themselves.

Each table of the paper is a list of :class:`Row`: the paper's keys (split, mode, backbone, variant,
exactly as in ``reported.csv``) and how to get the number: a preset (trained once per profile and
seed through :mod:`smdnets.engine.experiments`) and an evaluation of it (split, post-processing,
output grid). Rows share runs as the paper's tables do: Table 1's PSM bimodal row is Table 2's
"random" row, Table 2's rho = 10 row is Table 3's 4K/4K row and Table 4's "+Ours", and BF and SM are
post-processing of the ``original`` run. :func:`reproduce` returns a long frame in the layout of
:func:`smdnets.paper.tables.reported.load_reported`, ready for
:func:`smdnets.paper.tables.reported.side_by_side` and the claim checks. One ablation variant beside
its closest row is :mod:`smdnets.paper.tables.ablation`; the status of every claim is
:mod:`smdnets.paper.book.status_data`. What a page shows beside a reproduced table (description,
checks, seed table, runs, comparison plot) is :mod:`smdnets.paper.tables.synthetic_page`; the
training seeds are :mod:`smdnets.paper.tables.seeds`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from smdnets.engine import experiments
from smdnets.engine.presets import TABLE2_RHOS
from smdnets.paper.tables.reported import TABLES

__all__ = [
    "IN_DOMAIN",
    "METRICS",
    "METRICS_TABLE4",
    "PROFILE_NOTES",
    "Row",
    "TABLE_ROWS",
    "evaluate_row",
    "per_seed_samples",
    "presets",
    "reproduce",
    "rows",
    "seed_records",
    "table_metrics",
]

METRICS = ["SEE3_avg", "SEE3_s1", "SEE3_s2", "SEE5_avg", "SEE5_s1", "SEE5_s2", "EPE_avg", "EPE_s3"]
METRICS_TABLE4 = METRICS[:-1] + ["EPE_s1", "EPE_s2", "EPE_s3"]


@dataclass(frozen=True)
class Row:
    """One row of a paper table and the run + evaluation that reproduces it."""

    split: str
    mode: str
    backbone: str
    variant: str
    preset: str
    eval_split: str | None = None  # None: the config's test split
    postprocess: str | None = None  # None: the preset's
    resolution: str = "gt"
    dataset: str | None = None  # evaluate on another dataset (Table 7)
    dataset_kw: dict = field(default_factory=dict, hash=False)


_OUT = {"disparity": "dim1 disparity (L1)", "unimodal": "dim2 unimodal", "bimodal": "dim5 bimodal"}
#: The split label of the in-domain rows (as in ``reported.csv``).
IN_DOMAIN = "in-domain"

TABLE_ROWS: dict[str, list[Row]] = {
    "table1": [
        Row(IN_DOMAIN, mode, backbone, _OUT[out], f"{prefix}-{out}-random")
        for mode, backbone, prefix in (
            ("binocular", "unet", "unet"),
            ("binocular", "psm", "psm"),
            ("monocular", "unet", "unet-mono"),
            ("active", "hsm", "hsm-active"),
        )
        for out in ("disparity", "unimodal", "bimodal")
    ],
    "table2": [
        Row(IN_DOMAIN, "binocular", "psm", "random", "psm-bimodal-random"),
        *[
            Row(IN_DOMAIN, "binocular", "psm", f"dda rho={r}", f"psm-bimodal-dda{r}")
            for r in TABLE2_RHOS
        ],
    ],
    "table3": [
        Row(IN_DOMAIN, "binocular", "psm", f"eval {ev} / train {tr}", preset, resolution=res)
        for ev, res in (("3840x2160", "gt"), ("960x540", "input"))
        for tr, preset in (
            ("3840x2160", "psm-bimodal-dda10"),
            ("960x540", "psm-bimodal-dda10-lowres-gt"),
        )
    ],
    "table4": [
        Row(split, "binocular", b, variant, preset, eval_split=eval_split)
        for split, eval_split in ((IN_DOMAIN, None), ("out-of-domain", "ood"))
        for b in ("psm", "hsm")
        for variant, preset in (
            ("original", f"{b}-original"),
            ("+BF", f"{b}-original-bf"),
            ("+SM", f"{b}-original-sm"),
            ("+CE+SM", f"{b}-ce-sm"),
            ("+Ours", f"{b}-bimodal-dda10"),
        )
    ],
}

#: What a profile's numbers stand for, said beside every reproduced table.
PROFILE_NOTES = {
    "tiny": "tiny profile: a few training steps on a handful of synthetic pairs; the numbers "
    "only show that the pipeline runs and are noise.",
    "cpu": "cpu profile: small models trained on 2 CPU cores on the procedural synthetic "
    "benchmark (input 64x128, GT 256x512); trends are comparable with the paper, magnitudes "
    "are not.",
    "paper": "paper profile: the published settings on the real datasets (GPU).",
}


def rows(table: str) -> list[Row]:
    """The rows of ``table`` (``table1`` .. ``table4``)."""
    if table not in TABLE_ROWS:
        raise ValueError(f"no reproduction defined for {table!r}; valid: {sorted(TABLE_ROWS)}")
    return TABLE_ROWS[table]


def presets(table: str) -> list[str]:
    """The distinct presets a table trains (in row order)."""
    return list(dict.fromkeys(r.preset for r in rows(table)))


def table_metrics(table: str) -> list[str]:
    """The metric columns reproduced for ``table`` (Table 4 also has EPE sigma(1), sigma(2))."""
    rows(table)
    return METRICS_TABLE4 if table == "table4" else METRICS


def evaluate_row(
    row: Row,
    *,
    profile: str,
    seed: int = 0,
    runs_dir=None,
    overrides=None,
    progress=False,
    reference: bool = True,
) -> dict:
    """Train (if needed) and evaluate the run of one row for one seed: aggregated metrics.

    The returned dict also holds ``PER_IMAGE``: the evaluation's per-image rows (sorted by pair
    name), from which :func:`seed_records` builds the paired samples of the verdicts.
    ``reference``: read the evaluation from the committed shard of the run when there is one
    (:func:`smdnets.paper.reference.committed.reference_evaluation`; ``SMDNETS_SHARDS=off`` or
    False: always train and evaluate in ``runs_dir``).
    """
    if reference:
        from smdnets.paper.reference.committed import reference_evaluation

        found = reference_evaluation(row, profile=profile, seed=seed, overrides=overrides)
        if found is not None:
            return {
                **found["metrics"],
                PER_IMAGE: found["per_image"],
                EVAL_KEY: found["key"],
                SEED: seed,
            }
    changes = {"optim.seed": seed, **(overrides or {})}
    run = experiments.run(
        row.preset, profile, overrides=changes, runs_dir=runs_dir, evaluate=False, progress=progress
    )
    where = dict(
        split=row.eval_split,
        postprocess=row.postprocess,
        resolution=row.resolution,
        dataset=row.dataset,
        dataset_kw=row.dataset_kw or None,
    )
    summary = run.evaluate(**where, progress=progress)
    key = run.evaluation_key(**where)
    return {**summary, PER_IMAGE: run.per_image_rows(key), EVAL_KEY: key, SEED: seed}


#: Keys of the dicts of :func:`evaluate_row` that are not metrics: the evaluation's per-image
#: rows, its key in the run store (``test/none/gt``) and the training seed.
PER_IMAGE, EVAL_KEY, SEED = "_per_image", "_eval_key", "_seed"


def per_seed_samples(per_seed: list[dict], metric: str) -> np.ndarray | None:
    """``(n_seeds, n_images)`` values of ``metric``, paired by pair name; None if unavailable.

    Only the pairs evaluated in every seed count (the same test set gives the same pairs).
    """
    frames = [m.get(PER_IMAGE) for m in per_seed]
    if any(f is None or not len(f) or metric not in f for f in frames):
        return None
    names = set(frames[0]["name"])
    for f in frames[1:]:
        names &= set(f["name"])
    if not names:
        return None
    order = sorted(names)
    return np.stack([f.set_index("name").loc[order, metric].to_numpy(dtype=float) for f in frames])


def reproduce(
    table: str,
    *,
    profile: str,
    seeds=(0,),
    runs_dir=None,
    overrides: dict | None = None,
    progress: bool = False,
    only=None,
) -> pd.DataFrame:
    """The reproduced numbers of ``table`` as a long frame (mean and std over seeds).

    Args:
        table: ``table1`` .. ``table4``.
        profile: ``tiny`` | ``cpu`` | ``paper``.
        seeds: training seeds; each row is trained once per seed (runs shared across tables).
        runs_dir: the run store (default ``$SMDNETS_RUNS`` or ``./runs``).
        overrides: config keys applied to every row (e.g. ``{"data.root": ...}``).
        progress: progress bars.
        only: only the rows trained by these presets (default: every row); a rebuild of a
            subset of the book (:func:`smdnets.paper.reference.rebuilds.rebuild`).

    Returns:
        DataFrame with columns table, split, mode, backbone, variant, metric, value (mean over
        seeds), std (over seeds, NaN for one seed), n (seeds), n_images (test pairs of the
        evaluation, the smallest over seeds), preset, profile.
    """
    records = []
    for row in rows(table):
        if only is not None and row.preset not in only:
            continue
        per_seed = [
            evaluate_row(
                row,
                profile=profile,
                seed=s,
                runs_dir=runs_dir,
                overrides=overrides,
                progress=progress,
            )
            for s in seeds
        ]
        metrics = METRICS_TABLE4 if table == "table4" else METRICS
        records += seed_records(TABLES[table], row, per_seed, metrics=metrics, profile=profile)
    return pd.DataFrame(records)


def seed_records(table_id: str, row: Row, per_seed: list[dict], *, metrics, profile: str):
    """Long-format records of one row: the mean and std over seeds of each metric, and the
    per-seed, per-image ``samples`` (``(n_seeds, n_images)``, None without per-image rows) that
    the verdicts of :mod:`smdnets.paper.stats.verdicts` use.

    Args:
        table_id: the paper table's id in ``reported.csv``.
        row: the row (its paper keys are copied).
        per_seed: the aggregated metrics of each seed's evaluation.
        metrics: the metric names to report.
        profile: the profile that made them.
    """
    records = []
    for metric in metrics:
        values = np.array([m.get(metric, np.nan) for m in per_seed], dtype=float)
        samples = per_seed_samples(per_seed, metric)
        records.append(
            {
                "table": table_id,
                "split": row.split,
                "mode": row.mode,
                "backbone": row.backbone,
                "variant": row.variant,
                "metric": metric,
                "value": float(np.nanmean(values)) if np.isfinite(values).any() else np.nan,
                "std": float(np.std(values, ddof=1)) if len(values) > 1 else np.nan,
                "n": len(values),
                "n_images": min(int(m.get("n_images", 0)) for m in per_seed),
                "preset": row.preset,
                "profile": profile,
                "samples": samples,
                # per seed, for the reference results (smdnets.paper.reference.result_files)
                "seed_values": values.tolist(),
                "seeds": [m.get(SEED) for m in per_seed],
                "eval_keys": [m.get(EVAL_KEY) for m in per_seed],
            }
        )
    return records
