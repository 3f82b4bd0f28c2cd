"""The convergence criterion (smdnets.paper.stats.convergence): closed forms on hand-made logs."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from smdnets.paper.stats import convergence
from smdnets.paper.stats.convergence import (
    EPE_CV_TOL,
    LOSS_TOL,
    epe_cv,
    row_convergence,
    tail_change,
)


def test_tail_change_of_a_line_is_its_relative_fall_over_the_window():
    steps = np.arange(10, 1001, 10)
    # loss = 5 - step / 1000: over the last 200 steps the line falls by 0.2, mean 4.1 there
    losses = 5 - steps / 1000
    window_mean = (5 - steps[steps > 800] / 1000).mean()
    assert tail_change(steps, losses) == pytest.approx(-0.2 / window_mean, rel=1e-9)
    assert tail_change(steps, np.full(100, 2.0)) == pytest.approx(0.0, abs=1e-12)


def test_tail_change_ignores_what_happens_before_the_window():
    steps = np.arange(10, 1001, 10)
    losses = np.where(steps <= 800, 100.0 - steps / 10, 2.0)  # falls, then flat in the tail
    assert tail_change(steps, losses) == pytest.approx(0.0, abs=1e-12)
    # the window follows total_steps, not the last logged step
    assert math.isnan(tail_change(steps[:10], losses[:10], total_steps=1000))


def test_tail_change_rejects_a_diverged_log_and_bad_shapes():
    with pytest.raises(ValueError, match="diverged"):
        tail_change([1, 2, 3], [1.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="one length"):
        tail_change([1, 2, 3], [1.0, 2.0])


def test_epe_cv_is_sample_std_over_mean():
    assert epe_cv([1.8, 2.45, 2.45]) == pytest.approx(np.std([1.8, 2.45, 2.45], ddof=1) / 2.2333,
                                                       rel=1e-4)  # fmt: skip
    assert epe_cv([2.0]) is None and epe_cv([]) is None
    assert epe_cv([2.0, None, float("nan"), 2.0]) == 0.0


def _runs(changes, epes):
    return pd.DataFrame({"seed": range(len(changes)), "tail_change": changes, "EPE": epes})


def test_row_convergence_needs_both_parts():
    ok = row_convergence(_runs([-0.01, 0.0], [1.80, 1.85]))
    assert ok["loss_settled"] and ok["seeds_agree"] and ok["converged"] is True
    # one seed still falling by more than LOSS_TOL: not converged
    falling = row_convergence(_runs([-0.01, -(LOSS_TOL + 0.001)], [1.80, 1.85]))
    assert not falling["loss_settled"] and falling["converged"] is False
    assert falling["tail_change_min"] == pytest.approx(-(LOSS_TOL + 0.001))
    # a plateau seed: flat loss, far EPE (the psm-original: 1.80 vs 2.45)
    coin = row_convergence(_runs([0.0, 0.0], [1.80, 2.45]))
    assert coin["loss_settled"] and coin["epe_cv"] > EPE_CV_TOL and coin["converged"] is False
    # a NaN tail (too few logged losses) does not count as settled
    assert not row_convergence(_runs([float("nan"), 0.0], [1.8, 1.8]))["loss_settled"]
    one = row_convergence(_runs([0.0], [1.8]))
    assert one["seeds_agree"] is None and one["converged"] is None


def test_report_reads_the_rows_own_test_epe_and_summary_names_the_failures():
    steps = np.arange(10, 1001, 10)
    curves = pd.concat(
        [
            pd.DataFrame(
                {"preset": "a", "seed": s, "step": steps, "loss": 1.0, "total_steps": 1000}
            )
            for s in (0, 1)
        ]
        + [
            pd.DataFrame(
                {
                    "preset": "b",
                    "seed": 0,
                    "step": steps,
                    "loss": 10.0 - steps / 200,
                    "total_steps": 1000,
                }
            )
        ]  # fmt: skip
    )
    rows = pd.DataFrame(
        {
            "preset": ["a", "a", "a", "b"],
            "seed": [0, 1, 0, 0],
            "evaluation_key": ["test/none/gt", "test/none/gt", "ood/none/gt", "test/none/gt"],
            "metric": "EPE_avg",
            "value": [1.0, 1.5, 99.0, 2.0],
        }
    )
    per_row, per_seed = convergence.convergence_report(curves, rows)
    assert per_seed.set_index(["preset", "seed"])["EPE"].to_dict() == {
        ("a", 0): 1.0, ("a", 1): 1.5, ("b", 0): 2.0}  # fmt: skip
    a = per_row.set_index("preset").loc["a"]
    assert a["epe_cv"] == pytest.approx(np.std([1.0, 1.5], ddof=1) / 1.25)
    assert bool(a["loss_settled"]) and not bool(a["converged"])
    b = per_row.set_index("preset").loc["b"]
    assert b["tail_change_min"] == pytest.approx(-1.0 / (10 - 900 / 200), rel=0.02)
    text = convergence.summary(per_row)
    assert text.startswith("**0 of 1 rows converged**") and "`a` (EPE CV 28 %)" in text
    assert "1 rows with one seed" in text
    fig = convergence.plot_training_curves(curves, per_row)
    assert len(fig.axes[0].lines) == 2 and len(fig.axes[1].lines) == 1
