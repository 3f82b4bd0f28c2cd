"""Laplacian and bimodal-Laplacian output distributions of the SMD head (paper Eqs. 4, 6, 7).

All densities are over disparity ``d`` in the caller's units (input pixels by convention, or
the normalised ``[0, 1]`` range used during training). Log-densities are computed with
``logsumexp`` so that they stay finite for scales down to ``1e-6`` and residuals up to ``1e3``
in float32 and float64. The mixture weight ``pi`` is clamped to ``[PI_EPS, 1 - PI_EPS]`` before
taking logs (``PI_EPS = 1e-6``); the clamp has zero gradient outside that range.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor

PI_EPS = 1e-6
MODE_RULES = ("density", "peak")
_FIELDS = ("mu1", "b1", "mu2", "b2", "pi")
_KINDS = {"disparity": ("mu1",), "unimodal": ("mu1", "b1"), "bimodal": _FIELDS}
# Entropy quadrature: per-component breakpoints mu_k + c * b_k (c in +-_CUTS, in scale units).
# Beyond 16 scales a Laplacian holds < 1.2e-7 of its mass, so the mixing term vanishes there.
_CUTS = (0.0, 1.0, 3.0, 7.0, 16.0)
_TAIL = _CUTS[-1]
_SKIP_HW = 2e-5  # the mixing term is <= H(w): skipping it costs at most this many nats


@dataclass
class MixtureParams:
    """Parameters of the per-point output distribution (Eq. 4), all tensors of one shape.

    Args:
        mu1: (...) mean of mode 1 (disparity units); the only field of a "disparity" output.
        b1: (...) Laplacian scale of mode 1 (> 0, disparity units); with mu1 a "unimodal" output.
        mu2, b2: (...) mean and scale of mode 2 (bimodal only).
        pi: (...) weight of mode 1 in (0, 1); mode 2 has weight 1 - pi (bimodal only).
    """

    mu1: Tensor
    b1: Tensor | None = None
    mu2: Tensor | None = None
    b2: Tensor | None = None
    pi: Tensor | None = None

    def __post_init__(self) -> None:
        present = tuple(f for f in _FIELDS if getattr(self, f) is not None)
        if present not in _KINDS.values():
            want = _FIELDS if set(present) & {"mu2", "b2", "pi"} else _KINDS["unimodal"]
            missing = [f for f in want if getattr(self, f) is None]
            raise ValueError(
                f"MixtureParams got fields {list(present)}, missing {missing}: pass mu1 only "
                "(disparity), mu1 and b1 (unimodal), or all of mu1, b1, mu2, b2, pi (bimodal)"
            )
        for f in present:
            if not isinstance(getattr(self, f), Tensor):
                raise TypeError(
                    f"MixtureParams.{f} must be a torch.Tensor, got "
                    f"{type(getattr(self, f)).__name__}"
                )
        shapes = {f: tuple(getattr(self, f).shape) for f in present}
        if len(set(shapes.values())) > 1:
            raise ValueError(f"MixtureParams fields must share one shape, got {shapes}")

    @property
    def kind(self) -> str:
        """``"disparity"``, ``"unimodal"`` or ``"bimodal"``, from the fields that are set."""
        present = tuple(f for f in _FIELDS if getattr(self, f) is not None)
        return next(k for k, v in _KINDS.items() if v == present)

    @property
    def shape(self) -> torch.Size:
        """Shape shared by all fields."""
        return self.mu1.shape

    def as_dict(self) -> dict[str, Tensor]:
        """The non-None fields as a dict (keys mu1, b1, mu2, b2, pi)."""
        return {
            f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None
        }

    def map(self, fn: Callable[[Tensor], Tensor]) -> MixtureParams:
        """Apply ``fn`` to every non-None field (e.g. reshape, index, move) and rebuild."""
        return MixtureParams(**{k: fn(v) for k, v in self.as_dict().items()})

    def detach(self) -> MixtureParams:
        """Detached copy of every field."""
        return self.map(lambda t: t.detach())

    def to(self, *args, **kwargs) -> MixtureParams:
        """``Tensor.to`` on every field (device and/or dtype)."""
        return self.map(lambda t: t.to(*args, **kwargs))

    @staticmethod
    def cat(items: list[MixtureParams], dim: int = 0) -> MixtureParams:
        """Concatenate parameter sets of one kind along ``dim``."""
        if not items:
            raise ValueError("MixtureParams.cat needs at least one MixtureParams")
        kinds = {p.kind for p in items}
        if len(kinds) > 1:
            raise ValueError(f"MixtureParams.cat needs one kind, got {sorted(kinds)}")
        keys = items[0].as_dict().keys()
        return MixtureParams(
            **{k: torch.cat([getattr(p, k) for p in items], dim=dim) for k in keys}
        )


def laplace_log_prob(d: Tensor, mu: Tensor, b: Tensor) -> Tensor:
    """Log-density of a Laplacian, ``-log(2 b) - |d - mu| / b`` (one mode of Eq. 4).

    Args:
        d: (...) disparities; mu: (...) means; b: (...) scales > 0 (same units, broadcastable).
    """
    return -torch.log(2.0 * b) - (d - mu).abs() / b


def log_weights(pi: Tensor) -> tuple[Tensor, Tensor]:
    """log(pi), log(1 - pi) with pi clamped to [PI_EPS, 1 - PI_EPS] (log1p keeps small pi exact)."""
    pi = pi.clamp(PI_EPS, 1.0 - PI_EPS)
    return torch.log(pi), torch.log1p(-pi)


def bimodal_log_prob(d: Tensor, params: MixtureParams) -> Tensor:
    """Log-density of the bimodal Laplacian mixture (Eq. 4), via logsumexp of the two modes.

    Args:
        d: (...) disparities (same units as the params, broadcastable with their shape).
        params: bimodal :class:`MixtureParams`.
    Returns:
        (...) ``log(pi L(d; mu1, b1) + (1 - pi) L(d; mu2, b2))``; finite for b >= 1e-6 and
        ``|d - mu| <= 1e3`` in float32 and float64 (gradients too).
    """
    _require(params, "bimodal", "bimodal_log_prob")
    lw1, lw2 = log_weights(params.pi)
    a1 = lw1 + laplace_log_prob(d, params.mu1, params.b1)
    a2 = lw2 + laplace_log_prob(d, params.mu2, params.b2)
    return torch.logaddexp(a1, a2)


def log_prob(d: Tensor, params: MixtureParams) -> Tensor:
    """Log-density of a unimodal (Laplacian) or bimodal (Eq. 4) output at disparities ``d``."""
    if params.kind == "unimodal":
        return laplace_log_prob(d, params.mu1, params.b1)
    if params.kind == "bimodal":
        return bimodal_log_prob(d, params)
    raise ValueError(
        "a 'disparity' output has no density; use an L1 loss or a unimodal/bimodal head"
    )


def mode(params: MixtureParams, rule: str = "density") -> Tensor:
    """Disparity estimate: the mean with the higher mixture density (Eq. 6).

    Args:
        params: MixtureParams of shape (...); "disparity"/"unimodal" kinds return ``mu1``.
        rule: ``"density"`` (paper, Eq. 6): ``mu1`` where ``p(mu1) >= p(mu2)`` under the FULL
            mixture; ``"peak"`` (official code): ``mu1`` where ``pi / b1 > (1 - pi) / b2``, i.e.
            each mode's own peak height, ignoring the other mode's tail.
    Returns:
        (...) selected mean, same units as ``mu1``.
    """
    if rule not in MODE_RULES:
        raise ValueError(f"unknown mode rule {rule!r}; valid rules are {list(MODE_RULES)}")
    if params.kind != "bimodal":
        return params.mu1
    if rule == "density":
        pick1 = bimodal_log_prob(params.mu1, params) >= bimodal_log_prob(params.mu2, params)
    else:
        lw1, lw2 = log_weights(params.pi)
        pick1 = lw1 - torch.log(params.b1) > lw2 - torch.log(params.b2)
    return torch.where(pick1, params.mu1, params.mu2)


def _sorted_rows(bp: Tensor) -> Tensor:
    """Rows of ``bp`` sorted ascending (numpy's row sort is ~2x torch's at one thread)."""
    if bp.device.type == "cpu" and not bp.requires_grad:
        return torch.from_numpy(np.sort(bp.numpy(), axis=1))
    return bp.sort(dim=1).values


def _segment_integrals(b1, b2, delta, lw1, lw2, num: int, direct: bool) -> Tensor:
    """Gauss-Legendre over the segments between sorted breakpoints; returns (n,) integrals.

    Works in the offset x = d - mu1 so sharp modes stay resolvable in float32 when mu is large.
    Both kinks (x = 0 and x = delta) are breakpoints, so each log-density is LINEAR on every
    segment: la_k(xi) = A_k + B_k xi for the node xi in [-1, 1]; nodes cost a few ops each.
    """
    cuts = torch.tensor(_CUTS, dtype=b1.dtype, device=b1.device)
    cuts = torch.cat([-cuts.flip(0)[:-1], cuts])  # symmetric, 0 once
    bp = torch.cat([cuts * b1[:, None], delta[:, None] + cuts * b2[:, None]], dim=1)
    bp = _sorted_rows(bp)
    half = (bp[:, 1:] - bp[:, :-1]).mul_(0.5)  # (n, S) half-lengths
    mid = (bp[:, 1:] + bp[:, :-1]).mul_(0.5)
    ib1, ib2 = b1.reciprocal()[:, None], b2.reciprocal()[:, None]
    off2 = mid - delta[:, None]
    a1 = (lw1 - torch.log(2.0 * b1))[:, None] - mid.abs() * ib1
    s1 = -(mid.sign() * half * ib1)
    a2 = (lw2 - torch.log(2.0 * b2))[:, None] - off2.abs() * ib2
    s2 = -(off2.sign() * half * ib2)
    xg, wg = np.polynomial.legendre.leggauss(num)
    nodes = list(zip(xg.tolist(), wg.tolist()))
    if not (torch.is_grad_enabled() and any(t.requires_grad for t in (a1, s1, a2, s2))):
        return _node_sum_nograd(a1, s1, a2, s2, half, nodes, direct)
    acc = torch.zeros_like(a1)
    for xi, wi in nodes:  # autograd-friendly (out-of-place) version of _node_sum_nograd
        la1 = torch.add(a1, s1, alpha=xi).clamp_min(-80.0)
        la2 = torch.add(a2, s2, alpha=xi).clamp_min(-80.0)
        q1, q2 = la1.exp(), la2.exp()
        p = q1 + q2
        f = p * p.log()
        if not direct:
            f = f - q1 * la1 - q2 * la2
        acc = acc + (-wi if direct else wi) * f
    return (acc * half).sum(1)


def _node_sum_nograd(a1, s1, a2, s2, half, nodes, direct: bool) -> Tensor:
    """Node loop without a graph: six preallocated (n, S) buffers, every op ``out=``/in place.

    Why: the loop is ~40 elementwise ops per chunk over (chunk, 17) values; writing into
    reused buffers avoids one fresh allocation (and its cache misses) per op.
    """
    la1, la2, q1, q2, p, f = (torch.empty_like(a1) for _ in range(6))
    acc = torch.zeros_like(a1)
    for xi, wi in nodes:
        # Clamp at -80: no denormals/underflow (slow, and 0 * log 0); e^-80 terms are negligible.
        torch.add(a1, s1, alpha=xi, out=la1).clamp_min_(-80.0)
        torch.add(a2, s2, alpha=xi, out=la2).clamp_min_(-80.0)
        torch.exp(la1, out=q1)
        torch.exp(la2, out=q2)
        torch.add(q1, q2, out=p)
        torch.log(p, out=f).mul_(p)
        if not direct:  # p H(rho) = p log p - q1 log q1 - q2 log q2
            f.sub_(q1.mul_(la1)).sub_(q2.mul_(la2))
        acc.add_(f, alpha=-wi if direct else wi)
    return acc.mul_(half).sum(1)


def entropy(
    params: MixtureParams,
    *,
    num: int = 3,
    chunk: int = 8192,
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
    ``chunk * 17 * 12`` values). Without a graph the node loop runs in preallocated buffers;
    pixels with separated modes are free (timings: ``smdnets bench --only kernels``).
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


def _require(params: MixtureParams, kind: str, where: str) -> None:
    if not isinstance(params, MixtureParams):
        raise TypeError(f"{where} needs a MixtureParams, got {type(params).__name__}")
    if params.kind != kind:
        raise ValueError(f"{where} needs a {kind} MixtureParams, got kind {params.kind!r}")


__all__ = [
    "MODE_RULES",
    "PI_EPS",
    "MixtureParams",
    "bimodal_log_prob",
    "entropy",
    "laplace_log_prob",
    "log_prob",
    "log_weights",
    "mode",
]
