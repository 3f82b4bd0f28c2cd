"""Sample sizes from a pilot (smdnets.paper.stats.sizing): the half-width formula by hand, the
search, and the plan's three outcomes."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from smdnets.paper.stats import sizing
from smdnets.paper.stats.verdicts import t_quantile


def test_half_width_by_hand():
    # 3 seeds, pilot 40 pairs evaluated on 80: the image variance halves
    w = sizing.half_width(0.03, 0.002, n_seeds=3, n_images=80, pilot_images=40)
    assert w == pytest.approx(2.9200 * math.sqrt(0.03 / 3 + 0.002 / 2), abs=1e-3)
    with pytest.raises(ValueError, match="sizes must be >= 1"):
        sizing.half_width(0.1, 0.1, n_seeds=0, n_images=40, pilot_images=40)


def test_target_is_a_fraction_of_the_paper_effect_distance_to_the_boundary():
    assert sizing.target_half_width("less", -0.3) == pytest.approx(0.15)
    # on par: the paper's +2 % sits 13 points below the +15 % tolerance
    assert sizing.target_half_width("par", 0.02, 0.15) == pytest.approx(0.065)
    assert math.isnan(sizing.target_half_width("less", float("nan")))


def test_required_sizes_are_the_fewest_seeds_then_pairs():
    # no image variance: seeds alone; the smallest n with t(n-1) * sqrt(v / n) <= target
    v, target = 0.01, 0.08
    n = sizing.required_sizes(v, 0.0, target, pilot_images=40)
    expect = next(k for k in range(2, 9) if t_quantile(0.95, k - 1) * math.sqrt(v / k) <= target)
    assert n == (expect, 40)
    # image variance that only more pairs can shrink: 2 seeds, the fewest pairs
    n_s, n_i = sizing.required_sizes(0.0, 0.01, 0.6, pilot_images=40)
    assert n_s == 2 and n_i > 40
    assert sizing.half_width(0.0, 0.01, n_seeds=2, n_images=n_i, pilot_images=40) <= 0.6
    assert sizing.half_width(0.0, 0.01, n_seeds=2, n_images=n_i - 10, pilot_images=40) > 0.6
    # out of reach within the caps, or no target
    assert sizing.required_sizes(1.0, 1.0, 0.01, pilot_images=40) is None
    assert sizing.required_sizes(0.01, 0.0, float("nan"), pilot_images=40) is None


def test_size_plan_outcomes_and_fixed_real_data_pairs():
    checks = pd.DataFrame(
        [
            # clear: 2 seeds already enough
            dict(check_id="table1.see", label="a", kind="less", tolerance=float("nan"),
                 paper_effect=-0.4, n_seeds=2, n_images=40, var_seed=1e-5, var_images=1e-5),
            # needs pairs, but real data cannot grow them: underpowered
            dict(check_id="table7.see", label="b", kind="less", tolerance=float("nan"),
                 paper_effect=-0.1, n_seeds=2, n_images=8, var_seed=0.0, var_images=0.01),
            # one seed: no spread to plan from
            dict(check_id="table2.dda", label="c", kind="less", tolerance=float("nan"),
                 paper_effect=-0.1, n_seeds=1, n_images=40, var_seed=0.0, var_images=0.0),
        ]
    )  # fmt: skip
    plan = sizing.size_plan(checks).set_index("label")
    assert plan.loc["a", "plan"] == "powered" and (
        plan.loc["a", "seeds"],
        plan.loc["a", "images"],
    ) == (2, 40)
    assert plan.loc["b", "plan"] == "underpowered"
    assert plan.loc["c", "plan"] == "no spread"
    text = sizing.plan_summary(plan.reset_index())
    assert text.startswith("**1 of 3 checks powered**") and "table7.see (1)" in text


def test_plan_outcome_forecasts_at_the_built_sizes_and_counts_decisions():
    plan = pd.DataFrame(
        [
            dict(check_id="t1.see", label="a", plan="powered"),
            dict(check_id="t1.see", label="b", plan="powered"),
            dict(check_id="t7.see", label="c", plan="underpowered"),
            dict(check_id="t2.dda", label="gone", plan="powered"),
        ]
    )
    pilot = pd.DataFrame(
        [
            dict(check_id="t1.see", label="a", var_seed=0.02, var_images=0.004, n_images=40),
            dict(check_id="t1.see", label="b", var_seed=0.01, var_images=0.0, n_images=40),
            dict(check_id="t7.see", label="c", var_seed=0.5, var_images=0.1, n_images=8),
        ]
    )
    checks = pd.DataFrame(
        [
            # 4 seeds on 80 pairs: forecast t(3) * sqrt(0.02 / 4 + 0.004 * 40 / 80)
            dict(check_id="t1.see", label="a", verdict="held", lo=-0.30, hi=-0.10,
                 n_seeds=4, n_images=80),
            dict(check_id="t1.see", label="b", verdict="inconclusive", lo=-0.05, hi=0.03,
                 n_seeds=4, n_images=80),
            dict(check_id="t7.see", label="c", verdict="not held", lo=0.1, hi=0.9,
                 n_seeds=4, n_images=8),
            # added after the pilot: no plan, no forecast
            dict(check_id="fig9.new", label="d", verdict="held", lo=-0.2, hi=-0.1,
                 n_seeds=4, n_images=80),
        ]
    )  # fmt: skip
    out = sizing.plan_outcome(plan, pilot, checks).set_index("label")
    t3 = t_quantile(0.95, 3)
    assert out.loc["a", "forecast"] == pytest.approx(t3 * math.sqrt(0.005 + 0.002))
    assert out.loc["a", "half_width"] == pytest.approx(0.10)
    assert out.loc["a", "ratio"] == pytest.approx(0.10 / (t3 * math.sqrt(0.007)))
    assert out.loc["b", "forecast"] == pytest.approx(t3 * math.sqrt(0.01 / 4))
    assert out.loc["d", "plan"] == "not planned" and math.isnan(out.loc["d", "forecast"])
    assert out.loc["gone", "verdict"] == "missing" and not out.loc["gone", "decided"]
    # the build's order, then the planned check it lacks
    assert list(out.index) == ["a", "b", "c", "d", "gone"]
    assert list(out["decided"]) == [True, False, True, True, False]
    text = sizing.outcome_summary(out.reset_index(), tag="interim (4 of 8 shards)")
    assert text.startswith("**Interim (4 of 8 shards).** Of the 3 checks the plan powered, ")
    assert "1 of 3 decided (1 held, 0 not held), 2 not; " in text
    assert "of the 2 others, 2 of 2 decided (1 held, 1 not held), 0 not." in text
    assert "(10-90 %:" in text and "3 checks)" in text
    assert "Interim" not in sizing.outcome_summary(out.reset_index())
    # a pilot without seed spread powers nothing, and says so
    none = out.reset_index().assign(plan="no spread")
    assert sizing.outcome_summary(none).startswith(
        "The plan powered none of the 5 checks: 3 of 5 decided (2 held, 1 not held), 2 not."
    )
