"""Fig. 2 toy: bleeding widths on hand-made curves, the L1-vs-mixture claim, determinism."""

import numpy as np
import pytest
import torch

from smdnets.engine.config import resolve_profile
from smdnets.paper.figures.fig2_toy import (
    TOY_PROFILES,
    bleeding_table,
    bleeding_width,
    fit_toy,
)
from smdnets.paper.figures.fig2_toy_data import ToyStep, fourier_features, make_step
from smdnets.paper.figures.fig2_toy_plot import plot_toy

# A fast setting (a few seconds per fit on 2 cores) at which the claim holds for seeds 0..7.
FAST = {"steps": 1200, "n": 512, "hidden": (64, 32), "num_eval": 512, "lr": 3e-3}
TINY = {"steps": 20, "n": 64, "hidden": (8,), "num_eval": 64}


def test_bleeding_width_hand_made():
    x = (np.arange(10) + 0.5) / 10  # 10 cells of width 0.1
    surfaces = np.stack([np.full(10, 10.0), np.full(10, 30.0)])
    est = np.array([10, 10.5, 10, 15, 20, 25, 30, 29.2, 30, 30], dtype=float)
    # 15, 20, 25 are > 1 px from both surfaces; 10.5 and 29.2 are within tol.
    assert bleeding_width(x, est, surfaces, tol=1.0) == pytest.approx(0.3)
    assert bleeding_width(x, est, surfaces, tol=5.0) == pytest.approx(0.1)  # only 20
    assert bleeding_width(x, est, surfaces, tol=10.0) == 0.0
    # Against one GT curve (the step at cell 5) a wrong-side value counts too.
    gt = np.where(x < 0.5, 10.0, 30.0)
    wrong = np.where(x < 0.7, 10.0, 30.0)  # jump two cells late
    assert bleeding_width(x, wrong, surfaces, tol=1.0) == 0.0
    assert bleeding_width(x, wrong, gt, tol=1.0) == pytest.approx(0.2)
    # Non-uniform grid: cells end at the midpoints, end cells mirrored.
    xn = np.array([0.0, 1.0, 3.0])  # cells [-0.5, 0.5], [0.5, 2], [2, 4]
    assert bleeding_width(xn, np.array([0.0, 5.0, 0.0]), np.zeros(3)) == pytest.approx(1.5)
    assert bleeding_width(xn, np.array([0.0, 0.0, 5.0]), np.zeros(3)) == pytest.approx(2.0)
    assert bleeding_width(xn, np.array([np.nan, 0.0, 0.0]), np.zeros(3)) == pytest.approx(1.0)


def test_bleeding_width_errors():
    x = np.linspace(0, 1, 5)
    with pytest.raises(ValueError, match="gt must be"):
        bleeding_width(x, x, np.zeros((2, 4)))
    with pytest.raises(ValueError, match="increasing"):
        bleeding_width(x[::-1], x, x)
    with pytest.raises(ValueError, match="tol"):
        bleeding_width(x, x, x, tol=0)


def test_make_step_and_surfaces():
    x, d, step = make_step(1000, x0=0.25, d_left=5, d_right=20, slope_right=4.0, seed=3)
    assert x.shape == d.shape == (1000,) and x.dtype == d.dtype == torch.float32
    assert 0 <= x.min() and x.max() < 1
    left = x < 0.25
    torch.testing.assert_close(d[left], torch.full_like(d[left], 5.0))
    torch.testing.assert_close(d[~left], 20 + 4 * (x[~left] - 0.25))
    s = ToyStep(x0=0.5, d_left=1.0, d_right=2.0, slope_left=2.0).surfaces(np.array([0.0, 1.0]))
    np.testing.assert_allclose(s, [[1.0, 3.0], [2.0, 2.0]])
    _, dn, _ = make_step(4000, noise=0.5, seed=0)
    _, d0, _ = make_step(4000, seed=0)
    assert (dn - d0).std().item() == pytest.approx(0.5, rel=0.05)
    with pytest.raises(ValueError, match="x0"):
        make_step(10, x0=1.0)


def test_fourier_features_not_periodic():
    f = fourier_features(torch.tensor([0.0, 1.0]), bands=3)
    assert f.shape == (2, 7)
    assert not torch.allclose(f[0], f[1])  # the row's two ends get different features
    assert f.abs().max() <= 1


def test_resolve_profile(monkeypatch):
    monkeypatch.delenv("SMDNETS_PROFILE", raising=False)
    assert resolve_profile(None) == "cpu"
    monkeypatch.setenv("SMDNETS_PROFILE", "tiny")
    assert resolve_profile(None) == "tiny"
    assert resolve_profile("paper") == "paper"
    assert set(TOY_PROFILES) == {"tiny", "cpu", "paper"}
    with pytest.raises(ValueError, match="unknown profile"):
        resolve_profile("huge")


def test_fit_toy_deterministic_and_shapes():
    rng_state = torch.get_rng_state()
    a = fit_toy("bimodal", seed=5, **TINY)
    b = fit_toy("bimodal", seed=5, **TINY)
    c = fit_toy("bimodal", seed=6, **TINY)
    assert torch.equal(rng_state, torch.get_rng_state())  # global RNG untouched
    for name in ("estimate", "mu1", "mu2", "b1", "b2", "pi", "loss", "train_x"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.estimate, c.estimate)
    assert a.x.shape == a.estimate.shape == a.pi.shape == (64,)
    assert a.loss.shape == (20,) and np.isfinite(a.loss).all()
    assert ((a.b1 >= 0.05 - 1e-9) & (a.pi > 0) & (a.pi < 1)).all()
    # The estimate is one of the two means everywhere (Eq. 6).
    assert ((a.estimate == a.mu1) | (a.estimate == a.mu2)).all()
    r = fit_toy("l1", seed=5, **TINY)
    assert r.mu2 is None and r.pi is None and np.array_equal(r.estimate, r.mu1)
    with pytest.raises(ValueError, match="kind"):
        fit_toy("unimodal")
    with pytest.raises(ValueError, match="max_disp"):
        fit_toy("l1", d_right=50.0, **TINY)


@pytest.mark.slow
def test_mixture_jumps_regression_bleeds():
    """Fig. 2's claim: the L1 fit bleeds over >= 3x the width the mixture's mode does."""
    l1 = fit_toy("l1", seed=0, **FAST)
    bi = fit_toy("bimodal", seed=0, **FAST)
    h = bi.grid_step
    w_l1, w_bi = l1.bleeding_width(1.0), bi.bleeding_width(1.0)
    # The mode stays on one of the surfaces except within ~2 grid cells of the step ...
    assert w_bi <= 2 * h + 1e-12
    # ... and on the GT itself except close to the step (a slightly misplaced jump).
    off = np.abs(bi.estimate - bi.gt) > 1.0
    assert np.all(np.abs(bi.x[off] - bi.step.x0) <= 8 * h)
    # The regressed curve passes through the in-between disparities over a clearly wider span.
    assert w_l1 >= 3 * max(w_bi, 2 * h), (w_l1, w_bi)
    assert w_l1 >= 6 * h
    # Away from the step both fits are accurate: the difference is at the discontinuity only.
    far = np.abs(l1.x - l1.step.x0) > 0.1
    assert np.abs(l1.estimate - l1.gt)[far].max() < 1.0
    assert np.abs(bi.estimate - bi.gt)[far].max() < 1.0
    table = bleeding_table([l1, bi])
    assert list(table["fit"]) == ["l1", "bimodal"]
    assert table["bleeding width"].tolist() == pytest.approx([w_l1, w_bi])


def test_plot_toy():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    l1 = fit_toy("l1", seed=0, **TINY)
    bi = fit_toy("bimodal", seed=0, **TINY)
    fig = plot_toy(l1, bi)
    assert len(fig.axes) >= 4
    d = bi.density(np.linspace(0, 40, 50))
    assert d.shape == (50, 64) and np.isfinite(d).all() and (d >= 0).all()
    plt.close(fig)
    with pytest.raises(ValueError, match="expects"):
        plot_toy(bi, l1)


def test_make_step_is_a_noise_free_step_by_default():
    x, d, step = make_step(8, seed=1)
    assert x.shape == (8,) and step.x0 == 0.53
    assert torch.equal(d, torch.where(x < 0.53, 10.0, 30.0))  # noise-free step: 10 px | 30 px
