"""Sparsification and AUSE on hand-made rankings."""

import numpy as np
import pytest

from smdnets.uncertainty import ause, sparsification_curve


def test_curve_hand_computed():
    err = np.array([4.0, 3.0, 2.0, 1.0])
    frac, curve = sparsification_curve(err, err, steps=4)
    np.testing.assert_allclose(frac, [0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(curve, [2.5, 2.0, 1.5, 1.0])


def test_perfect_ranking_has_zero_ause_and_reversed_is_positive():
    err = np.random.default_rng(0).exponential(size=1000)
    assert ause(err, err)["ause"] == pytest.approx(0.0)
    worst = ause(err, -err)
    assert worst["ause"] > 0.5
    np.testing.assert_allclose(worst["random"], err.mean())


def test_mask_and_errors():
    err = np.array([1.0, 100.0, 2.0])
    _, curve = sparsification_curve(err, err, steps=1, valid=np.array([True, False, True]))
    assert curve[0] == pytest.approx(1.5)
    with pytest.raises(ValueError, match="no valid pixels"):
        sparsification_curve(err, err, valid=np.zeros(3, bool))
