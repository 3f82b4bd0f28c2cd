"""Tests for smdnets.mixture: params, log-densities (Eq. 4), mode (Eq. 6), entropy (Eq. 7)."""

import math

import numpy as np
import pytest
import torch

from smdnets.mixture import (
    MODE_RULES,
    MixtureParams,
    bimodal_log_prob,
    entropy,
    laplace_log_prob,
    log_prob,
    mode,
)

DTYPES = (torch.float32, torch.float64)


def bimodal(mu1, b1, mu2, b2, pi, dtype=torch.float64):
    return MixtureParams(*(torch.as_tensor(v, dtype=dtype) for v in (mu1, b1, mu2, b2, pi)))


def direct_log_prob64(d, mu1, b1, mu2, b2, pi):
    """log of the SUM (Eq. 4) in float64: safe for moderate residuals only."""
    p = pi / (2 * b1) * np.exp(-np.abs(d - mu1) / b1) + (1 - pi) / (2 * b2) * np.exp(
        -np.abs(d - mu2) / b2
    )
    return np.log(p)


def reference_entropy(mu1, b1, mu2, b2, pi, lo, hi, n=2_000_001):
    """-int p log p by a float64 trapezoid on a uniform grid of n points over [lo, hi]."""
    x = np.linspace(lo, hi, n)
    la1 = np.log(pi) - np.log(2 * b1) - np.abs(x - mu1) / b1
    la2 = np.log1p(-pi) - np.log(2 * b2) - np.abs(x - mu2) / b2
    lp = np.logaddexp(la1, la2)
    return float(np.trapezoid(-np.exp(lp) * lp, x))


# ---------------------------------------------------------------- MixtureParams


def test_kind_and_helpers():
    t = torch.zeros(2, 3)
    assert MixtureParams(t).kind == "disparity"
    assert MixtureParams(t, t + 1).kind == "unimodal"
    p = MixtureParams(t, t + 1, t + 2, t + 3, t + 0.5)
    assert p.kind == "bimodal" and p.shape == (2, 3)
    assert set(p.as_dict()) == {"mu1", "b1", "mu2", "b2", "pi"}
    flat = p.map(lambda v: v.reshape(-1))
    assert flat.shape == (6,) and torch.equal(flat.b2, torch.full((6,), 3.0))
    cat = MixtureParams.cat([p, p], dim=1)
    assert cat.shape == (2, 6) and torch.equal(cat.pi, torch.full((2, 6), 0.5))
    assert p.to(torch.float64).mu1.dtype == torch.float64
    q = MixtureParams(t.clone().requires_grad_(), t + 1)
    assert not q.detach().mu1.requires_grad


def test_params_validation_errors():
    t = torch.zeros(4)
    with pytest.raises(ValueError, match="share one shape"):
        MixtureParams(t, torch.ones(5))
    with pytest.raises(ValueError, match=r"missing \['b2', 'pi'\]"):
        MixtureParams(t, t + 1, mu2=t)
    with pytest.raises(ValueError, match=r"missing \['b1'\]"):
        MixtureParams(t, None, t, t + 1, t + 0.5)
    with pytest.raises(TypeError, match="torch.Tensor"):
        MixtureParams([0.0, 1.0])
    with pytest.raises(ValueError, match="one kind"):
        MixtureParams.cat([MixtureParams(t), MixtureParams(t, t + 1)])


# ---------------------------------------------------------------- log-densities


def test_laplace_log_prob_hand_value():
    v = laplace_log_prob(torch.tensor(3.0), torch.tensor(1.0), torch.tensor(0.5))
    assert v.item() == pytest.approx(-math.log(1.0) - 4.0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_bimodal_log_prob_matches_direct_float64(dtype):
    g = torch.Generator().manual_seed(0)
    n = 500
    mu1, mu2 = torch.rand(n, generator=g) * 100, torch.rand(n, generator=g) * 100
    b1, b2 = torch.rand(n, generator=g) * 5 + 0.2, torch.rand(n, generator=g) * 5 + 0.2
    pi = torch.rand(n, generator=g) * 0.98 + 0.01
    d = mu1 + torch.randn(n, generator=g) * 4
    want = direct_log_prob64(*(t.double().numpy() for t in (d, mu1, b1, mu2, b2, pi)))
    p = MixtureParams(*(t.to(dtype) for t in (mu1, b1, mu2, b2, pi)))
    got = bimodal_log_prob(d.to(dtype), p).double().numpy()
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol)
    assert torch.allclose(log_prob(d.to(dtype), p), bimodal_log_prob(d.to(dtype), p))


@pytest.mark.parametrize("dtype", DTYPES)
def test_bimodal_log_prob_finite_at_extreme_scales(dtype):
    # b = 1e-6 and |d - mu| = 1e3: each mode's log-density is about -1e9.
    d = torch.tensor([0.0, 0.0, 1e3, -1e3], dtype=dtype)
    mu1 = torch.tensor([1e3, 0.0, 0.0, 0.0], dtype=dtype, requires_grad=True)
    b1 = torch.tensor([1e-6, 1e-6, 1e-6, 1.0], dtype=dtype, requires_grad=True)
    mu2 = torch.tensor([-1e3, 1e3, 1e3, 1e3], dtype=dtype, requires_grad=True)
    b2 = torch.tensor([1e-6, 1e-6, 1e-6, 1e-6], dtype=dtype, requires_grad=True)
    pi = torch.tensor([0.5, 1e-9, 1.0 - 1e-9, 0.3], dtype=dtype, requires_grad=True)
    lp = bimodal_log_prob(d, MixtureParams(mu1, b1, mu2, b2, pi))
    assert torch.isfinite(lp).all()
    # Case 0: both modes at 1e9 scale units, equal weights -> log(1/(2e-6)) - 1e9 exactly.
    assert lp[0].item() == pytest.approx(-math.log(2e-6) - 1e9, rel=1e-6)
    lp.sum().backward()
    for t in (mu1, b1, mu2, b2, pi):
        assert torch.isfinite(t.grad).all()


def test_log_prob_dispatch_and_errors():
    t = torch.tensor([1.0])
    assert log_prob(t, MixtureParams(t, t)).item() == pytest.approx(-math.log(2.0))
    with pytest.raises(ValueError, match="no density"):
        log_prob(t, MixtureParams(t))
    with pytest.raises(ValueError, match="bimodal"):
        bimodal_log_prob(t, MixtureParams(t, t))


# ---------------------------------------------------------------- mode (Eq. 6)


def test_mode_hand_cases():
    # Dominant sharp mode 2 vs broad mode 1: both rules pick mu2.
    p = bimodal([10.0, 10.0], [5.0, 1.0], [50.0, 50.0], [1.0, 1.0], [0.5, 0.9])
    # Column 1: pi = 0.9 with equal scales far apart: mu1 wins.
    for rule in MODE_RULES:
        assert mode(p, rule=rule).tolist() == [50.0, 10.0]
    u = MixtureParams(torch.tensor([3.0]), torch.tensor([1.0]))
    assert mode(u).item() == 3.0 and mode(MixtureParams(torch.tensor([4.0]))).item() == 4.0


def test_mode_density_and_peak_disagree():
    # Sharp mode 1 (b1 = 1) with a slightly lower peak than broad mode 2 (b2 = 10), 5 px away:
    # pi/b1 = 0.9 (1-pi)/b2, so "peak" picks mu2, but mode 2's tail lifts p(mu1) above p(mu2).
    pi = 0.09 / 1.09
    p = bimodal(0.0, 1.0, 5.0, 10.0, pi)
    assert pi / 1.0 < (1 - pi) / 10.0
    p_mu1 = pi / 2 + (1 - pi) / 20 * math.exp(-0.5)
    p_mu2 = pi / 2 * math.exp(-5.0) + (1 - pi) / 20
    assert p_mu1 > p_mu2  # 0.0691 > 0.0461 by hand
    assert math.exp(bimodal_log_prob(torch.tensor(0.0, dtype=torch.float64), p)) == (
        pytest.approx(p_mu1)
    )
    assert mode(p).item() == 0.0
    assert mode(p, rule="peak").item() == 5.0


def test_mode_ties_and_unknown_rule():
    p = bimodal(1.0, 1.0, 2.0, 1.0, 0.5)  # symmetric: equal densities, "density" keeps mu1
    assert mode(p).item() == 1.0
    assert mode(p, rule="peak").item() == 2.0  # official code uses a strict ">"
    with pytest.raises(ValueError, match=r"'density', 'peak'"):
        mode(p, rule="max")


# ---------------------------------------------------------------- entropy (Eq. 7)


@pytest.mark.parametrize("dtype", DTYPES)
def test_entropy_unimodal_closed_form_and_quadrature(dtype):
    b = torch.tensor([1e-3, 0.25, 1.0, 37.0], dtype=dtype)
    u = MixtureParams(torch.tensor([0.0, 100.0, 5.0, 3.0], dtype=dtype), b)
    want = 1.0 + torch.log(2.0 * b.double())
    assert torch.allclose(entropy(u).double(), want, atol=1e-6)
    assert torch.allclose(entropy(u, method="direct", num=8).double(), want, atol=1e-5)
    # A bimodal with two identical components is the same Laplacian.
    same = MixtureParams(u.mu1, b, u.mu1.clone(), b.clone(), torch.full_like(b, 0.3))
    assert torch.allclose(entropy(same).double(), want, atol=2e-4)
    assert torch.allclose(entropy(same, num=6).double(), want, atol=1e-5)


CASES = [  # (mu1, b1, mu2, b2, pi, grid lo, grid hi): sharp (b ~ 1e-3 of 256 px) and broad
    (20.0, 0.25, 220.0, 0.25, 0.4, 0.0, 240.0),  # sharp, 200 px apart
    (100.0, 0.25, 101.0, 0.25, 0.5, 90.0, 111.0),  # sharp, overlapping
    (100.0, 0.25, 103.0, 50.0, 0.6, -900.0, 1100.0),  # sharp on top of broad
    (100.0, 30.0, 120.0, 40.0, 0.3, -700.0, 900.0),  # broad, overlapping
    (50.0, 0.25, 50.6, 2.0, 0.8, 10.0, 90.0),  # sharp and medium, close
]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", CASES)
def test_entropy_vs_fine_reference(case, dtype):
    *params, lo, hi = case
    want = reference_entropy(*params, lo, hi)
    got = entropy(bimodal(*params, dtype=dtype)).item()
    assert abs(got - want) < 1e-4  # target 1e-3; measured <= 2.1e-5 (reference: ~1e-6)


def test_entropy_vectorized_random_vs_direct_quadrature():
    g = torch.Generator().manual_seed(1)
    n = 3000
    b1 = torch.exp(torch.empty(n).uniform_(-7, 5, generator=g)).double()
    b2 = torch.exp(torch.empty(n).uniform_(-7, 5, generator=g)).double()
    mu1 = torch.rand(n, generator=g).double() * 200
    mu2 = mu1 + torch.randn(n, generator=g).double() * 4 * torch.maximum(b1, b2)
    pi = torch.rand(n, generator=g).double() * 0.998 + 0.001
    p = MixtureParams(
        mu1.view(30, 100), b1.view(30, 100), mu2.view(30, 100), b2.view(30, 100), pi.view(30, 100)
    )
    h = entropy(p)
    assert h.shape == (30, 100)
    ref = entropy(p, method="direct", num=12)  # independent integrand: -p log p
    assert (h - ref).abs().max().item() < 1e-3
    assert torch.equal(entropy(p, chunk=37), h) or torch.allclose(entropy(p, chunk=37), h)
    h32 = entropy(p.to(torch.float32))
    assert h32.dtype == torch.float32 and (h32.double() - ref).abs().max().item() < 1e-3


def test_entropy_properties():
    # Separated modes: h = H(w) + sum_k w_k (1 + log 2 b_k); the skip threshold is continuous.
    pi, b1, b2 = 0.3, 0.5, 2.0
    hw = -(pi * math.log(pi) + (1 - pi) * math.log(1 - pi))
    sep = hw + pi * (1 + math.log(2 * b1)) + (1 - pi) * (1 + math.log(2 * b2))
    edge = 16.0 * (b1 + b2)
    near = entropy(bimodal([0.0, 0.0], [b1, b1], [edge - 1e-6, edge + 1e-6], [b2, b2], [pi, pi]))
    assert near.tolist() == pytest.approx([sep, sep], abs=2e-6)
    # Unit change by s shifts h by log s; h is below the separated bound when modes overlap.
    p = bimodal(1.0, 0.7, 2.0, 1.3, 0.45)
    s = 256.0
    ps = p.map(lambda t: t * s)
    ps = MixtureParams(ps.mu1, ps.b1, ps.mu2, ps.b2, p.pi)
    assert entropy(ps).item() == pytest.approx(entropy(p).item() + math.log(s), abs=1e-6)
    assert entropy(p).item() < 0.45 * (1 + math.log(1.4)) + 0.55 * (1 + math.log(2.6)) + math.log(2)


def test_entropy_gradient_and_errors():
    leaves = [torch.tensor([v, v + 0.3], dtype=torch.float64) for v in (0.0, 1.0, 1.5, 2.0, 0.4)]
    leaves = [t.requires_grad_() for t in leaves]
    assert torch.autograd.gradcheck(lambda *a: entropy(MixtureParams(*a)), leaves, atol=1e-6)
    p = MixtureParams(*leaves)
    # the graph path (leaves that require grad) and the in-place no-graph path agree
    assert entropy(p).requires_grad and not entropy(p.detach()).requires_grad
    assert torch.allclose(entropy(p), entropy(p.detach()), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="no distribution"):
        entropy(MixtureParams(torch.zeros(2)))
    with pytest.raises(ValueError, match="num and chunk"):
        entropy(p, num=0)
    with pytest.raises(ValueError, match="valid methods"):
        entropy(p, method="simpson")


def test_entropy_equals_previous_implementation_both_paths():
    """The buffer-reusing no-graph loop and the numpy row sort leave the values unchanged."""
    from smdnets.bench import reference_entropy as ref

    g = torch.Generator().manual_seed(3)
    n = 5000
    b1 = torch.exp(torch.empty(n).uniform_(-5, 4, generator=g))
    b2 = torch.exp(torch.empty(n).uniform_(-5, 4, generator=g))
    mu1 = torch.rand(n, generator=g) * 200
    mu2 = mu1 + torch.randn(n, generator=g) * 3 * torch.maximum(b1, b2)
    pi = torch.rand(n, generator=g) * 0.998 + 0.001
    for dtype in DTYPES:
        p = MixtureParams(*(t.to(dtype) for t in (mu1, b1, mu2, b2, pi)))
        with torch.no_grad():
            new, old = entropy(p, chunk=999), ref.entropy(p, chunk=999)
        torch.testing.assert_close(new, old, rtol=0, atol=1e-6 if dtype == torch.float32 else 1e-12)
    leaves = [t[:50].double().requires_grad_() for t in (mu1, b1, mu2, b2, pi)]
    h = entropy(MixtureParams(*leaves))  # graph path
    torch.testing.assert_close(h.detach(), ref.entropy(MixtureParams(*leaves)).detach())
    h.sum().backward()
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in leaves)
