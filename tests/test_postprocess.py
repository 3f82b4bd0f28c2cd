"""Tests for smdnets.postprocess: soft-argmin, SM (Chen et al. 2019), BF weighted median."""

import math

import numpy as np
import pytest
import torch

from smdnets.postprocess import single_modal, soft_argmin, weighted_median


def test_soft_argmin_closed_form():
    logits = torch.log(torch.tensor([0.0, 0.25, 0.5, 0.25, 0.0]) + 1e-30)
    assert soft_argmin(logits, dim=0).item() == pytest.approx(2.0)
    # (B, D, H, W) along dim 1
    lg = torch.log(torch.tensor([0.1, 0.2, 0.7])).reshape(1, 3, 1, 1).repeat(2, 1, 4, 5)
    out = soft_argmin(lg)
    assert out.shape == (2, 4, 5)
    assert torch.allclose(out, torch.full((2, 4, 5), 0.2 + 1.4))


def _bimodal_logits(d=64, m1=10.0, m2=50.0, w1=0.7, s=2.0):
    x = torch.arange(d, dtype=torch.float64)
    p = w1 * torch.exp(-((x - m1) ** 2) / (2 * s**2)) + (1 - w1) * torch.exp(
        -((x - m2) ** 2) / (2 * s**2)
    )
    return torch.log(p + 1e-300)


def test_sm_picks_dominant_mode_where_soft_argmin_averages():
    logits = _bimodal_logits()
    sa = soft_argmin(logits, dim=0).item()
    sm = single_modal(logits, dim=0).item()
    assert sa == pytest.approx(0.7 * 10 + 0.3 * 50, abs=1e-3)  # 22: between the modes
    assert sm == pytest.approx(10.0, abs=1e-3)  # the dominant mode
    # the other mode dominates -> SM follows it
    assert single_modal(_bimodal_logits(w1=0.3), dim=0).item() == pytest.approx(50.0, abs=1e-3)


def test_sm_equals_soft_argmin_on_unimodal():
    x = torch.arange(48, dtype=torch.float64)
    logits = torch.stack([-((x - c) ** 2) / 8.0 for c in (20.0, 23.5, 30.0)], dim=1)  # (D, 3)
    assert torch.allclose(single_modal(logits, dim=0), soft_argmin(logits, dim=0), atol=1e-12)
    sym = -(x - 23.5).abs() / 3.0  # symmetric Laplacian-like, centre between bins
    assert single_modal(sym, dim=0).item() == pytest.approx(23.5, abs=1e-9)


def test_sm_window_hand_computed():
    # p ~ [1, 4, 2, 1, 3, 1]: argmax 1, walk right stops at bin 3 (p[4] > p[3]), left at 0
    p = torch.tensor([1.0, 4, 2, 1, 3, 1]).reshape(1, 6, 1, 1)
    out = single_modal(torch.log(p))
    assert out.shape == (1, 1, 1)
    assert out.item() == pytest.approx((0 * 1 + 1 * 4 + 2 * 2 + 3 * 1) / 8)
    # flat top [4, 4] and a flat valley [1, 1] are walked through; the rise to 3 stops it
    p = torch.tensor([0.5, 4, 4, 1, 1, 3, 1])
    out = single_modal(torch.log(p), dim=0)
    assert out.item() == pytest.approx((0 * 0.5 + 1 * 4 + 2 * 4 + 3 + 4) / 10.5)


def _window_median(d, r):
    h, w = d.shape
    out = np.full((h, w), np.nan)
    for i in range(r, h - r):
        for j in range(r, w - r):
            out[i, j] = np.median(d[i - r : i + r + 1, j - r : j + r + 1])
    return out


@pytest.mark.parametrize("r", [1, 2])
def test_weighted_median_uniform_equals_numpy_median(r):
    rng = np.random.default_rng(r)
    d = rng.integers(0, 12, (17, 23)).astype(np.float32)
    guide = torch.from_numpy(rng.random((3, 17, 23)).astype(np.float32))
    out = weighted_median(
        torch.from_numpy(d), guide, radius=r, sigma_space=math.inf, sigma_color=math.inf
    )
    ref = _window_median(d, r)
    inner = (slice(r, -r), slice(r, -r))
    np.testing.assert_array_equal(out.numpy()[inner], ref[inner])
    # float (non-integer) values, exact labels = distinct values, small chunks
    df = rng.normal(size=(17, 23)).astype(np.float32)
    outf = weighted_median(
        torch.from_numpy(df),
        guide,
        radius=r,
        sigma_space=math.inf,
        sigma_color=math.inf,
        chunk_elements=5000,
    )
    np.testing.assert_array_equal(outf.numpy()[inner], _window_median(df, r)[inner])


def test_weighted_median_tie_rule_lower_median_at_border():
    d = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    out = weighted_median(
        d, torch.zeros(2, 2), radius=1, sigma_space=math.inf, sigma_color=math.inf
    )
    assert torch.equal(out, torch.full((2, 2), 2.0))  # even count 4: lower median


def test_weighted_median_guide_preserves_edge_and_removes_outlier():
    h, w = 12, 16
    guide = torch.zeros(h, w)
    guide[:, 8:] = 1.0  # colour edge aligned with the disparity edge
    d = torch.full((h, w), 10.0)
    d[:, 8:] = 30.0
    blurred = d.clone()
    blurred[:, 7] = 20.0  # bleeding column on the left side of the edge
    blurred[5, 3] = 90.0  # outlier
    out = weighted_median(blurred, guide, radius=3, sigma_space=3.0, sigma_color=0.1)
    assert torch.equal(out, d)
    # without the guide (uniform colour weights) the median still removes the outlier
    plain = weighted_median(blurred, torch.zeros(h, w), radius=3, sigma_color=math.inf)
    assert plain[5, 3] == 10.0


def test_weighted_median_quantised_labels_and_invalid():
    d = torch.linspace(0, 10, 7 * 9).reshape(7, 9)
    valid = torch.ones(7, 9, dtype=torch.bool)
    valid[3, 4] = False
    out = weighted_median(d, torch.zeros(7, 9), radius=0, num_labels=11, valid=valid)
    assert torch.allclose(out[valid], d[valid].round())  # labels 0, 1, ..., 10 (nearest)
    assert math.isnan(out[3, 4].item())  # r = 0 and invalid: nothing to take the median of
    with pytest.raises(ValueError, match="num_labels"):
        weighted_median(torch.randn(80, 80), torch.zeros(80, 80), radius=1, max_labels=100)
    with pytest.raises(ValueError, match="guide"):
        weighted_median(d, torch.zeros(3, 5, 5), radius=1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    logits = _bimodal_logits().float()
    assert single_modal(logits.cuda(), dim=0).cpu() == pytest.approx(
        single_modal(logits, dim=0).item(), abs=1e-4
    )
    d = torch.randint(0, 9, (20, 24)).float()
    guide = torch.rand(3, 20, 24)
    out = weighted_median(d.cuda(), guide.cuda(), radius=2, sigma_space=2.0, sigma_color=0.2)
    ref = weighted_median(d, guide, radius=2, sigma_space=2.0, sigma_color=0.2)
    # CUDA index_add_ sums in another order: a near-tie may flip to the neighbouring label
    assert (out.cpu() == ref).float().mean() > 0.98
