"""The numbers printed in the paper's tables (``reported.csv``) and a reproduced table beside them.

Every number printed in the paper's tables is shipped in ``smdnets/resources/reported.csv`` (444
rows: table, split, mode, backbone, variant, metric, value, note). Reproduced results use the same
long format, so a table is a join on (table, split, mode, backbone, variant, metric)."""

from __future__ import annotations

from importlib import resources

import pandas as pd

__all__ = [
    "KEYS",
    "METRIC_FAMILIES",
    "TABLES",
    "load_reported",
    "metric_groups",
    "paper_rows",
    "resolve_table",
    "side_by_side",
]

KEYS = ["table", "split", "mode", "backbone", "variant"]

#: Tables of the paper by short name (as used in notebooks) -> table id in reported.csv.
TABLES = {
    "table1": "table1_output_representation",
    "table2": "table2_sampling",
    "table3": "table3_gt_resolution",
    "table4": "table4_unrealstereo4k",
    "table5": "table5_kitti_validation",
    "table6": "table6_kitti_test",
    "table7": "table7_middlebury",
}


def load_reported() -> pd.DataFrame:
    """All numbers printed in the paper's tables, one row per (row, metric)."""
    with resources.files("smdnets.resources").joinpath("reported.csv").open() as f:
        return pd.read_csv(f)


def resolve_table(table: str) -> str:
    """The table id in reported.csv of ``table``, given by short name (``"table1"``, see
    :data:`TABLES`) or by its full id; ValueError naming the valid ones."""
    if table in TABLES.values():
        return table
    if table in TABLES:
        return TABLES[table]
    raise ValueError(
        f"unknown table {table!r}; valid: {sorted(TABLES)} or {sorted(TABLES.values())}"
    )


def paper_rows(table: str, **filters: str) -> pd.DataFrame:
    """The paper's rows of one table, optionally filtered by column values (e.g. split=...)."""
    df = load_reported()
    df = df[df["table"] == resolve_table(table)]
    for column, value in filters.items():
        if column not in df.columns:
            raise ValueError(f"unknown column {column!r}; valid: {list(df.columns)}")
        df = df[df[column] == value]
    return df.reset_index(drop=True)


#: Metric families: a book table shows one family at a time so that it fits the page.
METRIC_FAMILIES = {"SEE3": "SEE3_", "SEE5": "SEE5_", "EPE": "EPE_"}


def metric_groups(metrics: list[str]) -> dict[str, list[str]]:
    """``metrics`` split by family (SEE3, SEE5, EPE; anything else under its own name).

    Example: ``["SEE3_avg", "SEE3_s1", "EPE_avg"]`` -> ``{"SEE3": [...2], "EPE": ["EPE_avg"]}``.
    """
    out: dict[str, list[str]] = {}
    for metric in metrics:
        family = next((f for f, pre in METRIC_FAMILIES.items() if metric.startswith(pre)), metric)
        out.setdefault(family, []).append(metric)
    return out


def _compact_rows(wide: pd.DataFrame) -> pd.DataFrame:
    """One row label made of the index levels that vary (constant ones say nothing per row)."""
    names = list(wide.index.names)
    keep = [i for i in range(len(names)) if wide.index.get_level_values(i).nunique() > 1]
    keep = keep or [len(names) - 1]
    labels = [" / ".join(str(key[i]) for i in keep) for key in wide.index]
    return wide.set_axis(pd.Index(labels, name=" / ".join(names[i] for i in keep)), axis=0)


def side_by_side(
    reproduced: pd.DataFrame,
    table: str,
    metrics: list[str] | None = None,
    *,
    compact: bool = False,
):
    """Wide table of reproduced | paper | difference for every row of ``reproduced``.

    Args:
        reproduced: long frame with columns ``split, mode, backbone, variant, metric, value``
            (``table`` optional) and optionally ``std`` and ``n`` (seeds); variant names must
            be the paper's (see ``paper_rows(table).variant.unique()``).
        table: the paper table (``"table1"`` or its full id).
        metrics: metric columns to show, in order (default: all reproduced metrics).
        compact: label each row by the keys that vary across the table only (one index
            column, e.g. ``psm / dim5 bimodal``), so that a book page fits it.

    Returns:
        DataFrame indexed by (split, mode, backbone, variant) (one label with ``compact``) with
        a column MultiIndex (metric, ["reproduced", "paper", "diff"]); ``diff`` = reproduced -
        paper.
    """
    table_id = resolve_table(table)
    rep = reproduced.copy()
    rep["table"] = table_id
    paper = paper_rows(table_id)[KEYS + ["metric", "value"]].rename(columns={"value": "paper"})
    merged = rep.merge(paper, on=KEYS + ["metric"], how="left")
    merged = merged.rename(columns={"value": "reproduced"})
    merged["diff"] = merged["reproduced"] - merged["paper"]
    wide = merged.pivot_table(
        index=KEYS[1:], columns="metric", values=["reproduced", "paper", "diff"], dropna=False
    )
    # dropna=False keeps rows the paper did not report, but also builds the full product of the
    # index levels (e.g. active x psm): keep only the reproduced rows, in their order
    rows = pd.MultiIndex.from_frame(rep[KEYS[1:]].drop_duplicates())
    wide = wide.reindex(rows).swaplevel(0, 1, axis=1)
    order = metrics or [m for m in dict.fromkeys(rep["metric"])]
    columns = [(m, kind) for m in order for kind in ("reproduced", "paper", "diff")]
    wide = wide.reindex(columns=pd.MultiIndex.from_tuples(columns)).round(2)
    return _compact_rows(wide) if compact else wide
