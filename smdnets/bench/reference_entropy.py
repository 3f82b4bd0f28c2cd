"""The previous ``smdnets.mixture.entropy`` (before the buffer-reuse rewrite), verbatim: the
"previous" reference of the ``kernels`` benchmark's entropy row (:mod:`smdnets.bench.kernels`)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from smdnets.mixture import MixtureParams, log_weights

__all__ = [
    "entropy",
]

_CUTS = (0.0, 1.0, 3.0, 7.0, 16.0)
_TAIL = _CUTS[-1]
_SKIP_HW = 2e-5


def _segment_integrals(b1, b2, delta, lw1, lw2, num: int, direct: bool) -> Tensor:
    """Gauss-Legendre over the segments between sorted breakpoints; returns (n,) integrals.

    Works in the offset x = d - mu1 so sharp modes stay resolvable in float32 when mu is large.
    Both kinks (x = 0 and x = delta) are breakpoints, so each log-density is LINEAR on every
    segment: la_k(xi) = A_k + B_k xi for the node xi in [-1, 1]; nodes cost a few ops each.
    """
    cuts = torch.tensor(_CUTS, dtype=b1.dtype, device=b1.device)
    cuts = torch.cat([-cuts.flip(0)[:-1], cuts])  # symmetric, 0 once
    bp = torch.cat([cuts * b1[:, None], delta[:, None] + cuts * b2[:, None]], dim=1)
    bp = bp.sort(dim=1).values
    half = (bp[:, 1:] - bp[:, :-1]).mul_(0.5)  # (n, S) half-lengths
    mid = (bp[:, 1:] + bp[:, :-1]).mul_(0.5)
    ib1, ib2 = b1.reciprocal()[:, None], b2.reciprocal()[:, None]
    off2 = mid - delta[:, None]
    a1 = (lw1 - torch.log(2.0 * b1))[:, None] - mid.abs() * ib1
    s1 = -(mid.sign() * half * ib1)
    a2 = (lw2 - torch.log(2.0 * b2))[:, None] - off2.abs() * ib2
    s2 = -(off2.sign() * half * ib2)
    # In-place ops save time and memory but break autograd: use them only without a graph.
    inplace = not (torch.is_grad_enabled() and any(t.requires_grad for t in (a1, s1, a2, s2)))
    acc = torch.zeros_like(a1)
    xg, wg = np.polynomial.legendre.leggauss(num)
    for xi, wi in zip(xg.tolist(), wg.tolist()):
        # Clamp at -80: no denormals/underflow (slow, and 0 * log 0); e^-80 terms are negligible.
        la1 = torch.add(a1, s1, alpha=xi).clamp_min(-80.0)
        la2 = torch.add(a2, s2, alpha=xi).clamp_min(-80.0)
        q1, q2 = la1.exp(), la2.exp()
        p = q1 + q2
        if inplace:
            f = p.log().mul_(p)
            if not direct:  # p H(rho) = p log p - q1 log q1 - q2 log q2
                f.sub_(q1.mul_(la1)).sub_(q2.mul_(la2))
        else:
            f = p * p.log()
            if not direct:
                f = f - q1 * la1 - q2 * la2
        w = -wi if direct else wi
        acc = acc.add_(f, alpha=w) if inplace else acc + w * f
    return (acc * half).sum(1)


def entropy(
    params: MixtureParams,
    *,
    num: int = 3,
    chunk: int = 16384,
    method: str = "auto",
) -> Tensor:
    """Differential entropy ``h = -int p(d) log p(d) dd`` of the output distribution (Eq. 7).

    Unimodal: the closed form ``1 + log(2 b)``. Bimodal (``method="auto"``) uses the exact
    identity ``h = H(w) + w1 (1 + log 2 b1) + w2 (1 + log 2 b2) - int p(d) H(rho(d)) dd``, with
    ``H(w)`` the binary entropy of ``(pi, 1 - pi)`` and ``rho(d)`` the posterior responsibilities
    of the two modes: only the last (mixing) term, which is bounded by ``H(w)`` and vanishes
    when the modes separate, needs quadrature. It is integrated by ``num``-point Gauss-Legendre
    on every segment between the sorted breakpoints ``mu_k + c b_k``, c in +-{0, 1, 3, 7, 16}
    (17 segments), so each mode is resolved at its own scale however sharp or far apart the
    modes are. Elements whose +-16 b ranges do not overlap (mixing term < 1e-6), or whose
    ``H(w) <= 2e-5`` (pi saturated), skip the quadrature. ``method="direct"`` integrates
    ``-p log p`` itself on the same segments in float64 (a check of the identity, slower and
    less accurate per node; also applies to unimodal inputs). Differentiable (gradcheck
    passes); for large maps that need no gradient call it under ``torch.no_grad()``, which
    also enables the faster in-place kernel.

    Accuracy, ``num=3`` (default), vs a 1e5-point-per-mode float64 trapezoid over 259 cases
    (b from 1e-4 to 300, modes 0-30 scales apart, pi in [1e-3, 1 - 1e-3]): max error 7e-5 nats
    in float32 and float64 (``num=4``: 3e-6; ``num=2``: 2e-3). Cost: 51 nodes of ~10 elementwise
    ops per overlapping element, ``chunk`` elements at a time (peak extra memory about
    ``chunk * 17 * 12`` values). A 3840x2160 float32 map with EVERY pixel overlapping takes
    11-16 s with one thread on a loaded 2-core machine (pixels with separated modes are free).
    On an oversubscribed machine prefer ``torch.set_num_threads(1)``: intra-op threads thrash.

    Args:
        params: unimodal or bimodal MixtureParams (...), scales > 0 in disparity units.
        num: Gauss-Legendre nodes per segment (accuracy knob); chunk: elements per block.
        method: ``"auto"`` (closed form + mixing-term quadrature) or ``"direct"``.
    Returns:
        (...) entropy in nats; it shifts by ``log(s)`` when disparity units scale by ``s``.
    """
    if method not in ("auto", "direct"):
        raise ValueError(f"unknown entropy method {method!r}; valid methods are ['auto', 'direct']")
    if params.kind == "disparity":
        raise ValueError("a 'disparity' output has no distribution; entropy needs unimodal/bimodal")
    if num < 1 or chunk < 1:
        raise ValueError(f"num and chunk must be >= 1, got num={num}, chunk={chunk}")
    direct = method == "direct"
    if params.kind == "unimodal":
        if not direct:
            return 1.0 + torch.log(2.0 * params.b1)
        b = params.b1
        params = MixtureParams(params.mu1, b, params.mu1, b, torch.full_like(b, 0.5))
    shape, dtype = params.shape, params.mu1.dtype
    flat = [t.reshape(-1) for t in (params.mu1, params.b1, params.mu2, params.b2, params.pi)]
    if direct:
        flat = [t.double() for t in flat]
    mu1, b1, mu2, b2, pi = flat
    lw1, lw2 = log_weights(pi)
    delta = mu2 - mu1
    if direct:
        out = torch.zeros_like(mu1)
        idx = torch.arange(mu1.numel(), device=mu1.device)
    else:
        w1, w2 = lw1.exp(), lw2.exp()
        hw = -(w1 * lw1 + w2 * lw2)  # binary entropy H(w) >= mixing term >= 0
        out = hw + w1 * (1.0 + torch.log(2.0 * b1)) + w2 * (1.0 + torch.log(2.0 * b2))
        need = (delta.abs() < _TAIL * (b1 + b2)) & (hw > _SKIP_HW)
        idx = torch.nonzero(need).reshape(-1)
    sign = 1.0 if direct else -1.0
    for s in range(0, idx.numel(), chunk):
        i = idx[s : s + chunk]
        val = _segment_integrals(b1[i], b2[i], delta[i], lw1[i], lw2[i], num, direct)
        out.index_add_(0, i, val, alpha=sign)
    return out.to(dtype).reshape(shape)
