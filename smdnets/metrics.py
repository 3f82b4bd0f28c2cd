"""Disparity metrics of the paper: EPE, bad-pixel rates, Soft Edge Error (SEE_k), KITTI D1.

Style follows kornia's ``metrics/disparity.py``: explicit ``valid_mask`` and ``reduction``.
All functions accept torch tensors or numpy arrays of shape (H, W) or (B, H, W), prediction and
GT in the same disparity units (this package: pixels of the network input). For a batch, the
"mean"/"sum" reductions pool all valid pixels of the batch; the paper's protocol (per-image
averages, then the mean over images) is :func:`paper_metrics` per image + :func:`aggregate`.

Validity: a pixel counts where ``valid_mask`` is True (if given) and the GT is finite; NaN/inf
GT is invalid, never propagated. A NaN *prediction* at a valid pixel is a model bug and is
propagated (the mean becomes NaN).

Empty sets (documented rule): a "mean" over no pixel is NaN, a "sum" is 0 and "none" is an
empty tensor. :func:`paper_metrics` reports ``n_valid`` and ``n_edges`` beside the NaNs and
:func:`aggregate` uses nan-means and counts the images that had no valid pixel / no edge.

Speed and gradients: reductions are masked (no gather of the valid pixels); CPU tensors that
need no gradient are processed through zero-copy numpy views,
``epe``/``bad``/:func:`epe_and_bad` in one fused pass over cache-sized blocks. A ``pred`` that
requires grad (and CUDA tensors) takes an equivalent torch path, so ``epe`` and
``soft_edge_error`` stay differentiable w.r.t. ``pred``; ``bad``, ``d1_kitti`` and
:func:`paper_metrics` are counts / floats, as before. On the fused path each block is summed
pairwise and the block sums in float64: values agree with the previous float32 gather-means to
about one float32 ulp (3e-8 px for EPE on a 3840x2160 map), counts and SEE values exactly.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from smdnets.arrays import as_tensor as _tensor  # one numpy/tensor conversion
from smdnets.arrays import cpu_view
from smdnets.boundaries import jump_maps
from smdnets.masked import (  # noqa: F401  (the masked reductions the metrics share)
    abs_error,
    as_percent,
    check_reduction,
    count_above,
    count_valid,
    fused_stats,
    masked_mean,
    prepare,
    prepare_inputs,
    reduce_values,
    zero_invalid,
)

__all__ = ["epe", "bad", "epe_and_bad", "soft_edge_error", "d1_kitti", "paper_metrics", "aggregate"]


# Implementation notes (why the code looks the way it does):
# - no boolean gathers: ``x[valid]`` costs 10x a masked reduction over the same map (torch's
#   CPU boolean indexing: 0.14 s for 8.3 Mpx), so means are ``sum(err with invalid := 0) /
#   count(valid)`` and rates are ``count(err > D & valid) / count(valid)``; only
#   ``reduction="none"`` gathers, because it returns the valid pixels themselves;
# - CPU tensors that autograd does not track go through zero-copy numpy views
#   (``arrays.cpu_view``): numpy's isfinite/compare/count loops are 3-9x faster than
#   torch's at one thread. CUDA tensors and a ``pred`` that requires grad stay in torch, so
#   ``epe`` / ``soft_edge_error`` keep their gradients there;
# - the float32 sum over the zero-filled error map is pairwise (numpy) or cascaded (torch),
#   as accurate as the previous mean over the gathered values (same result to ~1 ulp).


def epe(pred, gt, valid_mask=None, reduction: str = "mean") -> Tensor:
    """End-point error: mean ``|pred - gt|`` over valid pixels (paper, "EPE Avg").

    ``EPE = (1 / |V|) sum_{p in V} |pred(p) - gt(p)|`` with V the valid pixels, computed as a
    masked reduction over the full map (no gather of the valid pixels).

    Args:
        pred, gt: (H, W) or (B, H, W) disparities, same units (px).
        valid_mask: optional bool mask of the same shape (NaN/inf GT is invalid anyway).
        reduction: "mean" (NaN if no valid pixel), "sum", or "none" (1D errors of the valid
            pixels in row-major, batch-major order).

    Returns:
        0-dim tensor (px) for "mean"/"sum", 1D tensor for "none"; differentiable w.r.t.
        ``pred`` when it requires grad (torch path).
    """
    check_reduction(reduction)
    if reduction != "none":
        pred, gt, mask = prepare_inputs(pred, gt, valid_mask)
        stats = fused_stats(pred, gt, mask)
        if stats is not None:
            n_valid, total, _ = stats
            if reduction == "sum":
                return torch.tensor(total, dtype=gt.dtype)
            return torch.tensor(total / n_valid if n_valid else math.nan, dtype=gt.dtype)
    pred, gt, valid = prepare(pred, gt, valid_mask)
    err = abs_error(pred, gt)
    if reduction == "none":
        return err[valid]
    total = zero_invalid(err, valid).sum()
    return total if reduction == "sum" else masked_mean(total, count_valid(valid))


def bad(pred, gt, threshold: float, valid_mask=None, reduction: str = "mean") -> Tensor:
    """Bad-pixel rate: percent of valid pixels with ``|pred - gt| > threshold`` (EPE sigma).

    ``bad_D = 100 |{p in V : |pred(p) - gt(p)| > D}| / |V|`` (paper: EPE sigma(D)), by
    counting over the full map (no gather). A NaN prediction is never "bad".

    Args:
        pred, gt: (H, W) or (B, H, W) disparities (px); threshold in the same units.
        valid_mask: optional bool mask.
        reduction: "mean" -> percent in [0, 100] (NaN if no valid pixel); "sum" -> count of bad
            pixels; "none" -> 1D bool per valid pixel.

    Returns:
        0-dim tensor (percent, or int64 count for "sum"), or 1D bool for "none".
    """
    check_reduction(reduction)
    if reduction != "none":
        pred, gt, mask = prepare_inputs(pred, gt, valid_mask)
        stats = fused_stats(pred, gt, mask, (threshold,), want_sum=False)
        if stats is not None:
            n_valid, _, (count,) = stats
            if reduction == "sum":
                return torch.tensor(count)
            return as_percent(count, n_valid, gt)
    pred, gt, valid = prepare(pred, gt, valid_mask)
    err = abs_error(pred, gt)
    if reduction == "none":
        return err[valid] > threshold
    count = count_above(err, threshold, valid)
    if reduction == "sum":
        return torch.tensor(count, device=gt.device)
    return as_percent(count, count_valid(valid), gt)


def epe_and_bad(pred, gt, thresholds=(1.0, 2.0, 3.0), valid_mask=None) -> tuple[Tensor, Tensor]:
    """EPE and the bad-pixel rates at several thresholds in one pass (the paper's EPE columns).

    The same values as ``epe(pred, gt, valid_mask)`` and ``bad(pred, gt, D, valid_mask)`` for
    each D (paper: EPE Avg, sigma(1), sigma(2), sigma(3)), with the error map streamed once
    instead of once per call: on a 3840x2160 CPU map this costs about what one ``epe`` does.

    Args:
        pred, gt: (H, W) or (B, H, W) disparities (px); a batch pools all valid pixels.
        thresholds: D values (px) of the bad-pixel rates, in the order returned.
        valid_mask: optional bool mask of the same shape (NaN/inf GT is invalid anyway).

    Returns:
        ``(epe, bad)``: 0-dim EPE (px; NaN if no valid pixel) and a (len(thresholds),) tensor
        of percents in [0, 100]. Not differentiable (use :func:`epe` for a loss).
    """
    thresholds = tuple(float(t) for t in thresholds)
    if not thresholds:
        raise ValueError("thresholds must hold at least one D (px), e.g. (1.0, 2.0, 3.0)")
    pred, gt, mask = prepare_inputs(pred, gt, valid_mask)
    stats = fused_stats(pred.detach(), gt, mask, thresholds)
    if stats is not None:
        n_valid, total, counts = stats
        mean = torch.tensor(total / n_valid if n_valid else math.nan, dtype=gt.dtype)
        return mean, torch.stack([as_percent(c, n_valid, gt) for c in counts])
    pred, gt, valid = prepare(pred.detach(), gt, mask)
    err = zero_invalid(abs_error(pred, gt), valid)
    n_valid = count_valid(valid)
    rates = [as_percent(count_above(err, t, valid), n_valid, gt) for t in thresholds]
    return masked_mean(err.sum(), n_valid), torch.stack(rates)


def d1_kitti(pred, gt, valid_mask=None) -> Tensor:
    """KITTI 2015 D1: percent of valid pixels with error > 3 px AND > 5 % of the GT disparity.

    ``D1 = 100 |{p in V : e(p) > 3 and e(p) > 0.05 |gt(p)|}| / |V|``, ``e = |pred - gt|``.

    Args:
        pred, gt: (H, W) or (B, H, W) disparities in px of the evaluated image.
        valid_mask: optional bool mask (KITTI: GT != 0).
    """
    pred, gt, valid = prepare(pred, gt, valid_mask)
    return _d1(abs_error(pred, gt), gt, valid)


def _d1(err: Tensor, gt: Tensor, valid: Tensor) -> Tensor:
    e, g, v = cpu_view(err), cpu_view(gt), cpu_view(valid)
    if e is None or g is None or v is None:
        out = (err > 3.0) & (err > 0.05 * gt.abs()) & valid
        return as_percent(int(torch.count_nonzero(out)), count_valid(valid), gt)
    with np.errstate(invalid="ignore", over="ignore"):
        rel = np.abs(g) * g.dtype.type(0.05)  # 0.05 in the map's dtype, as torch computed it
        out = np.greater(e, rel)
        out &= e > 3.0
    out &= v
    return as_percent(int(np.count_nonzero(out)), int(np.count_nonzero(v)), gt)


def _edge_mask(gt: Tensor, valid: Tensor, edges, threshold: float) -> Tensor:
    """Edge pixels: given ``edges`` (checked) or GT jumps > threshold between valid pixels."""
    if edges is None:
        g, v = cpu_view(gt), cpu_view(valid)
        if g is not None and v is not None:
            return torch.from_numpy(jump_maps(g, threshold, v, np))
        return jump_maps(gt, threshold, valid, torch)
    edges = _tensor(edges, "edges").to(gt.device)
    if edges.shape != gt.shape:
        raise ValueError(
            f"edges must have the shape of gt {tuple(gt.shape)}, got {tuple(edges.shape)}"
        )
    return edges.bool()


def _see_minima(pred, gt, valid, sel, ks, require_valid_center=True) -> dict[int, Tensor]:
    """Per-edge-pixel SEE_k for every k in ``ks`` in ONE sweep of window offsets.

    Offsets are visited ring by ring (Chebyshev radius 0, 1, 2 ...), so the 5x5 minimum
    reuses the 3x3 one: ``min_{5x5} = min(min_{3x3}, min over the 16 ring pixels)``. Only the
    E selected pixels are touched (E << H W), reading the neighbours of each directly from
    ``gt`` and ``valid`` with a bounds test, so no padded copy of the map is made.

    Returns:
        k -> 1D errors (row-major, batch-major order of ``sel``); with
        ``require_valid_center=False`` the pixels with no valid GT in their k x k window are
        dropped (per k).
    """
    h, w = gt.shape[-2:]
    rmax = max(ks) // 2
    sv, gv, vv, pv = (cpu_view(t) for t in (sel, gt, valid, pred))
    use_np = all(x is not None for x in (sv, gv, vv, pv))
    xp = np if use_np else torch
    if use_np:
        idx = np.flatnonzero(sv)
        g_flat, v_flat = gv.reshape(-1), vv.reshape(-1)
        p_val = pv.reshape(-1)[idx]
        inf = np.asarray(np.inf, dtype=g_flat.dtype)
    else:
        idx = sel.reshape(-1).nonzero().squeeze(1)
        g_flat, v_flat = gt.reshape(-1), valid.reshape(-1)
        p_val = pred.reshape(-1)[idx]
        inf = torch.tensor(math.inf, dtype=gt.dtype, device=gt.device)
    row, col = (idx // w) % h, idx % w
    last = g_flat.shape[0] - 1
    err = xp.full_like(p_val, math.inf)
    seen = xp.zeros_like(p_val, dtype=bool if use_np else torch.bool)
    out: dict[int, Tensor] = {}
    row_ok = {dy: (row + dy >= 0) & (row + dy < h) for dy in range(-rmax, rmax + 1)}
    col_ok = {dx: (col + dx >= 0) & (col + dx < w) for dx in range(-rmax, rmax + 1)}
    for r in range(rmax + 1):
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if max(abs(dy), abs(dx)) != r:
                    continue  # inner offsets were done for the smaller window
                q = idx + (dy * w + dx)
                q = q.clip(0, last) if use_np else q.clamp(0, last)  # bounds tested below
                ok = row_ok[dy] & col_ok[dx] & v_flat[q]
                q_val = xp.where(ok, g_flat[q], inf)
                with np.errstate(invalid="ignore"):
                    err = xp.minimum(err, abs(q_val - p_val))  # minimum propagates NaN preds
                if not require_valid_center:
                    seen = seen | ok
        if 2 * r + 1 in ks:
            e = err if require_valid_center else err[seen]
            out[2 * r + 1] = torch.from_numpy(np.ascontiguousarray(e)) if use_np else e
    return out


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

    Memory and cost: one pass over the map for the edge mask, then k^2 gathers of the E edge
    pixels only (no padded copy), so a 3840x2160 map needs no row chunking.
    """
    check_reduction(reduction)
    if int(k) != k or k < 1 or k % 2 == 0:
        raise ValueError(f"k must be an odd positive window size (3 or 5 in the paper), got {k}")
    k = int(k)
    pred, gt, valid = prepare(pred, gt, valid_mask)
    sel = _edge_mask(gt, valid, edges, threshold)
    if require_valid_center:
        sel = sel & valid
    err = _see_minima(pred, gt, valid, sel, (k,), require_valid_center)[k]
    return reduce_values(err, reduction)


def paper_metrics(pred, gt, valid_mask=None, edges=None, *, threshold: float = 1.0, d1=False):
    """The paper's row for one image: SEE3/SEE5 (Avg, sigma(1), sigma(2)), EPE (Avg, sigma(1-3)).

    sigma(D) is the percent of edge pixels (SEE) or valid pixels (EPE) with error > D px. Also
    returns ``n_valid`` and ``n_edges``; SEE values are NaN when the image has no edge pixel and
    all values are NaN when it has no valid pixel (documented rule, see module docstring).

    Work is shared: the absolute error map, the validity and edge masks are computed once per
    image, and the 5x5 SEE minima extend the 3x3 ones (one sweep of window offsets).

    Args:
        pred, gt: (H, W) disparities (px); (B, H, W) returns a list of B rows.
        valid_mask: optional bool mask of valid GT.
        edges: optional bool edge mask (e.g. KITTI instance boundaries) for SEE.
        threshold: GT jump defining edges when ``edges`` is None.
        d1: also report KITTI ``D1`` (percent).

    Returns:
        dict of floats (or a list of dicts for a batch).
    """
    pred, gt, valid = prepare(pred, gt, valid_mask)
    if gt.dim() == 3:
        e = None if edges is None else _tensor(edges, "edges")
        return [
            paper_metrics(
                pred[i], gt[i], valid[i], None if e is None else e[i], threshold=threshold, d1=d1
            )
            for i in range(gt.shape[0])
        ]
    row: dict[str, float] = {}
    sel = _edge_mask(gt, valid, edges, threshold) & valid
    see = _see_minima(pred, gt, valid, sel, (3, 5))
    for k in (3, 5):
        row[f"SEE{k}_avg"] = reduce_values(see[k], "mean").item()
        n_e = int(see[k].numel())
        for s in (1, 2):
            row[f"SEE{k}_s{s}"] = as_percent(count_above(see[k], s), n_e, gt).item()
        row["n_edges"] = n_e
    mean, rates = epe_and_bad(pred, gt, (1.0, 2.0, 3.0), valid)
    row["EPE_avg"] = mean.item()
    for s, rate in zip((1, 2, 3), rates.tolist()):
        row[f"EPE_s{s}"] = rate
    if d1:
        row["D1"] = _d1(abs_error(pred, gt), gt, valid).item()
    row["n_valid"] = count_valid(valid)
    return row


def aggregate(rows: list[dict]) -> dict:
    """Mean over images of per-image rows (the paper's protocol), NaN-aware.

    Metric keys are averaged with a nan-mean over the images where they are defined (NaN if
    none); count keys (``n_*``) are summed. Non-numeric entries (e.g. ``name``) are skipped.
    Adds ``n_images``, ``n_images_no_edges`` (rows with NaN ``SEE3_avg``) and
    ``n_images_no_valid`` (rows with NaN ``EPE_avg``) so that skipped images are visible.
    """
    rows = list(rows)
    out: dict[str, float] = {}
    keys: list[str] = []
    for row in rows:
        keys += [k for k, v in row.items() if k not in keys and _is_number(v)]
    for key in keys:
        vals = np.array([float(r[key]) for r in rows if key in r and _is_number(r[key])])
        if key.startswith("n_"):
            out[key] = int(vals.sum())
        else:
            finite = vals[~np.isnan(vals)]
            out[key] = float(finite.mean()) if finite.size else float("nan")
    out["n_images"] = len(rows)
    for key, name in (("SEE3_avg", "n_images_no_edges"), ("EPE_avg", "n_images_no_valid")):
        out[name] = sum(1 for r in rows if key in r and math.isnan(float(r[key])))
    return out


def _is_number(v) -> bool:
    if isinstance(v, Tensor):
        return v.numel() == 1
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
