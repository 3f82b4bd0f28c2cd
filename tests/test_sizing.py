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
