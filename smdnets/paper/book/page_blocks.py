"""What a book page shows first: the verdicts of its claims, the seeds behind its rows, and
tables narrow enough to read at 800 px.

The notebooks compute their numbers with :mod:`smdnets.paper.tables.synthetic`,
:mod:`smdnets.paper.tables.reported`, :mod:`smdnets.paper.tables.claims` and
:mod:`smdnets.paper.tables.real`; this module only presents them (no number is recomputed):

- :func:`claims_summary`, :func:`checks_compact` and :func:`verdict_markdown`: one row per claim,
  one row per check (no joined-evidence cell), one line of verdicts for the top of a page;
- :func:`seed_points` and :func:`plot_seeds`: every row's metric per training seed, its mean with
  the seed interval and the paper's value (Tables 1-4);
- :func:`split_columns`: a wide table as several tables of at most ``max_columns`` columns
  (:func:`labelled` first, so that every part keeps its rows' labels);
- :func:`markdown_table` and :func:`markdown_cell`: the same tables as markdown text, for the
  landing page, the terminal report and closing notes.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from smdnets.paper.stats.verdicts import LEVEL, t_quantile

__all__ = [
    "MAX_COLUMNS",
    "MAX_CELL",
    "checks_compact",
    "claims_summary",
    "cell_text",
    "clip_text",
    "labelled",
    "markdown_cell",
    "markdown_table",
    "normalised_points",
    "plot_seeds",
    "row_label",
    "seed_points",
    "show",
    "split_columns",
    "verdict_markdown",
]

#: The most columns (index included) a table on a book page has: it fits 800 px.
MAX_COLUMNS = 9

#: The longest text a table cell shows (characters); longer text is cut with its length said.
MAX_CELL = 200

_KINDS = ("held", "not held", "inconclusive", "missing")


def _label(verdict: str, profile: str | None) -> str:
    from smdnets.paper.reference.committed import label

    return verdict if profile is None else label(verdict, profile)


def claims_summary(claims, *, profile: str | None = None) -> pd.DataFrame:
    """One row per claim: id, claim, verdict and how many of its checks held / were not held /
    were inconclusive / missing (:class:`smdnets.paper.tables.claims.Claim` objects). ``profile``:
    verdicts say "interim (k of N shards)" while that profile's plan is incomplete."""
    records = []
    for c in claims:
        counts = {k: sum(k == check.verdict for check in c.checks) for k in _KINDS}
        verdict = _label(c.verdict, profile)
        records.append({"id": c.id, "claim": c.text, "verdict": verdict, **counts})
    return pd.DataFrame(records, columns=["id", "claim", "verdict", *_KINDS])


def _interval(check) -> str:
    if not np.isfinite(check.effect):
        return "-"
    if check.lo == check.hi or not np.isfinite(check.lo):
        return f"{100 * check.effect:+.1f}"
    return f"{100 * check.effect:+.1f} [{100 * check.lo:+.1f}, {100 * check.hi:+.1f}]"


def checks_compact(claims, *, profile: str | None = None) -> pd.DataFrame:
    """One row per check: claim id, check, verdict, effect [90 % interval] in %, seeds, pairs.

    The effect is the relative difference ``mean(A) / mean(B) - 1`` of
    :mod:`smdnets.paper.stats.verdicts`; an "on par" check names its tolerance in the check column.
    ``profile``: as for :func:`claims_summary`.
    """
    records = []
    for c in claims:
        for k in c.checks:
            label = k.label + (f" (tol. +{100 * k.tolerance:.0f} %)" if k.kind == "par" else "")
            records.append(
                {
                    "id": c.id,
                    "check": label,
                    "verdict": _label(k.verdict, profile),
                    "effect % [90 %]": _interval(k),
                    "seeds": k.n_seeds,
                    "pairs": k.n_images,
                }
            )
    return pd.DataFrame(
        records, columns=["id", "check", "verdict", "effect % [90 %]", "seeds", "pairs"]
    )


def verdict_markdown(claims, *, profile: str | None = None) -> str:
    """Markdown for the top of a page: each claim with its verdict in bold (with "interim (k of
    N shards)" while the profile's reference plan is incomplete)."""
    lines = [f"- **{_label(c.verdict, profile)}**: {c.text} (`{c.id}`)" for c in claims]
    head = "**Verdicts of this build**"
    if profile is not None:
        head += f" (profile `{profile}`"
        head += ": a preview, noise from a few training steps)" if profile == "tiny" else ")"
    return head + "\n\n" + "\n".join(lines)


def row_label(row) -> str:
    """A table row as one short label: split (when not in-domain), mode, backbone, variant."""
    parts = [row.split if row.split != "in-domain" else "", row.mode, row.backbone, row.variant]
    return " ".join(str(p) for p in parts if p)


def seed_points(results: pd.DataFrame, table: str, metric: str, *, level: float = LEVEL):
    """Every row's ``metric`` per seed, mean, seed interval and the paper's value.

    The per-seed value is the seed's aggregated metric (``seed_values`` of
    :func:`smdnets.paper.tables.synthetic.seed_records`, whose mean is the table's value), else the
    seed's mean over its test pairs (``samples``, what the verdicts compare), else the row's value.
    The interval is ``mean +- t * std / sqrt(n)`` at ``level`` over the seeds (NaN for one seed).

    Returns:
        DataFrame with columns label, seeds (array), mean, lo, hi, paper (NaN when the paper
        has no such row), in the rows' order.
    """
    from smdnets.paper.tables.reported import paper_rows

    sel = results[results["metric"] == metric].reset_index(drop=True)
    paper = paper_rows(table)
    paper = paper[paper["metric"] == metric]
    keys = ["split", "mode", "backbone", "variant"]
    merged = sel.merge(
        paper[keys + ["value"]].rename(columns={"value": "paper"}), on=keys, how="left"
    )
    records = []
    for r in merged.itertuples():
        samples = getattr(r, "samples", None)
        if isinstance(getattr(r, "seed_values", None), list | tuple | np.ndarray):
            seeds = np.asarray(r.seed_values, dtype=float)
        elif isinstance(samples, np.ndarray) and samples.size:
            with np.errstate(invalid="ignore"):
                seeds = np.nanmean(np.atleast_2d(samples), axis=1)
        else:
            seeds = np.array([r.value], dtype=float)
        seeds = seeds[np.isfinite(seeds)]
        mean = float(seeds.mean()) if seeds.size else np.nan
        if seeds.size > 1:
            half = t_quantile(0.5 + level / 2, seeds.size - 1) * seeds.std(ddof=1)
            half /= np.sqrt(seeds.size)
            lo, hi = mean - half, mean + half
        else:
            lo = hi = np.nan
        records.append(
            {
                "label": row_label(r),
                "seeds": seeds,
                "mean": mean,
                "lo": lo,
                "hi": hi,
                "paper": r.paper,
            }
        )
    return pd.DataFrame(records, columns=["label", "seeds", "mean", "lo", "hi", "paper"])


def normalised_points(frame: pd.DataFrame) -> pd.DataFrame:
    """:func:`seed_points` on one scale for both sides: the reproduced values divided by the
    mean of the reproduced row means, the paper's by the mean of the paper's values, each over
    the rows of the same split (in-domain / out-of-domain), so 1.2 means "20 % above the
    table's average row" for the reproduction and for the paper alike (their pixels are of
    other images: only relative positions compare)."""
    out = frame.copy()
    split = out["label"].str.startswith("out-of-domain")
    for group in (split, ~split):
        if not group.any():
            continue
        ours = float(np.nanmean(out.loc[group, "mean"]))
        paper = out.loc[group, "paper"].astype(float)
        theirs = float(np.nanmean(paper)) if np.isfinite(paper).any() else np.nan
        for column in ("mean", "lo", "hi"):
            out.loc[group, column] = out.loc[group, column] / ours
        out.loc[group, "seeds"] = pd.Series(
            [np.asarray(s, dtype=float) / ours for s in out.loc[group, "seeds"]],
            index=out.index[group],
            dtype=object,
        )
        out.loc[group, "paper"] = paper / theirs
    return out


def plot_seeds(results: pd.DataFrame, table: str, metrics=("SEE3_avg", "EPE_avg"), *, title=""):
    """Tables 1-4: one panel per metric, one line per row: the seeds (dots), their mean with
    the 90 % seed interval (bar) and the paper's value (diamond), all on ONE axis that means
    the same for both: each row relative to the mean row of its split
    (:func:`normalised_points`; the paper's numbers are on UnrealStereo4K at full size, so
    only relative positions compare). 7 in wide, every text at least 9 pt as shown."""
    import matplotlib.pyplot as plt

    from smdnets.figure_style import legible, short_label
    from smdnets.plotting import seed_dots

    frames = [normalised_points(seed_points(results, table, m)) for m in metrics]
    n = len(frames[0]) if frames else 0
    fig, axes = plt.subplots(
        1,
        len(metrics),
        figsize=(7.0, 1.3 + 0.34 * max(n, 2)),
        squeeze=False,
        sharey=True,
        layout="constrained",
    )
    for ax, metric, frame in zip(axes[0], metrics, frames):
        labels = [short_label(s, 28) for s in frame["label"]]
        seed_dots(
            ax,
            labels,
            list(frame["seeds"]),
            lo=frame["lo"],
            hi=frame["hi"],
            paper=frame["paper"],
            xlabel=f"{metric} / mean row of its split",
            paper_label="paper",
            same_axis=True,
        )
        ax.axvline(1.0, color="0.6", lw=0.8, zorder=0)
    n_seeds = max((len(s) for f in frames for s in f["seeds"]), default=0)
    note = (
        f"{n_seeds} seeds, bar = {100 * LEVEL:.0f} % seed interval; diamond = the paper"
        if n_seeds > 1
        else "one seed: no seed interval; diamond = the paper"
    )
    fig.suptitle(f"{title} ({note})" if title else note, fontsize=9)
    return legible(fig)


def split_columns(frame: pd.DataFrame, max_columns: int = MAX_COLUMNS) -> list[pd.DataFrame]:
    """``frame`` as consecutive tables of at most ``max_columns`` columns, index included
    (every level of the index counts as a column and is repeated in every part).

    A column MultiIndex (metric, reproduced / paper / diff) is split at its first level only,
    so that a metric's columns stay together.
    """
    per = max(1, max_columns - frame.index.nlevels)
    if isinstance(frame.columns, pd.MultiIndex):
        groups = list(dict.fromkeys(frame.columns.get_level_values(0)))
        width = max(1, len(frame.columns) // max(1, len(groups)))
        step = max(1, per // width)
        return [frame[groups[i : i + step]] for i in range(0, len(groups), step)]
    return [frame.iloc[:, i : i + per] for i in range(0, max(1, frame.shape[1]), per)]


def labelled(frame: pd.DataFrame, max_labels: int = 2) -> pd.DataFrame:
    """``frame`` with its leading text columns (at most ``max_labels``: e.g. a benchmark's
    ``impl`` and ``pass``) moved into the index, so that every part of :func:`split_columns`
    still says which row it shows. A frame whose index is already set, or that starts with a
    number column, is returned as it is."""
    if not isinstance(frame.index, pd.RangeIndex) or isinstance(frame.columns, pd.MultiIndex):
        return frame
    keys = []
    for column in frame.columns[:max_labels]:
        if not _is_text(frame[column]):
            break
        keys.append(column)
    if not keys or len(keys) == frame.shape[1]:
        return frame
    return frame.set_index(keys)


def clip_text(frame, limit: int = MAX_CELL):
    """``frame`` (a DataFrame or Series) with every text cell longer than ``limit`` characters
    cut, ending in ``... (+N chars)``; lists and dicts are shown as text first. Numbers are
    never changed."""

    def clip(v):
        if isinstance(v, list | tuple | dict | set):
            v = ", ".join(map(str, v)) if not isinstance(v, dict) else str(v)
        if isinstance(v, str) and len(v) > limit:
            tail = f"... (+{len(v) - (limit - 16)} chars)"
            return v[: limit - len(tail)] + tail
        return v

    if isinstance(frame, pd.Series):
        return frame.map(clip) if _is_text(frame) else frame
    out = frame.copy()
    for column in out.columns:
        if _is_text(out[column]):
            out[column] = out[column].map(clip)
    return out


def _is_text(column: pd.Series) -> bool:
    """An object column (text, lists, dicts) or a text column (pandas >= 3: ``str``)."""
    return column.dtype == object or pd.api.types.is_string_dtype(column)


def cell_text(value, *, digits: int = 4) -> str:
    """One table cell as a reader should see it: NaN / None as a dash, floats to ``digits``
    significant digits (whole numbers as integers), dicts as ``key: value; ...`` and lists as
    ``a, b``, never a Python repr; text whole (the table wraps it)."""
    if value is None or (isinstance(value, float) and not np.isfinite(value) and value != value):
        return "–"
    if isinstance(value, dict):
        return "; ".join(f"{k}: {cell_text(v, digits=digits)}" for k, v in value.items()) or "–"
    if isinstance(value, list | tuple | set | np.ndarray):
        return ", ".join(cell_text(v, digits=digits) for v in value) or "–"
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, float | np.floating):
        v = float(value)
        if not np.isfinite(v):
            return "–" if v != v else ("∞" if v > 0 else "-∞")
        return str(int(v)) if v.is_integer() and abs(v) < 1e15 else f"{v:.{digits}g}"
    return str(value)


def markdown_cell(value) -> str:
    """One cell of a GitHub-flavoured markdown table: NaN as a dash, ``|`` escaped (it would
    end the cell), a line break as a space (it would end the row)."""
    if isinstance(value, float) and math.isnan(value):
        return "-"
    return str(value).replace("|", "\\|").replace("\n", " ")


def markdown_table(frame: pd.DataFrame, *, index: bool = False) -> str:
    """A GitHub-flavoured markdown table of ``frame``, every cell through
    :func:`smdnets.paper.book.page_blocks.markdown_cell` (floats as printed by pandas)."""
    if index:
        frame = frame.reset_index()
    head = [markdown_cell(c) for c in frame.columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += [
        "| " + " | ".join(markdown_cell(v) for v in row) + " |" for row in frame.itertuples(False)
    ]
    return "\n".join(lines)


#: The styles of :func:`show`: text wraps inside its cell (no cut, no sideways overflow).
_WRAP = [
    {
        "selector": "td, th",
        "props": [
            ("white-space", "normal"),
            ("word-break", "break-word"),
            ("max-width", "28em"),
            ("text-align", "left"),
        ],
    }
]


def show(frame, *, index: bool | None = None, digits: int = 4, caption: str | None = None):
    """A table for a book page (a pandas Styler): no 0..N index column (``index`` None: hidden
    when it is a RangeIndex), every cell through :func:`cell_text` (a dash for NaN, no reprs,
    no cut text: long cells wrap), an optional caption above it."""
    frame = frame.to_frame() if isinstance(frame, pd.Series) else frame
    if index is None:
        index = not isinstance(frame.index, pd.RangeIndex)
    styler = frame.style.format(lambda v: cell_text(v, digits=digits))
    styler = styler.format_index(lambda v: cell_text(v, digits=digits), axis=0)
    styler = styler.set_table_styles(_WRAP)
    if not index:
        styler = styler.hide(axis="index")
    if caption:
        styler = styler.set_caption(caption)
    return styler
