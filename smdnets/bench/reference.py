"""Reference implementations for the ``kernels`` benchmark (:mod:`smdnets.bench.kernels`).

Two kinds of references, both kept OUT of the package's code paths:

- **previous**: verbatim copies of this package's kernels as they were before the
  "metrics at memory speed" rewrite (``smdnets.metrics`` epe/bad/d1_kitti/soft_edge_error/
  paper_metrics, ``smdnets.sampling`` boundary_mask/dilate/dda_points, ``smdnets.mixture``
  entropy). They keep their original names (``epe``, ``dda_points``, ``entropy`` ...), so the
  copied code calls its own copies; the bench checks the new code against them.
- **official**: ``official_*`` functions, faithful re-implementations (written here, not copied)
  of the approach of the official SMD-Nets code (github.com/fabiotosi92/SMD-Nets,
  ``lib/evaluation_utils.py``, ``lib/utils.py``, ``lib/data/Loader.py``): numpy boolean
  gathers for EPE/bad, full-map shifted copies for SEE, a padded-difference edge detector with
  an OpenCV dilation and full-grid point generation for DDA, and a 2000-step trapezoid grid in
  normalised disparity for the differential entropy.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from smdnets.mixture import MixtureParams, _log_weights
from smdnets.sampling import _as_tensor, _check_2d, _check_n

_tensor = _as_tensor
_REDUCTIONS = ("mean", "none", "sum")
# entropy constants of the previous implementation (copied: the package may retune them)
_CUTS = (0.0, 1.0, 3.0, 7.0, 16.0)
_TAIL = _CUTS[-1]
_SKIP_HW = 2e-5

# =============================================================================================
# previous: smdnets.sampling (before the rewrite)


def _valid_map(disp: Tensor, valid, name: str = "disp") -> Tensor:
    """Validity = finite GT AND the optional ``valid`` mask (same shape, bool)."""
    if not disp.is_floating_point():
        disp = disp.float()
    ok = torch.isfinite(disp)
    if valid is not None:
        valid = _as_tensor(valid, "valid").to(device=disp.device)
        if valid.shape != disp.shape:
            raise ValueError(
                f"valid must have the same shape as {name}, got {tuple(valid.shape)} "
                f"and {tuple(disp.shape)}"
            )
        ok = ok & valid.bool()
    return ok


def boundary_mask(disp, threshold: float = 1.0, valid=None) -> Tensor:
    """Depth-discontinuity mask of a disparity map (paper Sec. 3.4, DDA).

    A pixel is a boundary pixel if one of its 4-connected neighbours differs by more than
    ``threshold``; both pixels of such a pair are marked. Pairs that involve an invalid pixel
    (``valid`` False, NaN or inf) never count.

    Args:
        disp: (..., H, W) disparity, any units (``threshold`` is in the same units; the paper
            uses 1 pixel of disparity).
        threshold: jump size above which a neighbour pair is a discontinuity.
        valid: optional bool mask of the same shape.

    Returns:
        bool tensor (..., H, W), True on both sides of each jump.
    """
    disp = _as_tensor(disp, "disp")
    if disp.dim() < 2:
        raise ValueError(f"disp must be (..., H, W), got shape {tuple(disp.shape)}")
    ok = _valid_map(disp, valid)
    d = disp if disp.is_floating_point() else disp.float()
    mask = torch.zeros_like(ok)
    jump_x = ((d[..., :, 1:] - d[..., :, :-1]).abs() > threshold) & ok[..., :, 1:] & ok[..., :, :-1]
    jump_y = ((d[..., 1:, :] - d[..., :-1, :]).abs() > threshold) & ok[..., 1:, :] & ok[..., :-1, :]
    mask[..., :, 1:] |= jump_x
    mask[..., :, :-1] |= jump_x
    mask[..., 1:, :] |= jump_y
    mask[..., :-1, :] |= jump_y
    return mask


def dilate(mask, rho: int) -> Tensor:
    """Binary dilation with a ``rho x rho`` square kernel (separable max filter).

    ``rho`` = 0 or 1 returns the mask unchanged (the paper's "rho = 0": sample exactly on the
    boundary). For odd ``rho`` the kernel is centred; for even ``rho`` it follows OpenCV's
    default anchor ``rho // 2``: output pixel ``i`` is the max over input ``i - rho//2`` to
    ``i + rho - 1 - rho//2`` (e.g. offsets -5..4 for rho = 10), in both axes.

    Args:
        mask: (..., H, W) bool mask.
        rho: kernel size in pixels, >= 0.

    Returns:
        bool tensor of the same shape.
    """
    mask = _as_tensor(mask, "mask").bool()
    if int(rho) != rho or rho < 0:
        raise ValueError(f"rho must be a non-negative integer (kernel size in px), got {rho}")
    rho = int(rho)
    if rho <= 1:
        return mask.clone()
    lo = rho // 2
    return _window_or(_window_or(mask, rho, lo, dim=-1), rho, lo, dim=-2)


def _shift_or(x: Tensor, s: int, dim: int) -> Tensor:
    """``x[i] | x[i + s]`` along ``dim`` (False beyond the end); s may be negative."""
    out = x.clone()
    n = x.shape[dim]
    if abs(s) < n:
        if s > 0:
            out.narrow(dim, 0, n - s).logical_or_(x.narrow(dim, s, n - s))
        else:
            out.narrow(dim, -s, n + s).logical_or_(x.narrow(dim, 0, n + s))
    return out


def _window_or(x: Tensor, rho: int, lo: int, dim: int) -> Tensor:
    """1D max filter of a bool map: ``out[i] = any(x[i - lo : i - lo + rho])`` along ``dim``.

    Built by log-doubling of shifted ORs (O(log rho) passes over bool memory), which on CPU is
    an order of magnitude faster than ``max_pool2d`` on a float copy.
    """
    n = x.shape[dim]
    # prepend lo False entries so that a forward window on the padded map starts at i - lo
    pad_shape = list(x.shape)
    pad_shape[dim] = lo
    cur = torch.cat([x.new_zeros(pad_shape), x], dim=dim) if lo > 0 else x
    length = 1
    while 2 * length <= rho:
        cur = _shift_or(cur, length, dim)
        length *= 2
    if length < rho:
        cur = _shift_or(cur, rho - length, dim)
    # cur[i] = any(padded[i : i + rho]) = any(x[i - lo : i - lo + rho])
    return cur.narrow(dim, 0, n).contiguous()


def _draw(region: Tensor, n: int, generator, replacement: bool) -> Tensor:
    """Draw ``n`` flat pixel indices uniformly from the True pixels of ``region`` (H, W)."""
    flat = region.reshape(-1).nonzero().squeeze(1)
    count = flat.numel()
    gen_device = generator.device if generator is not None else region.device
    if replacement:
        pick = torch.randint(count, (n,), generator=generator, device=gen_device)
    else:
        if n > count:
            raise ValueError(
                f"cannot draw n={n} points without replacement from {count} valid pixels; "
                "lower n or use replacement=True"
            )
        pick = torch.randperm(count, generator=generator, device=gen_device)[:n]
    return flat[pick.to(region.device)]


def _points_from_pixels(disp: Tensor, flat: Tensor, generator) -> tuple[Tensor, Tensor]:
    """Pixel flat indices -> (coords (n, 2) float32 (x, y) = pixel + U[0,1), values (n,))."""
    w = disp.shape[1]
    gen_device = generator.device if generator is not None else disp.device
    offset = torch.rand((flat.numel(), 2), generator=generator, device=gen_device)
    offset = offset.to(disp.device)
    pix = torch.stack([flat % w, flat // w], dim=1).to(torch.float32)
    # in float32, j + u can round up to j + 1 for large j (ulp 2.4e-4 at 4K): clamp below j + 1
    # so that floor(coords) is always the sampled pixel and nearest lookup returns `values`.
    upper = torch.nextafter(pix + 1.0, pix)
    coords = torch.minimum(pix + offset, upper)
    return coords, disp.reshape(-1)[flat]


def dda_points(
    disp,
    n: int,
    rho: int = 10,
    threshold: float = 1.0,
    valid=None,
    generator: torch.Generator | None = None,
    *,
    replacement: bool = True,
) -> tuple[Tensor, Tensor]:
    """Depth Discontinuity Aware (DDA) sampling (paper Sec. 3.4).

    The boundary mask (:func:`boundary_mask`, 4-connected jumps > ``threshold``) is dilated by a
    ``rho x rho`` kernel (:func:`dilate`). ``n // 2`` points are drawn from the valid pixels of
    that band and ``n - n // 2`` from the remaining valid pixels, each a pixel chosen uniformly
    (with replacement) plus a uniform sub-pixel offset. When one region is empty (no boundary,
    or the band covers every valid pixel) all ``n`` points come from the other region.

    Args:
        disp: (H, W) GT disparity (tensor or numpy), units of ``threshold`` (paper: 1 px).
        n: number of points, > 0.
        rho: dilation kernel size in px (paper: 10; 0 = boundary pixels only).
        threshold: disparity jump defining a boundary.
        valid: optional (H, W) bool mask; NaN/inf in ``disp`` are invalid too.
        generator: optional ``torch.Generator`` for reproducibility.
        replacement: see :func:`random_points` (applies to each region).

    Returns:
        coords (n, 2) float32 (x, y) in pixels of disp's grid, values (n,) GT (nearest). The
        first ``n // 2`` rows are the band points, the rest the off-band points (when both
        regions are non-empty).
    """
    disp = _check_2d(disp)
    _check_n(n)
    if int(rho) != rho or rho < 0:
        raise ValueError(f"rho must be a non-negative integer (kernel size in px), got {rho}")
    ok = _valid_map(disp, valid)
    if not bool(ok.any()):
        raise ValueError("disp has no valid pixel (all masked, NaN or inf): nothing to sample")
    band = dilate(boundary_mask(disp, threshold, ok), rho) & ok
    rest = ok & ~band
    n = int(n)
    n_band = n // 2
    if not bool(band.any()):
        n_band = 0
    elif not bool(rest.any()):
        n_band = n
    parts = []
    if n_band > 0:
        parts.append(_draw(band, n_band, generator, replacement))
    if n - n_band > 0:
        parts.append(_draw(rest, n - n_band, generator, replacement))
    return _points_from_pixels(disp, torch.cat(parts), generator)


# =============================================================================================
# previous: smdnets.metrics (before the rewrite)


def _prepare(pred, gt, valid_mask) -> tuple[Tensor, Tensor, Tensor]:
    """Common checks: same shape, (H, W) or (B, H, W), float dtype; returns (pred, gt, valid)."""
    pred, gt = _tensor(pred, "pred"), _tensor(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must have the same shape, got {tuple(pred.shape)} and "
            f"{tuple(gt.shape)}; upsample the prediction to the GT grid first (nearest, as "
            "the paper does)"
        )
    if gt.dim() not in (2, 3):
        raise ValueError(f"pred and gt must be (H, W) or (B, H, W), got {tuple(gt.shape)}")
    dtype = torch.promote_types(pred.dtype, gt.dtype)
    if not dtype.is_floating_point:
        dtype = torch.float32
    pred = pred.to(device=gt.device, dtype=dtype)
    gt = gt.to(dtype=dtype)
    valid = torch.isfinite(gt)
    if valid_mask is not None:
        valid_mask = _tensor(valid_mask, "valid_mask").to(gt.device)
        if valid_mask.shape != gt.shape:
            raise ValueError(
                f"valid_mask must have the shape of gt {tuple(gt.shape)}, got "
                f"{tuple(valid_mask.shape)}"
            )
        valid = valid & valid_mask.bool()
    return pred, gt, valid


def _reduce(values: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return values
    if reduction == "sum":
        return values.sum()
    if values.numel() == 0:  # documented rule: mean over an empty set is NaN
        return torch.tensor(float("nan"), dtype=values.dtype, device=values.device)
    return values.mean()


def _check_reduction(reduction: str) -> None:
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")


def epe(pred, gt, valid_mask=None, reduction: str = "mean") -> Tensor:
    """End-point error: mean ``|pred - gt|`` over valid pixels (paper, "EPE Avg").

    Args:
        pred, gt: (H, W) or (B, H, W) disparities, same units (px).
        valid_mask: optional bool mask of the same shape (NaN/inf GT is invalid anyway).
        reduction: "mean" (NaN if no valid pixel), "sum", or "none" (1D errors of the valid
            pixels in row-major, batch-major order).
    """
    _check_reduction(reduction)
    pred, gt, valid = _prepare(pred, gt, valid_mask)
    return _reduce((pred[valid] - gt[valid]).abs(), reduction)


def bad(pred, gt, threshold: float, valid_mask=None, reduction: str = "mean") -> Tensor:
    """Bad-pixel rate: percent of valid pixels with ``|pred - gt| > threshold`` (EPE sigma).

    Args:
        pred, gt: (H, W) or (B, H, W) disparities (px); threshold in the same units.
        valid_mask: optional bool mask.
        reduction: "mean" -> percent in [0, 100] (NaN if no valid pixel); "sum" -> count of bad
            pixels; "none" -> 1D bool per valid pixel.
    """
    _check_reduction(reduction)
    pred, gt, valid = _prepare(pred, gt, valid_mask)
    is_bad = (pred[valid] - gt[valid]).abs() > threshold
    if reduction == "none":
        return is_bad
    if reduction == "sum":
        return is_bad.sum()
    return _reduce(is_bad.to(gt.dtype), "mean") * 100.0


def d1_kitti(pred, gt, valid_mask=None) -> Tensor:
    """KITTI 2015 D1: percent of valid pixels with error > 3 px AND > 5 % of the GT disparity.

    Args:
        pred, gt: (H, W) or (B, H, W) disparities in px of the evaluated image.
        valid_mask: optional bool mask (KITTI: GT != 0).
    """
    pred, gt, valid = _prepare(pred, gt, valid_mask)
    err = (pred[valid] - gt[valid]).abs()
    outlier = (err > 3.0) & (err > 0.05 * gt[valid].abs())
    return _reduce(outlier.to(gt.dtype), "mean") * 100.0


def soft_edge_error(
    pred,
    gt,
    k: int = 3,
    valid_mask=None,
    edges=None,
    threshold: float = 1.0,
    reduction: str = "mean",
    *,
    require_valid_center: bool = True,
) -> Tensor:
    """Soft Edge Error SEE_k (Chen et al. 2019; paper Sec. 4, "Evaluation Metrics").

    At each GT edge pixel p: ``SEE_k(p) = min_{q in N_k(p)} |gt(q) - pred(p)|`` where N_k(p) is
    the k x k window centred on p, restricted to valid GT pixels inside the image. A prediction
    that keeps a sharp edge but misplaces it by < k/2 px is not penalised; over-smoothing is.

    Args:
        pred, gt: (H, W) or (B, H, W) disparities (px).
        k: odd window size (paper: 3 and 5); k = 1 gives ``|gt - pred|`` on the edges.
        valid_mask: optional bool mask of valid GT.
        edges: optional bool mask of edge pixels (e.g. KITTI instance boundaries); default
            ``boundary_mask(gt, threshold, valid)`` (4-connected GT jumps > ``threshold``).
        threshold: GT jump (px) that defines an edge when ``edges`` is None.
        reduction: "mean" (NaN when there is no edge pixel), "sum", or "none" (1D per-edge-pixel
            errors, row-major / batch-major order).
        require_valid_center: evaluate only edge pixels whose own GT is valid (default). If
            False, any edge pixel with at least one valid GT pixel in its window counts.

    Memory: only the E edge pixels are gathered, once per window offset (k^2 passes over E
    values plus one +inf-padded copy of gt), so a 3840x2160 map needs no row chunking.
    """
    _check_reduction(reduction)
    if int(k) != k or k < 1 or k % 2 == 0:
        raise ValueError(f"k must be an odd positive window size (3 or 5 in the paper), got {k}")
    k = int(k)
    pred, gt, valid = _prepare(pred, gt, valid_mask)
    if edges is None:
        edges = boundary_mask(gt, threshold, valid)
    else:
        edges = _tensor(edges, "edges").to(gt.device)
        if edges.shape != gt.shape:
            raise ValueError(
                f"edges must have the shape of gt {tuple(gt.shape)}, got {tuple(edges.shape)}"
            )
        edges = edges.bool()
    if require_valid_center:
        edges = edges & valid
    batched = gt.dim() == 3
    gt3 = gt if batched else gt.unsqueeze(0)
    b, h, w = gt3.shape
    r = k // 2
    hp, wp = h + 2 * r, w + 2 * r
    # invalid or out-of-image window pixels are +inf so they never win the min
    padded = torch.full((b, hp, wp), math.inf, dtype=gt.dtype, device=gt.device)
    valid3 = valid if batched else valid.unsqueeze(0)
    padded[:, r : r + h, r : r + w] = torch.where(valid3, gt3, math.inf)
    padded = padded.reshape(-1)
    idx = (edges if batched else edges.unsqueeze(0)).nonzero()
    p_val = (pred if batched else pred.unsqueeze(0))[idx[:, 0], idx[:, 1], idx[:, 2]]
    base = idx[:, 0] * (hp * wp) + (idx[:, 1] + r) * wp + (idx[:, 2] + r)
    err = torch.full_like(p_val, math.inf)
    seen = torch.zeros_like(p_val, dtype=torch.bool)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            q_val = padded[base + (dy * wp + dx)]
            err = torch.minimum(err, (q_val - p_val).abs())  # minimum propagates NaN preds
            if not require_valid_center:
                seen |= torch.isfinite(q_val)
    if not require_valid_center:
        err = err[seen]  # edge pixels without any valid GT in their window are not scored
    return _reduce(err, reduction)


def paper_metrics(pred, gt, valid_mask=None, edges=None, *, threshold: float = 1.0, d1=False):
    """The paper's row for one image: SEE3/SEE5 (Avg, sigma(1), sigma(2)), EPE (Avg, sigma(1-3)).

    sigma(D) is the percent of edge pixels (SEE) or valid pixels (EPE) with error > D px. Also
    returns ``n_valid`` and ``n_edges``; SEE values are NaN when the image has no edge pixel and
    all values are NaN when it has no valid pixel (documented rule, see module docstring).

    Args:
        pred, gt: (H, W) disparities (px); (B, H, W) returns a list of B rows.
        valid_mask: optional bool mask of valid GT.
        edges: optional bool edge mask (e.g. KITTI instance boundaries) for SEE.
        threshold: GT jump defining edges when ``edges`` is None.
        d1: also report KITTI ``D1`` (percent).

    Returns:
        dict of floats (or a list of dicts for a batch).
    """
    pred, gt, valid = _prepare(pred, gt, valid_mask)
    if gt.dim() == 3:
        e = None if edges is None else _tensor(edges, "edges")
        return [
            paper_metrics(
                pred[i], gt[i], valid[i], None if e is None else e[i], threshold=threshold, d1=d1
            )
            for i in range(gt.shape[0])
        ]
    row: dict[str, float] = {}
    if edges is None:  # computed once for both window sizes
        edges = boundary_mask(gt, threshold, valid)
    for k in (3, 5):
        see = soft_edge_error(pred, gt, k, valid, edges, threshold, reduction="none")
        row[f"SEE{k}_avg"] = _reduce(see, "mean").item()
        for s in (1, 2):
            row[f"SEE{k}_s{s}"] = (_reduce((see > s).to(gt.dtype), "mean") * 100.0).item()
        row["n_edges"] = int(see.numel())
    err = epe(pred, gt, valid, reduction="none")
    row["EPE_avg"] = _reduce(err, "mean").item()
    for s in (1, 2, 3):
        row[f"EPE_s{s}"] = (_reduce((err > s).to(gt.dtype), "mean") * 100.0).item()
    if d1:
        row["D1"] = d1_kitti(pred, gt, valid).item()
    row["n_valid"] = int(err.numel())
    return row


# =============================================================================================
# previous: smdnets.mixture.entropy (before the rewrite)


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
    lw1, lw2 = _log_weights(pi)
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


# =============================================================================================
# official: re-implementations of the approach of the official SMD-Nets code (numpy / OpenCV)


def official_boundaries(gt: np.ndarray, threshold: float = 1.0, dilation: int = 0) -> np.ndarray:
    """Edge map as the official code builds it (``lib/utils.py``, ``get_boundaries``).

    A pixel is an edge where its disparity differs by more than ``threshold`` from its upper,
    lower, left or right neighbour: four padded full-map difference maps OR-ed together (no
    validity test: the official marks GT 0 as invalid only later, through the mask). With
    ``dilation`` > 0 the float map is dilated by an OpenCV ``dilation x dilation`` box.

    Args:
        gt: (H, W) float32 GT disparity (px).
        threshold: jump (px) defining an edge (official: 1).
        dilation: box size of the dilation (official DDA: 10; SEE: 0).

    Returns:
        (H, W) float32 map of 0/1 (the official keeps it as float for ``gt * edges``).
    """
    import cv2

    up = np.pad(np.abs(gt[1:, :] - gt[:-1, :]) > threshold, ((1, 0), (0, 0)))
    down = np.pad(np.abs(gt[:-1, :] - gt[1:, :]) > threshold, ((0, 1), (0, 0)))
    left = np.pad(np.abs(gt[:, 1:] - gt[:, :-1]) > threshold, ((0, 0), (1, 0)))
    right = np.pad(np.abs(gt[:, :-1] - gt[:, 1:]) > threshold, ((0, 0), (0, 1)))
    edges = (up | down | left | right).astype(np.float32)
    if dilation > 0:
        edges = cv2.dilate(edges, np.ones((dilation, dilation), np.uint8), iterations=1)
    return edges


def official_eval_disp(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray):
    """EPE and bad-1/2/3 the official way (``eval_disp``): boolean gather, then reductions.

    ``|gt[mask] - pred[mask]|`` materialises the valid pixels once; EPE is its mean and bad-D
    is ``100 * count(err > D) / count(mask)`` (paper: EPE sigma(D)).

    Args:
        pred, gt: (H, W) float32 disparities (px); mask: (H, W) bool valid pixels.

    Returns:
        (epe px, bad1 %, bad2 %, bad3 %); zeros when no pixel is valid (official rule).
    """
    n = int(mask.sum())
    if n == 0:
        return 0.0, 0.0, 0.0, 0.0
    err = np.abs(gt[mask] - pred[mask])
    return (float(err.mean()), *(100.0 * float((err > t).sum()) / n for t in (1.0, 2.0, 3.0)))


def _official_shift(a: np.ndarray, dy: int, dx: int, fill: float = 0.0) -> np.ndarray:
    """Full-map copy of ``a`` moved by (dy, dx) with ``fill`` entering at the border (np.roll)."""
    out = np.roll(a, dx, axis=1)
    if dx > 0:
        out[:, :dx] = fill
    elif dx < 0:
        out[:, dx:] = fill
    out = np.roll(out, dy, axis=0)
    if dy > 0:
        out[:dy, :] = fill
    elif dy < 0:
        out[dy:, :] = fill
    return out


def official_soft_edge_error(pred, gt, mask, k: int = 3, threshold: float = 1.0) -> float:
    """SEE_k the official way (``eval_edges`` / ``soft_edge_error``), incl. edge detection.

    ``SEE_k(p) = min_{q in N_k(p)} |gt(q) - pred(p)|`` computed for EVERY pixel as the
    minimum over k^2 full-map shifted copies of ``gt`` (zero-filled at the border, as the
    official code does), then averaged over the valid edge pixels.

    Args:
        pred, gt: (H, W) float32 (px); mask: (H, W) bool valid GT; k: odd window (3 or 5).

    Returns:
        mean SEE_k over valid edge pixels (0 when there is none, the official rule).
    """
    edges = official_boundaries(gt, threshold) > 0
    sel = mask & edges
    if not sel.any():
        return 0.0
    r = k // 2
    diffs = [
        np.abs(_official_shift(gt, dy, dx) - pred)
        for dy in range(-r, r + 1)
        for dx in range(-r, r + 1)
    ]
    return float(np.minimum.reduce(diffs)[sel].mean())


def official_dda(gt: np.ndarray, n: int, rho: int = 10, threshold: float = 1.0, rng=None):
    """DDA sampling the official way (``Loader.sampling``, ``sampling == "dda"``).

    Edge map dilated by an OpenCV ``rho x rho`` box; the sub-pixel grid of EVERY pixel is
    generated twice (for ``gt * (1 - edges)`` and ``gt * edges``), each point reads its GT by
    rounding to the nearest pixel and points with GT 0 (invalid, or outside the region) are
    dropped; then ``n // 2`` points are drawn from each set with ``np.random.choice``.

    Args:
        gt: (H, W) float32 GT disparity (px, 0 = invalid); n: points; rho: dilation (px).
        rng: numpy Generator (default: a fresh one).

    Returns:
        (n, 3) float32 rows (u, v, d): first the band points, then the others.
    """
    rng = np.random.default_rng() if rng is None else rng
    h, w = gt.shape
    edges = official_boundaries(gt, threshold, rho)
    v_grid, u_grid = np.mgrid[0:h, 0:w]
    u_grid, v_grid = u_grid.ravel().astype(np.float64), v_grid.ravel().astype(np.float64)

    def coords(region_gt):
        u = u_grid + rng.random(u_grid.size)
        v = v_grid + rng.random(v_grid.size)
        d = region_gt[
            np.clip(np.rint(v).astype(np.int64), 0, h - 1),
            np.clip(np.rint(u).astype(np.int64), 0, w - 1),
        ]
        keep = np.nonzero(d)
        return np.stack((u[keep], v[keep], d[keep]), axis=-1)

    others = coords(gt * (1.0 - edges))
    band = coords(gt * edges)
    if band.shape[0] == 0:
        everything = coords(gt)
        return everything[rng.choice(everything.shape[0], n)].astype(np.float32)
    n_band = min(n // 2, int(edges.sum()) // 2)
    pick_b = rng.choice(band.shape[0], n_band)
    pick_o = rng.choice(others.shape[0], n - n_band)
    return np.concatenate([band[pick_b], others[pick_o]], 0).astype(np.float32)


def official_entropy(mu1, b1, mu2, b2, pi, n: int = 2000, lo: float = -1.0, hi: float = 2.0):
    """Differential entropy the official way (``lib/utils.py``, ``differential_entropy``).

    ``h = -int p log p`` (paper Eq. 7) by the trapezoid rule on ``n`` steps of ``[lo, hi]``
    in NORMALISED disparity (d / maxdisp), every pixel evaluated at every grid node; terms
    with ``p < 1e-6`` are set to 0 (the official mask). Error: ~1e-2 nats when a scale is
    close to the grid step (3 / 2000).

    Args:
        mu1, b1, mu2, b2, pi: (H, W) float32 numpy arrays, normalised units; pi weights mode 1.
        n, lo, hi: grid (official: 2000 steps on [-1, 2]).

    Returns:
        (H, W) entropy in nats of the normalised disparity (add ``log(maxdisp)`` for px).
    """
    eps = 1e-6
    step = (hi - lo) / n

    def density(x):
        return pi * 0.5 / b1 * np.exp(-np.abs(x - mu1) / b1) + (1.0 - pi) * 0.5 / b2 * np.exp(
            -np.abs(x - mu2) / b2
        )

    # end nodes as the official sums them: p / 2 (not p log p / 2), both ~0 on [-1, 2]
    total = 0.5 * (density(lo) + density(hi))
    for k in range(1, n):
        p = density(lo + k * step)
        term = p * np.log(np.maximum(p, eps))
        term[p < eps] = 0.0
        total = total + term
    return -step * total


def fine_entropy(mu1: float, b1: float, mu2: float, b2: float, pi: float, n: int = 400_001):
    """Accuracy reference for one pixel: float64 trapezoid of ``-p log p`` (Eq. 7), n nodes.

    The grid spans ``[min(mu_k - 40 b_k), max(mu_k + 40 b_k)]`` (mass outside < 1e-17), with
    ``log p`` by logaddexp so that no node underflows; with >= 400 nodes per scale the rule's
    error is ~1e-7 nats.
    """
    lo = min(mu1 - 40 * b1, mu2 - 40 * b2)
    hi = max(mu1 + 40 * b1, mu2 + 40 * b2)
    x = np.linspace(lo, hi, max(n, int(400 * (hi - lo) / min(b1, b2))))
    la1 = math.log(max(pi, 1e-6)) - math.log(2 * b1) - np.abs(x - mu1) / b1
    la2 = math.log1p(-min(pi, 1 - 1e-6)) - math.log(2 * b2) - np.abs(x - mu2) / b2
    lp = np.logaddexp(la1, la2)
    f = -np.exp(lp) * lp
    return float(np.sum((f[1:] + f[:-1]) * 0.5 * np.diff(x)))
