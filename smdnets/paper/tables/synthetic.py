"""Which runs make which row of the paper's tables, and the reproduced tables themselves.

Each table of the paper is a list of :class:`Row`: the paper's keys (split, mode, backbone, variant,
exactly as in ``reported.csv``) and how to get the number: a preset (trained once per profile and
seed through :mod:`smdnets.engine.experiments`) and an evaluation of it (split, post-processing,
output grid). Rows share runs as the paper's tables do: Table 1's PSM bimodal row is Table 2's
"random" row, Table 2's rho = 10 row is Table 3's 4K/4K row and Table 4's "+Ours", and BF and SM are
post-processing of the ``original`` run. :func:`reproduce` returns a long frame in the layout of
:func:`smdnets.paper.tables.claims.load_reported`, ready for
:func:`smdnets.paper.tables.claims.side_by_side` and the claim checks. One ablation variant beside
its closest row is :mod:`smdnets.paper.tables.ablation`; the status of every claim is
:mod:`smdnets.paper.book.status_data`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from smdnets.engine import experiments
from smdnets.engine.presets import TABLE2_RHOS
from smdnets.paper.tables.claims import TABLES

__all__ = [
    "METRICS",
    "METRICS_TABLE4",
    "PROFILE_NOTES",
    "ROW_KEYS",
    "Row",
    "TABLE_ROWS",
    "data_description",
    "describe",
    "evaluate_row",
    "per_seed_samples",
    "plot_comparison",
    "presets",
    "problems",
    "provenance",
    "reproduce",
    "resolution_note",
    "rows",
    "seed_records",
    "seed_table",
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
_IN = "in-domain"

TABLE_ROWS: dict[str, list[Row]] = {
    "table1": [
        Row(_IN, mode, backbone, _OUT[out], f"{prefix}-{out}-random")
        for mode, backbone, prefix in (
            ("binocular", "unet", "unet"),
            ("binocular", "psm", "psm"),
            ("monocular", "unet", "unet-mono"),
            ("active", "hsm", "hsm-active"),
        )
        for out in ("disparity", "unimodal", "bimodal")
    ],
    "table2": [
        Row(_IN, "binocular", "psm", "random", "psm-bimodal-random"),
        *[Row(_IN, "binocular", "psm", f"dda rho={r}", f"psm-bimodal-dda{r}") for r in TABLE2_RHOS],
    ],
    "table3": [
        Row(_IN, "binocular", "psm", f"eval {ev} / train {tr}", preset, resolution=res)
        for ev, res in (("3840x2160", "gt"), ("960x540", "input"))
        for tr, preset in (
            ("3840x2160", "psm-bimodal-dda10"),
            ("960x540", "psm-bimodal-dda10-lowres-gt"),
        )
    ],
    "table4": [
        Row(split, "binocular", b, variant, preset, eval_split=eval_split)
        for split, eval_split in ((_IN, None), ("out-of-domain", "ood"))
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


def provenance(table: str, *, profile: str, seeds=(0,), runs_dir=None) -> pd.DataFrame:
    """The runs behind a reproduced table: preset, seed, run directory (or committed shard),
    steps, test images."""
    from smdnets.paper.reference.committed import load, shard_for

    records = []
    for preset in presets(table):
        for seed in seeds:
            config = experiments.resolve(preset, profile, {"optim.seed": seed})
            name = shard_for(config, profile)
            shard = load(profile, name) if name else None
            if shard is not None:  # the committed shard of the run
                run_name = f"{shard['run']} (shard {name})"
                n_images = {
                    k: int(e["metrics"].get("n_images", 0)) for k, e in shard["evaluations"].items()
                }
                log = pd.DataFrame(shard["train_log"])
            else:
                run_dir = experiments.run_dir_for(config, runs_dir)
                run = experiments.Run(dir=run_dir, config=config)
                run_name = run_dir.name
                n_images = {k: int(v.get("n_images", 0)) for k, v in run.metrics.items()}
                log = run.train_log
            records.append(
                {
                    "preset": preset,
                    "seed": seed,
                    "run": run_name,
                    "steps": int(log["step"].max()) if len(log) else 0,
                    "dataset": config.data.dataset,
                    "test images": n_images,
                }
            )
    return pd.DataFrame(records)


def plot_comparison(results: pd.DataFrame, table: str, *, metric: str = "SEE3_avg", ax=None):
    """Grouped horizontal bars of one metric, reproduced (with its seed spread) beside the
    paper's, both on ONE scale: each row relative to the mean row of its split (in- or
    out-of-domain), since the two sides' pixels are of other images and only the rows'
    relative positions compare. 7 in wide, every text at least 9 pt as shown."""
    import matplotlib.pyplot as plt

    from smdnets.figure_style import legible, short_label
    from smdnets.paper.tables.claims import paper_rows

    sel = results[results["metric"] == metric].reset_index(drop=True)
    paper = paper_rows(table)
    paper = paper[paper["metric"] == metric]
    keys = ["split", "mode", "backbone", "variant"]
    merged = sel.merge(paper[keys + ["value"]], on=keys, how="left", suffixes=("", "_paper"))
    ours = merged["value"].to_numpy(float).copy()
    spread = merged["std"].fillna(0).to_numpy(float).copy()
    theirs = merged["value_paper"].to_numpy(float).copy()
    for split in merged["split"].unique():
        rows = (merged["split"] == split).to_numpy()
        ours_mean, theirs_mean = np.nanmean(ours[rows]), np.nanmean(theirs[rows])
        ours[rows], spread[rows] = ours[rows] / ours_mean, spread[rows] / ours_mean
        theirs[rows] = theirs[rows] / theirs_mean if np.isfinite(theirs_mean) else np.nan
    labels = [
        " ".join(v for v in (r.split if r.split != _IN else "", r.mode, r.backbone, r.variant) if v)
        for r in merged.itertuples()
    ]
    if ax is None:
        _, ax = plt.subplots(figsize=(7.0, 1.2 + 0.36 * len(labels)))
    y = np.arange(len(labels))[::-1]
    ax.barh(y + 0.2, ours, 0.4, xerr=spread, label="reproduced (seed std)")
    ax.barh(y - 0.2, theirs, 0.4, label="paper", alpha=0.7)
    ax.axvline(1.0, color="0.5", lw=0.8)
    ax.set_yticks(y, [short_label(t, 34) for t in labels], fontsize=9)
    ax.set_xlabel(f"{metric} / mean row of its split (1 = the table's average row)", fontsize=9)
    ax.legend(fontsize=9)
    return legible(ax.figure)


# ---------------------------------------------------------------------------------------------
# What the notebooks say beside a reproduced table

ROW_KEYS = ["split", "mode", "backbone", "variant"]


def table_metrics(table: str) -> list[str]:
    """The metric columns reproduced for ``table`` (Table 4 also has EPE sigma(1), sigma(2))."""
    rows(table)
    return METRICS_TABLE4 if table == "table4" else METRICS


def data_description(table: str, *, profile: str, results: pd.DataFrame | None = None) -> str:
    """Which data made a reproduced table: dataset, root folder, test split and pairs."""
    from smdnets.engine.builders import data_root

    seen: dict[tuple, set] = {}
    for row in rows(table):
        config = experiments.resolve(row.preset, profile)
        split = row.eval_split or config.eval.split or config.data.test_split
        key = (config.data.dataset, data_root(config).name, split)
        n = set()
        if results is not None and "n_images" in results:
            sel = results
            for column in ROW_KEYS:
                sel = sel[sel[column] == getattr(row, column)]
            n = {int(v) for v in sel["n_images"].unique()}
        seen.setdefault(key, set()).update(n)
    kind = {"synthetic": f"the synthetic benchmark of the {profile} profile"}
    parts = []
    for (dataset, root, split), n in seen.items():
        count = "/".join(str(v) for v in sorted(n)) if n else "?"
        parts.append(f"{kind.get(dataset, dataset)} (`{root}`), split `{split}`: {count} pairs")
    return "; ".join(parts)


def describe(results: pd.DataFrame, table: str, *, profile: str, seeds) -> str:
    """A markdown paragraph stating the profile, the data (test pairs) and the seeds."""
    seeds = tuple(seeds)
    noun = "seed" if len(seeds) == 1 else "seeds"
    spread = (
        "one training run per row, no spread to show"
        if len(seeds) == 1
        else f"mean over {len(seeds)} training runs per row, error bars = std over seeds"
    )
    lines = [
        f"**Profile** `{profile}`: {PROFILE_NOTES[profile]}",
        f"**Data**: {data_description(table, profile=profile, results=results)}.",
        f"**Training {noun}**: {', '.join(map(str, seeds))} ({spread}).",
    ]
    if profile == "tiny":
        lines.append(
            "**These numbers are noise**: tiny runs train for a few steps only; the claims "
            "below are evaluated anyway and their verdicts mean nothing in this profile."
        )
    return "\n\n".join(lines)


def resolution_note(table: str, *, profile: str) -> str:
    """Markdown: which grids of this profile the paper's resolution labels stand for."""
    from smdnets.engine.builders import build_dataset

    config = experiments.resolve(rows(table)[0].preset, profile)
    sample = build_dataset(config, config.data.test_split)[0]
    (h, w), (H, W) = sample.left.shape[-2:], sample.disp.shape[-2:]
    return (
        f"The paper's labels name UnrealStereo4K's grids: here `3840x2160` stands for the GT grid "
        f"of the {profile} test pairs ({W}x{H}) and `960x540` for the network input ({w}x{h}), "
        f"a factor of {W / w:g}. Disparities are in input pixels throughout."
    )


def problems(results: pd.DataFrame, table: str) -> list[str]:
    """What must hold for a reproduced table in every profile; empty when all is well.

    Every row of the table is present with every metric finite, and was evaluated on at least
    one test pair (``n_images > 0``).
    """
    out = []
    for row in rows(table):
        sel = results
        for column in ROW_KEYS:
            sel = sel[sel[column] == getattr(row, column)]
        label = f"{row.split}/{row.backbone}/{row.mode}/{row.variant}"
        if len(sel) == 0:
            out.append(f"{label}: missing")
            continue
        for metric in table_metrics(table):
            values = sel.loc[sel["metric"] == metric, "value"]
            if len(values) == 0 or not np.isfinite(values.to_numpy(dtype=float)).all():
                out.append(f"{label}: {metric} missing or not finite")
        if "n_images" in sel and (sel["n_images"] <= 0).any():
            out.append(f"{label}: evaluated on no test pair")
    return out


def seed_table(results: pd.DataFrame, metrics: list[str] | None = None) -> pd.DataFrame:
    """Reproduced values as ``mean ± std`` strings over seeds (``mean`` alone for one seed)."""
    sel = results if metrics is None else results[results["metric"].isin(metrics)]
    text = [
        f"{v:.2f}" if not np.isfinite(s) else f"{v:.2f} ± {s:.2f}"
        for v, s in zip(sel["value"], sel["std"].fillna(np.nan))
    ]
    wide = sel.assign(text=text).pivot_table(
        index=ROW_KEYS, columns="metric", values="text", aggfunc="first", sort=False
    )
    order = metrics or list(dict.fromkeys(sel["metric"]))
    return wide.reindex(columns=order)
