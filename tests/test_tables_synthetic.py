"""Reproduced tables: checks, descriptions and the Fig. 6 helpers."""

import numpy as np
import pandas as pd
import pytest

from smdnets.paper.figures import fig6_qualitative as qualitative
from smdnets.paper.tables import claims as table_claims
from smdnets.paper.tables import reported, seeds
from smdnets.paper.tables import synthetic as synthetic_tables
from smdnets.paper.tables import synthetic_page as table_page


def _fake_results(table: str, n_images: int = 4) -> pd.DataFrame:
    """The paper's own numbers in the layout of ``tables.reproduce`` (one seed)."""
    df = reported.paper_rows(table)
    df = df[df["metric"].isin(synthetic_tables.table_metrics(table))].copy()
    df["std"], df["n"], df["n_images"] = np.nan, 1, n_images
    return df


def test_resolve_seeds():
    assert seeds.resolve_seeds(None, "tiny") == seeds.default_seeds("tiny")
    assert seeds.resolve_seeds(3, "cpu") == (3,)
    assert seeds.resolve_seeds([0, 1], "cpu") == (0, 1)
    with pytest.raises(ValueError, match="empty"):
        seeds.resolve_seeds([], "cpu")


def test_seed_lists_parse_one_way_for_the_environment_and_the_cli(monkeypatch):
    from smdnets.cli import main

    assert seeds.parse_seeds(" 0, 1,2,", source="x") == (0, 1, 2)
    with pytest.raises(ValueError, match=r"^--seeds must be comma-separated integers.*'0,a'"):
        seeds.parse_seeds("0,a", source="--seeds")
    with pytest.raises(ValueError, match="^x is empty"):
        seeds.parse_seeds(",", source="x")
    monkeypatch.setenv("SMDNETS_SEEDS", "3,4")
    assert seeds.default_seeds("tiny") == (3, 4)
    monkeypatch.setenv("SMDNETS_SEEDS", "0;1")
    with pytest.raises(ValueError, match="SMDNETS_SEEDS .*unset it"):
        seeds.default_seeds("cpu")
    assert main(["plan", "--profile", "tiny", "--seeds", "0,a"]) == 2  # a usage error


@pytest.mark.parametrize("table", ["table1", "table2", "table3", "table4"])
def test_problems_empty_on_complete_results(table):
    assert table_page.problems(_fake_results(table), table) == []


def test_problems_names_missing_rows_nan_values_and_no_images():
    df = _fake_results("table2")
    df = df[df["variant"] != "dda rho=0"]
    df.loc[(df["variant"] == "random") & (df["metric"] == "EPE_avg"), "value"] = np.nan
    df.loc[df["variant"] == "dda rho=20", "n_images"] = 0
    found = table_page.problems(df, "table2")
    assert any("dda rho=0: missing" in p for p in found)
    assert any("random: EPE_avg missing or not finite" in p for p in found)
    assert any("dda rho=20: evaluated on no test pair" in p for p in found)
    assert len(found) == 3


def test_describe_states_profile_data_seeds_and_noise():
    df = _fake_results("table4", n_images=7)
    text = table_page.describe(df, "table4", profile="tiny", seeds=(0,))
    assert synthetic_tables.PROFILE_NOTES["tiny"] in text
    assert "synthetic-tiny" in text and "split `test`: 7 pairs" in text
    assert "split `ood`: 7 pairs" in text  # Table 4's out-of-domain rows
    assert "noise" in text.lower()
    text = table_page.describe(df, "table4", profile="cpu", seeds=(0, 1))
    assert "std over seeds" in text and "These numbers are noise" not in text


def test_seed_table_shows_spread():
    df = pd.DataFrame(
        [
            {"split": "s", "mode": "t", "backbone": "b", "variant": "v", "metric": "EPE_avg",
             "value": 1.234, "std": 0.5},
            {"split": "s", "mode": "t", "backbone": "b", "variant": "w", "metric": "EPE_avg",
             "value": 2.0, "std": np.nan},
        ]
    )  # fmt: skip
    wide = table_page.seed_table(df)
    assert wide.loc[("s", "t", "b", "v"), "EPE_avg"] == "1.23 ± 0.50"
    assert wide.loc[("s", "t", "b", "w"), "EPE_avg"] == "2.00"


def test_discontinuity_center_is_on_the_largest_jump():
    gt = np.full((40, 60), 5.0, dtype=np.float32)
    gt[:, 30:] = 6.5  # a small step at x = 30
    gt[10:20, 10:20] = 25.0  # a square with a large jump
    x, y = qualitative.discontinuity_center(gt, patch=9)
    assert 6 <= x <= 24 and 6 <= y <= 24  # near the square, not the small step
    # its window reaches the square's boundary
    assert gt[max(y - 4, 0) : y + 5, max(x - 4, 0) : x + 5].max() == 25.0
    flat = np.ones((20, 20), dtype=np.float32)
    assert qualitative.discontinuity_center(flat, patch=5) == (10, 10)


@pytest.mark.slow
def test_reproduce_table2_then_checks_and_claims(tmp_path):
    results = synthetic_tables.reproduce(
        "table2",
        profile="tiny",
        runs_dir=tmp_path,
        overrides={"optim.steps": 2, "eval.max_images": 1},
    )
    assert table_page.problems(results, "table2") == []
    assert (results["n_images"] > 0).all()
    claims = table_claims.claims_for("table2", results)
    assert len(claims) == 3 and all(c.held is not None for c in claims)
    wide = reported.side_by_side(results, "table2", metrics=synthetic_tables.METRICS)
    assert np.isfinite(wide.xs("paper", axis=1, level=1).to_numpy(dtype=float)).all()


@pytest.mark.slow
def test_fig6_maps_and_figure(tmp_path):
    q = qualitative.fig6_maps(profile="tiny", runs_dir=tmp_path, overrides={"optim.steps": 2})
    assert list(q.disparity) == ["original", "+BF", "+SM", "+CE+SM", "+Ours"]
    H, W = q.gt.shape
    for m in q.disparity:
        assert q.disparity[m].shape == (H, W) and np.isfinite(q.disparity[m]).all()
        err = q.error[m]
        assert np.isnan(err[~q.valid]).all() and np.isfinite(err[q.valid]).all()
    assert q.image.shape == (H, W, 3)
    assert np.isfinite(q.metrics["SEE3_avg"]).all()
    assert q.runs["original"] == q.runs["+BF"] == q.runs["+SM"]  # post-processing, one run
    fig = qualitative.plot_fig6(q)
    assert len(fig.axes) >= 4 * 6


def test_table2_rhos_are_set_in_one_place(monkeypatch):
    """Changing Table 2's rho values is one edit: presets, rows and claim checks follow."""
    from smdnets.engine import presets
    from smdnets.paper.tables import claims as table_claims

    assert [r.variant for r in synthetic_tables.rows("table2")][1:] == [
        f"dda rho={r}" for r in presets.TABLE2_RHOS
    ]
    assert all(f"psm-bimodal-dda{r}" in presets.PRESETS for r in presets.TABLE2_RHOS)
    # with another set of rhos the checks follow (here: rho 5 added, its row absent -> missing)
    claims = table_claims.claims_table2(reported.paper_rows("table2"), rhos=(0, 5, 10, 20))
    labels = [c.label for c in claims[1].checks]
    assert "SEE3_avg rho10 vs dda rho=5" in labels and len(labels) == 2 * 4
    assert claims[1].verdict == "missing" and claims[0].verdict == "held"
    monkeypatch.setattr(presets, "TABLE2_RHOS", (0, 10))
    assert len(table_claims.claims_table2(reported.paper_rows("table2"))[1].checks) == 2 * 2
