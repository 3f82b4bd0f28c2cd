"""Tests for smdnets.losses: hand values, float64 direct formulas, gradcheck, masking rules."""

import math

import numpy as np
import pytest
import torch

from smdnets.losses import (
    bimodal_nll,
    cost_volume_ce,
    cost_volume_target,
    l1,
    nll,
    psm_multi_loss,
    smooth_l1,
    unimodal_nll,
)
from smdnets.mixture import MixtureParams

DTYPES = (torch.float32, torch.float64)


def test_l1_hand_values_and_mask():
    pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    gt = torch.tensor([[1.5, 0.0], [3.0, 7.0]])
    assert l1(pred, gt).item() == pytest.approx((0.5 + 2 + 0 + 3) / 4)
    valid = torch.tensor([[True, False], [True, True]])
    assert l1(pred, gt, valid).item() == pytest.approx((0.5 + 0 + 3) / 3)


def test_nonfinite_targets_are_invalid_and_do_not_poison_gradients():
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0], requires_grad=True)
    gt = torch.tensor([2.0, float("nan"), float("inf"), 4.5])
    loss = l1(pred, gt)
    assert loss.item() == pytest.approx((1.0 + 0.5) / 2)
    loss.backward()
    assert pred.grad.tolist() == [-0.5, 0.0, 0.0, -0.5]
    mu = torch.tensor([1.0, 2.0], requires_grad=True)
    b = torch.tensor([1.0, 1.0], requires_grad=True)
    unimodal_nll(mu, b, torch.tensor([1.0, float("nan")])).backward()
    assert torch.isfinite(mu.grad).all() and torch.isfinite(b.grad).all()


def test_empty_and_bad_masks():
    x = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="no valid target points"):
        l1(x, x, torch.zeros(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="no valid target points"):
        smooth_l1(x, torch.full((2, 3), float("nan")))
    with pytest.raises(TypeError, match="bool tensor"):
        l1(x, x, torch.ones(2, 3))
    with pytest.raises(ValueError, match=r"valid mask shape \(3, 2\)"):
        l1(x, x, torch.ones(3, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"pred shape \(3,\)"):
        l1(torch.zeros(3), x)


def test_smooth_l1_hand_values():
    pred = torch.tensor([0.0, 0.0, 0.0, 0.0])
    gt = torch.tensor([0.5, -2.0, 1.0, 10.0])
    # 0.5 * 0.5^2 = 0.125; |2| - 0.5 = 1.5; 0.5 * 1 = 0.5; 9.5
    assert smooth_l1(pred, gt).item() == pytest.approx((0.125 + 1.5 + 0.5 + 9.5) / 4)
    valid = torch.tensor([True, True, False, False])
    assert smooth_l1(pred, gt, valid).item() == pytest.approx((0.125 + 1.5) / 2)


def test_psm_multi_loss_weights():
    gt = torch.zeros(1, 1, 2)
    preds = [
        torch.tensor([[[0.5, 0.5]]]),
        torch.tensor([[[2.0, 2.0]]]),
        torch.tensor([[[1.0, 1.0]]]),
    ]
    # smooth_l1 per output: 0.125, 1.5, 0.5
    want = 0.5 * 0.125 + 0.7 * 1.5 + 1.0 * 0.5
    assert psm_multi_loss(preds, gt, None).item() == pytest.approx(want)
    assert psm_multi_loss(preds[:1], gt, None, weights=(2.0,)).item() == pytest.approx(0.25)
    with pytest.raises(ValueError, match="3 predictions but 2 weights"):
        psm_multi_loss(preds, gt, None, weights=(0.5, 1.0))


def _random_bimodal(n, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    mu1, mu2 = torch.rand(n, generator=g) * 50, torch.rand(n, generator=g) * 50
    b1, b2 = torch.rand(n, generator=g) * 3 + 0.3, torch.rand(n, generator=g) * 3 + 0.3
    pi = torch.rand(n, generator=g) * 0.9 + 0.05
    d = mu1 + torch.randn(n, generator=g) * 3
    return [t.to(dtype) for t in (mu1, b1, mu2, b2, pi, d)]


@pytest.mark.parametrize("dtype", DTYPES)
def test_bimodal_nll_vs_float64_direct_formula(dtype):
    mu1, b1, mu2, b2, pi, d = _random_bimodal(400, dtype)
    a = [t.double().numpy() for t in (mu1, b1, mu2, b2, pi, d)]
    dens = a[4] / (2 * a[1]) * np.exp(-np.abs(a[5] - a[0]) / a[1]) + (1 - a[4]) / (
        2 * a[3]
    ) * np.exp(-np.abs(a[5] - a[2]) / a[3])  # log of the SUM: safe at these residuals
    valid = torch.arange(400) % 3 != 0
    want = -np.log(dens)[valid.numpy()].mean()
    got = bimodal_nll(MixtureParams(mu1, b1, mu2, b2, pi), d, valid)
    assert got.dtype == dtype
    assert got.item() == pytest.approx(want, rel=1e-12 if dtype == torch.float64 else 1e-5)
    assert nll(MixtureParams(mu1, b1, mu2, b2, pi), d, valid).item() == got.item()


@pytest.mark.parametrize("dtype", DTYPES)
def test_unimodal_nll_formula_and_dispatch(dtype):
    mu = torch.tensor([1.0, 2.0, 3.0], dtype=dtype)
    b = torch.tensor([0.5, 1.0, 2.0], dtype=dtype)
    d = torch.tensor([1.5, 0.0, 3.0], dtype=dtype)
    want = np.mean([math.log(1.0) + 1.0, math.log(2.0) + 2.0, math.log(4.0)])
    assert unimodal_nll(mu, b, d).item() == pytest.approx(want, rel=1e-6)
    assert nll(MixtureParams(mu, b), d).item() == pytest.approx(want, rel=1e-6)
    assert nll(MixtureParams(mu), d).item() == pytest.approx(l1(mu, d).item())
    with pytest.raises(ValueError, match="bimodal MixtureParams"):
        bimodal_nll(MixtureParams(mu, b), d)


@pytest.mark.parametrize("dtype", DTYPES)
def test_nll_finite_at_extreme_scales_with_gradients(dtype):
    # b = 1e-6 with |d - mu| = 1e3, and the opposite extreme: a 1e-6 scale right on target.
    d = torch.tensor([0.0, 1e3, 5.0], dtype=dtype)
    leaves = [
        torch.tensor(v, dtype=dtype, requires_grad=True)
        for v in (
            [1e3, 0.0, 5.0],
            [1e-6, 1e-6, 1e-6],
            [-1e3, 1e3 - 1e3, 5.0 + 1e3],
            [1e-6, 1e-6, 1e-6],
            [0.5, 0.999, 1e-7],
        )
    ]
    for loss in (bimodal_nll(MixtureParams(*leaves), d), unimodal_nll(leaves[0], leaves[1], d)):
        assert torch.isfinite(loss)
        loss.backward()
        for t in leaves[:2]:
            assert torch.isfinite(t.grad).all()
    assert all(torch.isfinite(t.grad).all() for t in leaves)


def test_gradcheck_float64():
    mu1, b1, mu2, b2, pi, d = _random_bimodal(12, torch.float64, seed=3)
    valid = torch.ones(12, dtype=torch.bool)
    valid[4] = False
    inputs = [t.clone().requires_grad_() for t in (mu1, b1, mu2, b2, pi)]
    assert torch.autograd.gradcheck(
        lambda *p: bimodal_nll(MixtureParams(*p), d, valid), inputs, eps=1e-6, atol=1e-7
    )
    assert torch.autograd.gradcheck(
        lambda m, s: unimodal_nll(m, s, d, valid), inputs[:2], eps=1e-6, atol=1e-7
    )


@pytest.mark.parametrize("kind", ["laplacian", "gaussian"])
def test_cost_volume_ce_equals_target_entropy_for_matching_logits(kind):
    d, sigma = 5, 1.0
    target = torch.tensor([[[2.0, 0.5]]], dtype=torch.float64)  # (B=1, H=1, W=2)
    q = cost_volume_target(target, d, sigma=sigma, kind=kind)  # (1, 5, 1, 2)
    assert torch.allclose(q.sum(1), torch.ones(1, 1, 2, dtype=torch.float64))
    # Hand check of the Laplacian target at d = 2: q_k ∝ e^{-|k-2|}.
    w = (
        np.exp(-np.abs(np.arange(5) - 2.0))
        if kind == "laplacian"
        else np.exp(-0.5 * (np.arange(5) - 2.0) ** 2)
    )
    np.testing.assert_allclose(q[0, :, 0, 0].numpy(), w / w.sum(), rtol=1e-12)
    ent = -(q * q.log()).sum(1).mean()
    loss = cost_volume_ce(q.log(), target, sigma=sigma, kind=kind)
    assert loss.item() == pytest.approx(ent.item(), rel=1e-12)
    h2 = -(w / w.sum() * np.log(w / w.sum())).sum()  # entropy of pixel 0 by hand
    assert -(q[0, :, 0, 0] * q[0, :, 0, 0].log()).sum().item() == pytest.approx(h2)
    # Gibbs: any other logits give a larger cross-entropy.
    assert cost_volume_ce(torch.zeros(1, d, 1, 2, dtype=torch.float64), target, kind=kind) > loss


def test_cost_volume_ce_masks_and_errors():
    logits = torch.randn(2, 8, 3, 4, requires_grad=True)
    target = torch.rand(2, 3, 4) * 7
    target[0, 0, 0] = 9.0  # outside bins 0..7: invalid
    target[1, 2, 3] = float("nan")
    valid = torch.ones(2, 3, 4, dtype=torch.bool)
    valid[0, 1, :] = False
    loss = cost_volume_ce(logits, target, valid, sigma=2.0)
    keep = valid & (target <= 7) & torch.isfinite(target)
    per = -(
        cost_volume_target(target.nan_to_num(0.0), 8, sigma=2.0) * torch.log_softmax(logits, 1)
    ).sum(1)
    assert loss.item() == pytest.approx(per[keep].mean().item(), rel=1e-5)
    loss.backward()
    assert torch.isfinite(logits.grad).all()
    with pytest.raises(ValueError, match="share B, H, W"):
        cost_volume_ce(logits, target[:, :2])
    with pytest.raises(ValueError, match="valid kinds"):
        cost_volume_ce(logits, target, kind="uniform")
    with pytest.raises(ValueError, match="no valid target points"):
        cost_volume_ce(logits, torch.full((2, 3, 4), 50.0))
