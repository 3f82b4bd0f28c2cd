"""What a Table 1-4 page shows beside its numbers: description, checks, seed table, runs, plot."""

from __future__ import annotations

import numpy as np
import pandas as pd

from smdnets.engine import experiments
from smdnets.paper.tables.synthetic import IN_DOMAIN, PROFILE_NOTES, presets, rows, table_metrics

__all__ = [
    "ROW_KEYS",
    "data_description",
    "describe",
    "plot_comparison",
    "problems",
    "provenance",
    "resolution_note",
    "seed_table",
]

ROW_KEYS = ["split", "mode", "backbone", "variant"]


def data_description(table: str, *, profile: str, results: pd.DataFrame | None = None) -> str:
    """Which data made a reproduced table: dataset, root folder, test split and pairs."""
    from smdnets.engine.training_data import data_root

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
    from smdnets.engine.training_data import build_dataset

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
    from smdnets.paper.tables.reported import paper_rows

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
        " ".join(
            v for v in (r.split if r.split != IN_DOMAIN else "", r.mode, r.backbone, r.variant) if v
        )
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
