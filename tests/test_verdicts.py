"""The verdict rule (smdnets.paper.stats.verdicts): quantiles, intervals, calibration under the
null, power under a clear effect, and every claim function turned 'not held' by contradicting
numbers."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from smdnets.paper.stats import verdicts
from smdnets.paper.stats.verdicts import compare, paired_interval, seeds_needed, t_quantile
from smdnets.paper.tables import claims as table_claims
from smdnets.paper.tables import reported


@pytest.mark.parametrize(
    ("df", "expected"),
    [(1, 6.3138), (2, 2.9200), (3, 2.3534), (5, 2.0150), (10, 1.8125), (30, 1.6973), (0, 1.6449)],
)
def test_t_quantile_matches_the_tables(df, expected):
    """95th percentiles of Student's t (printed tables), the 90 % two-sided level."""
    assert t_quantile(0.95, df) == pytest.approx(expected, abs=2e-3)


def test_interval_by_hand_one_image_three_seeds():
    """One image per seed: no image variance; the interval is the t-interval of the seeds."""
    a = np.array([[0.9], [0.8], [1.0]])
    b = np.ones((3, 1))
    ci = paired_interval(a, b)
    per_seed = np.array([-0.1, -0.2, 0.0])
    assert ci["effect"] == pytest.approx(-0.1)
    assert ci["var_images"] == 0.0 and ci["var_seed"] == pytest.approx(per_seed.var(ddof=1))
    half = 2.9200 * math.sqrt(per_seed.var(ddof=1) / 3)
    assert ci["lo"] == pytest.approx(-0.1 - half, abs=1e-3)
    assert ci["hi"] == pytest.approx(-0.1 + half, abs=1e-3)
    assert compare(a, b, "x").verdict == "inconclusive"  # half-width 0.29 > |effect| 0.1


def test_scalars_reduce_to_the_comparison_of_the_numbers():
    assert compare(1.0, 2.0, "x").verdict == "held"
    assert compare(2.0, 1.0, "x").verdict == "not held"
    assert compare(1.0, 1.0, "x").verdict == "not held"  # equal is not lower
    assert compare(1.1, 1.0, "x", kind="par", tolerance=0.15).verdict == "held"
    assert compare(1.2, 1.0, "x", kind="par", tolerance=0.15).verdict == "not held"
    assert compare(None, 1.0, "x").verdict == "missing"


def test_nan_images_are_left_out_like_the_aggregate():
    a = np.array([[1.0, np.nan, 3.0]])
    b = np.array([[2.0, 5.0, 4.0]])
    ci = paired_interval(a, b)
    assert ci["mean_a"] == pytest.approx(2.0) and ci["mean_b"] == pytest.approx(11 / 3)


def _simulate(rng, effect: float, n_seeds=3, n_images=40):
    """Per-seed, per-image metrics like SEE3: image difficulty shared by both rows (paired),
    a seed effect per run (the run-to-run spread the cpu profile shows, ~5 %) and noise."""
    image = rng.lognormal(0.0, 0.4, size=n_images)
    seed_a = rng.normal(0.0, 0.05, size=(n_seeds, 1))
    seed_b = rng.normal(0.0, 0.05, size=(n_seeds, 1))
    noise = 0.05
    b = image * (1 + seed_b) * (1 + rng.normal(0, noise, size=(n_seeds, n_images)))
    a = image * (1 + effect) * (1 + seed_a) * (1 + rng.normal(0, noise, size=(n_seeds, n_images)))
    return a, b


def test_calibration_same_distribution_rarely_gives_a_verdict():
    """A and B from the same distribution: held or not held in at most ~10 % of replicates."""
    rng = np.random.default_rng(12345)
    verdict = [compare(*_simulate(rng, 0.0), "null").verdict for _ in range(400)]
    false_rate = np.mean([v in ("held", "not held") for v in verdict])
    assert false_rate <= 0.12, false_rate
    assert np.mean([v == "held" for v in verdict]) <= 0.07  # each side about half of it


def test_a_clear_effect_is_held_nearly_always():
    rng = np.random.default_rng(54321)
    verdict = [compare(*_simulate(rng, -0.3), "clear").verdict for _ in range(200)]
    assert np.mean([v == "held" for v in verdict]) >= 0.95
    assert "not held" not in verdict


def test_power_estimate_shrinks_the_interval_enough():
    n = seeds_needed(-0.05, var_seed=0.01, var_images=0.0)
    assert n is not None and n > 3
    assert t_quantile(0.95, n - 1) * math.sqrt(0.01 / n) < 0.05
    assert t_quantile(0.95, n - 2) * math.sqrt(0.01 / (n - 1)) >= 0.05  # the smallest such n
    assert seeds_needed(0.0, var_seed=0.01, var_images=0.0) is None  # no effect: never
    assert seeds_needed(-0.05, var_seed=0.0, var_images=0.01) is None  # images dominate


def test_combine():
    held, nope = compare(1.0, 2.0, "a"), compare(2.0, 1.0, "b")
    unsure = compare(np.array([[0.9], [1.1], [1.0]]), np.ones((3, 1)), "c")
    assert verdicts.combine([held, held]) == "held"
    assert verdicts.combine([held, unsure]) == "inconclusive"
    assert verdicts.combine([held, unsure, nope]) == "not held"
    assert verdicts.combine([held, compare(None, None, "m")]) == "missing"


# --- every claim function says "not held" when the numbers contradict it -------------------


def _set(df: pd.DataFrame, value: float, **where) -> pd.DataFrame:
    df = df.copy()
    mask = pd.Series(True, index=df.index)
    for k, v in where.items():
        mask &= df[k] == v
    assert mask.any(), where
    df.loc[mask, "value"] = value
    return df


def test_table1_contradicted():
    df = reported.paper_rows("table1")
    # the L1 head now has the lowest SEE3 everywhere and the bimodal EPE doubles
    df = _set(df, 0.01, variant=table_claims.L1, metric="SEE3_avg")
    df.loc[(df.variant == table_claims.BIMODAL) & (df.metric == "EPE_avg"), "value"] *= 2
    see, _, par = table_claims.claims_table1(df)
    assert see.verdict == "not held" and par.verdict == "not held"


def test_table3_contradicted():
    df = reported.paper_rows("table3")
    low = [v for v in df.variant.unique() if "960x540" in v.split(" / ")[1]]
    for v in low:
        df = _set(df, 0.01, variant=v)  # low-resolution GT now wins everything
    (claim,) = table_claims.claims_table3(df)
    assert claim.verdict == "not held"


def test_table4_contradicted():
    df = reported.paper_rows("table4")
    df = _set(df, 0.01, variant="original", metric="SEE3_avg")
    ours, post_see, post_epe = table_claims.claims_table4(df)
    assert ours.verdict == "not held" and post_see.verdict == "not held"
    df2 = _set(reported.paper_rows("table4"), 99.0, variant="original", metric="EPE_avg")
    assert table_claims.claims_table4(df2)[2].verdict == "not held"


@pytest.mark.parametrize("table", ["table5", "table7"])
def test_real_tables_contradicted(table):
    df = _set(reported.paper_rows(table), 99.0, variant="+Ours", metric="SEE3_avg")
    (claim,) = table_claims.claims_real(df, table)
    assert claim.verdict == "not held"


def test_reproduced_samples_drive_the_interval():
    """With per-seed, per-image samples the claim uses them (an interval, 3 seeds)."""
    df = reported.paper_rows("table2").copy()
    df["samples"] = None
    rng = np.random.default_rng(0)
    for i in df.index:
        df.at[i, "samples"] = df.at[i, "value"] * (1 + rng.normal(0, 0.3, size=(3, 20)))
    dda = table_claims.claims_table2(df)[0]
    (check,) = dda.checks
    assert check.n_seeds == 3 and check.n_images == 20 and check.lo < check.effect < check.hi


def test_figure_claims_held_and_contradicted():
    """Figs. 1-3: the same functions the status page uses, on hand-made samples."""
    from smdnets.paper.figures import claims as fc

    rng = np.random.default_rng(1)
    low = 1.0 + 0.01 * rng.standard_normal((3, 8))
    high = 2.0 + 0.01 * rng.standard_normal((3, 8))
    stats = {"entropy [nats]": (high, low), "|mu1 - mu2| [px]": (high, low)}  # (band, elsewhere)
    assert fc.fig3_claim(stats).verdict == "held"
    swapped = {k: (e, b) for k, (b, e) in stats.items()}
    assert fc.fig3_claim(swapped).verdict == "not held"
    assert fc.fig1_claim({"binocular": (low, high), "active": (low, high)}).verdict == "held"
    assert fc.fig1_claim({"binocular": (high, low), "active": (low, high)}).verdict == "not held"
    cell = 0.01
    fine = {"bimodal": np.full((3, 1), cell), "l1": np.full((3, 1), 8 * cell), "cell": cell}
    assert fc.fig2_claim(fine).verdict == "held"
    wide = {**fine, "bimodal": np.full((3, 1), 3 * cell)}  # beats L1, but jumps over 3 cells
    claim = fc.fig2_claim(wide)
    assert [c.verdict for c in claim.checks] == ["held", "not held"] and claim.verdict == "not held"
