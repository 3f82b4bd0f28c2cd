"""Post-processing baselines of the paper's Table 4: soft-argmin, SM and BF.

- :func:`soft_argmin`: the expected disparity of a cost volume (PSMNet/HSMNet regression).
- :func:`single_modal`: "SM" of Chen et al. 2019 ("Over-smoothing issue"), the mean inside the
  dominant mode of the disparity distribution, which removes the bleeding of soft-argmin across
  depth edges.
- :func:`weighted_median`: "BF", the joint (guided) weighted median filter of Ma et al. 2013
  ("Constant time weighted median filtering for stereo matching and beyond"), label-slice form.

Disparity bins are integer indices 0..D-1 of the cost volume; at the input resolution one bin is
one pixel of disparity.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["soft_argmin", "single_modal", "weighted_median"]


def _bin_index(n: int, like: Tensor) -> Tensor:
    return torch.arange(n, device=like.device, dtype=like.dtype)


def _check_logits(logits, dim: int, where: str) -> None:
    """Clear errors for non-tensor / non-float logits and an empty bin axis."""
    if not isinstance(logits, Tensor):
        raise TypeError(f"{where}: logits must be a torch.Tensor, got {type(logits).__name__}")
    if not logits.is_floating_point():
        raise TypeError(
            f"{where}: logits must be floating point (scores over disparity bins), got "
            f"{logits.dtype}; convert with .float()"
        )
    if logits.dim() == 0 or logits.shape[dim] == 0:
        raise ValueError(
            f"{where}: logits need a non-empty bin axis dim={dim}, got shape {tuple(logits.shape)}"
        )


def soft_argmin(logits: Tensor, dim: int = 1) -> Tensor:
    """Expected bin index under ``softmax(logits)`` (PSMNet's disparity regression).

    Args:
        logits: (B, D, H, W) (or any shape) scores over integer disparity bins 0..D-1 along
            ``dim``; higher = more likely (pass negated costs for a cost volume).
        dim: the bin axis.

    Returns:
        disparity in bins (= px at the cost-volume resolution), ``logits`` shape without ``dim``.
    """
    _check_logits(logits, dim, "soft_argmin")
    x = logits.movedim(dim, -1)
    p = torch.softmax(x, dim=-1)
    return (p * _bin_index(x.shape[-1], x)).sum(-1)


def single_modal(logits: Tensor, dim: int = 1) -> Tensor:
    """Single-modal weighted average "SM" (Chen et al. 2019).

    From the arg-max bin m, walk left while the probability does not increase and stop at the
    first bin ``lo`` with ``p[lo - 1] > p[lo]`` (or bin 0); likewise to the right up to ``hi``
    with ``p[hi + 1] > p[hi]`` (or bin D-1). These nearest local minima are included in the
    window; probabilities inside ``[lo, hi]`` are renormalised and their mean returned.
    Plateaus (a flat top, e.g. two equal bins around a half-integer mode, or a flat valley) are
    walked through, only a rise stops the walk. For a unimodal distribution the window is every
    bin and SM equals :func:`soft_argmin`. Vectorized: masked max/min reductions over bins.

    Args:
        logits: scores over integer disparity bins along ``dim`` (e.g. (B, D, H, W)).
        dim: the bin axis.

    Returns:
        disparity in bins, ``logits`` shape without ``dim``.
    """
    _check_logits(logits, dim, "single_modal")
    x = logits.movedim(dim, -1)
    n = x.shape[-1]
    p = torch.softmax(x, dim=-1)
    m = p.argmax(dim=-1, keepdim=True)
    ar = torch.arange(n, device=x.device)
    true = torch.ones_like(p[..., :1], dtype=torch.bool)
    # stop_left[i]: walking left, i is the last bin (p rises at i - 1); stop_right symmetric
    stop_left = torch.cat([true, p[..., :-1] > p[..., 1:]], dim=-1)
    stop_right = torch.cat([p[..., 1:] > p[..., :-1], true], dim=-1)
    lo = torch.where(stop_left & (ar <= m), ar, -1).amax(dim=-1, keepdim=True)
    hi = torch.where(stop_right & (ar >= m), ar, n).amin(dim=-1, keepdim=True)
    w = torch.where((ar >= lo) & (ar <= hi), p, 0.0)
    return (w * _bin_index(n, x)).sum(-1) / w.sum(-1)


def _as_guide(guide: Tensor, h: int, w: int) -> Tensor:
    if guide.dim() == 2:
        guide = guide.unsqueeze(0)
    if guide.dim() != 3 or guide.shape[-2:] != (h, w):
        raise ValueError(
            f"guide must be (C, H, W) or (H, W) with H, W = {(h, w)} (the disparity size), "
            f"got {tuple(guide.shape)}"
        )
    return guide


def weighted_median(
    disp: Tensor,
    guide: Tensor,
    radius: int = 9,
    sigma_space: float = 9.0,
    sigma_color: float = 0.1,
    num_labels: int | None = None,
    *,
    valid: Tensor | None = None,
    max_labels: int = 4096,
    chunk_elements: int = 2**24,
) -> Tensor:
    """Joint weighted median filter "BF" (Ma et al. 2013, label-slice form).

    For each pixel p and window pixel q in the (2r+1)^2 window (inside the image, valid),
    ``w(p, q) = exp(-|p - q|^2 / (2 sigma_space^2)) * exp(-||I(p) - I(q)||^2 / (2 sigma_color^2))``
    with I the guide image. For each label l, ``C_l(p) = sum_q w(p, q) [d(q) <= l]`` is the joint
    bilateral filter of the label slice ``[d <= l]``; the output is the smallest label with
    ``C_l(p) >= C_max(p) / 2``. All slices are computed at once: for each of the (2r+1)^2
    window offsets, every pixel adds its weight to the bin of its neighbour's label
    (``index_add_`` on shifted views), and a cumulative sum over labels gives every C_l. This is
    the exact label-slice result, not an approximation. Work is chunked over rows so that about
    ``chunk_elements`` histogram entries (labels x pixels) are alive.

    Tie rule: with uniform weights (``sigma_space = sigma_color = inf``) the output is the
    lower median of the window, i.e. ``numpy.median`` for odd windows fully inside the image.

    Args:
        disp: (H, W) disparity (px).
        guide: (C, H, W) or (H, W) guide image, float in [0, 1] (``sigma_color`` in its units).
        radius: window radius r in px (window (2r+1)^2).
        sigma_space: spatial Gaussian sigma in px (``math.inf`` = box).
        sigma_color: range sigma in guide units (``math.inf`` = no colour weighting).
        num_labels: None -> the labels are the distinct values of ``disp`` (exact median; at most
            ``max_labels`` of them, else pass num_labels); an int L -> L evenly spaced labels
            from min to max of the valid disparities, each disparity rounded to the nearest.
        valid: optional (H, W) bool; invalid (or NaN/inf) pixels get zero weight. A pixel with
            no valid pixel in its window returns NaN.

    Returns:
        (H, W) filtered disparity (label values), dtype of ``disp``.
    """
    if disp.dim() != 2:
        raise ValueError(f"disp must be an (H, W) map, got shape {tuple(disp.shape)}")
    if int(radius) != radius or radius < 0:
        raise ValueError(f"radius must be a non-negative integer, got {radius}")
    if not (sigma_space > 0 and sigma_color > 0):
        raise ValueError(
            f"sigma_space and sigma_color must be > 0 (math.inf for uniform weights), got "
            f"{sigma_space} and {sigma_color}"
        )
    h, w = disp.shape
    guide = _as_guide(guide, h, w).to(device=disp.device, dtype=torch.float32)
    ok = torch.isfinite(disp) if valid is None else torch.isfinite(disp) & valid.bool()
    if not bool(ok.any()):
        raise ValueError("disp has no valid pixel: nothing to filter")
    labels, index = _median_labels(disp, ok, num_labels, max_labels)
    n_labels = labels.numel()
    # label index per pixel; invalid/out-of-image -> trash bin n_labels (dropped afterwards)
    index = torch.where(ok, index, n_labels).to(torch.float32)
    r = int(radius)
    idx_pad = F.pad(index[None, None], (r, r, r, r), value=float(n_labels))[0, 0].long()
    g_pad = F.pad(guide[None], (r, r, r, r))[0]
    uniform_color = math.isinf(sigma_color)
    out = torch.empty((h, w), dtype=disp.dtype, device=disp.device)
    # live elements per output pixel: histogram + cumulative sum over labels, a few temporaries
    rows = max(1, chunk_elements // (w * (2 * (n_labels + 1) + 4 * guide.shape[0] + 8)))
    for y0 in range(0, h, rows):
        y1 = min(h, y0 + rows)
        hist = _label_histogram(
            idx_pad,
            g_pad,
            guide[:, y0:y1],
            y0,
            r,
            n_labels,
            sigma_space,
            None if uniform_color else sigma_color,
        )
        p = (y1 - y0) * w
        cum = hist.view(n_labels + 1, p)[:n_labels].cumsum(dim=0)  # C_l(p) for every label l
        total = cum[-1]
        med = (cum < 0.5 * total).sum(dim=0).clamp_(max=n_labels - 1)
        res = torch.where(total > 0, labels[med].to(disp.dtype), math.nan)
        out[y0:y1] = res.reshape(y1 - y0, w)
    return out


def _median_labels(disp: Tensor, ok: Tensor, num_labels: int | None, max_labels: int):
    """(labels (L,), label index per pixel (H, W) long) of :func:`weighted_median`: the distinct
    valid values (exact), or ``num_labels`` evenly spaced ones with rounding."""
    values = disp[ok]
    if num_labels is None:
        labels = torch.unique(values)
        if labels.numel() > max_labels:
            raise ValueError(
                f"disp has {labels.numel()} distinct values (> max_labels={max_labels}); pass "
                "num_labels (e.g. 4 * disparity range for 1/4 px labels) to quantise"
            )
        return labels, torch.bucketize(disp.clamp(labels[0], labels[-1]).nan_to_num(0), labels)
    if int(num_labels) != num_labels or num_labels < 1:
        raise ValueError(f"num_labels must be a positive integer, got {num_labels}")
    lo, hi = values.min(), values.max()
    labels = torch.linspace(float(lo), float(hi), int(num_labels), device=disp.device)
    step = (hi - lo) / max(int(num_labels) - 1, 1)
    scaled = (disp - lo) / step if float(step) > 0 else torch.zeros_like(disp)
    return labels, scaled.nan_to_num(0).round().clamp(0, int(num_labels) - 1).long()


def _label_histogram(idx_pad, g_pad, g_p, y0, r, n_labels, sigma_space, sigma_color) -> Tensor:
    """``hist[l * P + p] = sum_q w(p, q) [label(q) = l]`` for the rows ``y0 ..`` of ``g_p``.

    Accumulated one window offset at a time (shifted views of the padded label index and guide:
    no (K, P) unfold buffer); row ``n_labels`` collects invalid pixels. ``sigma_color`` None:
    no colour weighting.
    """
    y1, w = y0 + g_p.shape[1], g_p.shape[2]
    p = (y1 - y0) * w
    device = g_p.device
    hist = torch.zeros((n_labels + 1) * p, dtype=torch.float32, device=device)
    pix = torch.arange(p, device=device)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ys, xs = slice(y0 + r + dy, y1 + r + dy), slice(r + dx, r + dx + w)
            wgt = math.exp(-(dy * dy + dx * dx) / (2.0 * sigma_space**2))
            if sigma_color is None:
                wq = torch.full((p,), wgt, device=device)
            else:
                color = ((g_pad[:, ys, xs] - g_p) ** 2).sum(0).reshape(-1)
                wq = torch.exp(color * (-0.5 / sigma_color**2)).mul_(wgt)
            hist.index_add_(0, idx_pad[ys, xs].reshape(-1) * p + pix, wq)
    return hist
