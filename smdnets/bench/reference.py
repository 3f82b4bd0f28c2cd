"""Previous kernels: the reference of the ``kernels`` benchmark (:mod:`smdnets.bench.kernels`).

Kept OUT of the package's code paths (the official-approach references are in
:mod:`smdnets.bench.official`):

- **previous**: verbatim copies of this package's kernels as they were before the
  "metrics at memory speed" rewrite (``smdnets.metrics`` epe/bad/d1_kitti/soft_edge_error/
  paper_metrics, ``smdnets.sampling`` boundary_mask/dilate/dda_points, ``smdnets.mixture``
  entropy). They keep their original names (``epe``, ``dda_points``, ``entropy`` ...), so the
  copied code calls its own copies; the helpers the rewrite left unchanged (``window_or``,
  ``points_from_pixels``, ``reduce_values``, ``check_reduction``) are imported from the current
  modules instead of copied; the previous entropy is in :mod:`smdnets.bench.reference_entropy`.
  The bench checks the new code against them.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from smdnets.arrays import as_tensor, check_2d

# Helpers the rewrite left unchanged are the current ones, not copies of them.
from smdnets.boundaries import window_or
from smdnets.masked import check_reduction, reduce_values
from smdnets.sampling import check_n, points_from_pixels

__all__ = [
    "bad",
    "boundary_mask",
    "d1_kitti",
    "dda_points",
    "dilate",
    "epe",
    "paper_metrics",
    "soft_edge_error",
]

_tensor = as_tensor
# entropy constants of the previous implementation (copied: the package may retune them)

# =============================================================================================
# previous: smdnets.sampling (before the rewrite)


def _valid_map(disp: Tensor, valid, name: str = "disp") -> Tensor:
    """Validity = finite GT AND the optional ``valid`` mask (same shape, bool)."""
    if not disp.is_floating_point():
        disp = disp.float()
    ok = torch.isfinite(disp)
    if valid is not None:
        valid = as_tensor(valid, "valid").to(device=disp.device)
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
    disp = as_tensor(disp, "disp")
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
    mask = as_tensor(mask, "mask").bool()
    if int(rho) != rho or rho < 0:
        raise ValueError(f"rho must be a non-negative integer (kernel size in px), got {rho}")
    rho = int(rho)
    if rho <= 1:
        return mask.clone()
    lo = rho // 2
    return window_or(window_or(mask, rho, lo, dim=-1), rho, lo, dim=-2)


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
        replacement: see ``random_points`` (applies to each region).

    Returns:
        coords (n, 2) float32 (x, y) in pixels of disp's grid, values (n,) GT (nearest). The
        first ``n // 2`` rows are the band points, the rest the off-band points (when both
        regions are non-empty).
    """
    disp = check_2d(disp)
    check_n(n)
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
    return points_from_pixels(disp, torch.cat(parts), generator)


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


def epe(pred, gt, valid_mask=None, reduction: str = "mean") -> Tensor:
    """End-point error: mean ``|pred - gt|`` over valid pixels (paper, "EPE Avg").

    Args:
        pred, gt: (H, W) or (B, H, W) disparities, same units (px).
        valid_mask: optional bool mask of the same shape (NaN/inf GT is invalid anyway).
        reduction: "mean" (NaN if no valid pixel), "sum", or "none" (1D errors of the valid
            pixels in row-major, batch-major order).
    """
    check_reduction(reduction)
    pred, gt, valid = _prepare(pred, gt, valid_mask)
    return reduce_values((pred[valid] - gt[valid]).abs(), reduction)


def bad(pred, gt, threshold: float, valid_mask=None, reduction: str = "mean") -> Tensor:
    """Bad-pixel rate: percent of valid pixels with ``|pred - gt| > threshold`` (EPE sigma).

    Args:
        pred, gt: (H, W) or (B, H, W) disparities (px); threshold in the same units.
        valid_mask: optional bool mask.
        reduction: "mean" -> percent in [0, 100] (NaN if no valid pixel); "sum" -> count of bad
            pixels; "none" -> 1D bool per valid pixel.
    """
    check_reduction(reduction)
    pred, gt, valid = _prepare(pred, gt, valid_mask)
    is_bad = (pred[valid] - gt[valid]).abs() > threshold
    if reduction == "none":
        return is_bad
    if reduction == "sum":
        return is_bad.sum()
    return reduce_values(is_bad.to(gt.dtype), "mean") * 100.0


def d1_kitti(pred, gt, valid_mask=None) -> Tensor:
    """KITTI 2015 D1: percent of valid pixels with error > 3 px AND > 5 % of the GT disparity.

    Args:
        pred, gt: (H, W) or (B, H, W) disparities in px of the evaluated image.
        valid_mask: optional bool mask (KITTI: GT != 0).
    """
    pred, gt, valid = _prepare(pred, gt, valid_mask)
    err = (pred[valid] - gt[valid]).abs()
    outlier = (err > 3.0) & (err > 0.05 * gt[valid].abs())
    return reduce_values(outlier.to(gt.dtype), "mean") * 100.0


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
    check_reduction(reduction)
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
    return reduce_values(err, reduction)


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
        row[f"SEE{k}_avg"] = reduce_values(see, "mean").item()
        for s in (1, 2):
            row[f"SEE{k}_s{s}"] = (reduce_values((see > s).to(gt.dtype), "mean") * 100.0).item()
        row["n_edges"] = int(see.numel())
    err = epe(pred, gt, valid, reduction="none")
    row["EPE_avg"] = reduce_values(err, "mean").item()
    for s in (1, 2, 3):
        row[f"EPE_s{s}"] = (reduce_values((err > s).to(gt.dtype), "mean") * 100.0).item()
    if d1:
        row["D1"] = d1_kitti(pred, gt, valid).item()
    row["n_valid"] = int(err.numel())
    return row
