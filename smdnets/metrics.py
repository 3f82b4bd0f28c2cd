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
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from smdnets.sampling import _as_tensor as _tensor  # one numpy/tensor conversion
from smdnets.sampling import boundary_mask

__all__ = ["epe", "bad", "soft_edge_error", "d1_kitti", "paper_metrics", "aggregate"]

_REDUCTIONS = ("mean", "none", "sum")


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
