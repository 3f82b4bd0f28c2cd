"""Masked reductions behind :mod:`smdnets.metrics`: input checks, the fused CPU pass, counts.

The metrics never gather the valid pixels with a boolean index (10x the cost of a masked
reduction on CPU): means are ``sum(err with invalid := 0) / count(valid)`` and rates are
``count(err > D & valid) / count(valid)``. CPU tensors that need no gradient go through
zero-copy numpy views; ``epe``/``bad`` share one fused pass over cache-sized blocks
(``fused_stats``). Internal: these helpers are shared by the package's modules (metrics, the
bench's references); a user's API is :mod:`smdnets.metrics`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from smdnets.arrays import as_tensor as _tensor
from smdnets.arrays import cpu_view

__all__ = [
    "abs_error",
    "as_percent",
    "check_reduction",
    "count_above",
    "count_valid",
    "fused_stats",
    "masked_mean",
    "prepare",
    "prepare_inputs",
    "reduce_values",
    "zero_invalid",
]

_REDUCTIONS = ("mean", "none", "sum")


def prepare_inputs(pred, gt, valid_mask) -> tuple[Tensor, Tensor, Tensor | None]:
    """Checks (same shape, (H, W) or (B, H, W)) and float dtype; returns (pred, gt, mask)."""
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
    if valid_mask is not None:
        valid_mask = _tensor(valid_mask, "valid_mask").to(gt.device)
        if valid_mask.shape != gt.shape:
            raise ValueError(
                f"valid_mask must have the shape of gt {tuple(gt.shape)}, got "
                f"{tuple(valid_mask.shape)}"
            )
        valid_mask = valid_mask.bool()
    return pred, gt, valid_mask


def prepare(pred, gt, valid_mask) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`prepare_inputs`, then validity = finite GT & ``valid_mask``: (pred, gt, valid)."""
    pred, gt, valid_mask = prepare_inputs(pred, gt, valid_mask)
    g = cpu_view(gt)
    valid = torch.isfinite(gt) if g is None else torch.from_numpy(np.isfinite(g))
    if valid_mask is not None:
        valid &= valid_mask
    return pred, gt, valid


_BLOCK = 1 << 16  # pixels per block of the fused CPU pass: its temporaries stay in cache


def fused_stats(pred: Tensor, gt: Tensor, valid_mask, thresholds=(), want_sum: bool = True):
    """One blocked pass on CPU: ``(n_valid, sum |pred - gt| over valid, [count > t])``.

    Why: op-by-op, a 8.3 Mpx map streams through memory ~8 times (isfinite, subtract, abs,
    compare, and, count ...); in blocks of 2^16 pixels the temporaries stay in cache and
    pred, gt (and the mask) are read once. Once invalid errors are zeroed (needed for the
    sum), a threshold >= 0 needs no AND with the validity (0 is never above it). Each block is
    summed pairwise in the map's dtype and the block sums in float64, so the mean is as
    accurate as a float32 sum over the valid pixels (same value to ~1 ulp).

    Returns:
        None when the fast path does not apply (non-CPU, autograd, other dtype).
    """
    p, g = cpu_view(pred), cpu_view(gt)
    v = None if valid_mask is None else cpu_view(valid_mask)
    if p is None or g is None or (valid_mask is not None and v is None):
        return None
    pf, gf = p.reshape(-1), g.reshape(-1)
    vf = None if v is None else v.reshape(-1)
    n = pf.size
    m = max(1, min(_BLOCK, n))
    err, ok, tmp = np.empty(m, pf.dtype), np.empty(m, bool), np.empty(m, bool)
    thresholds = [float(t) for t in thresholds]
    zero = want_sum or len(thresholds) > 1
    n_valid, total, counts = 0, 0.0, [0] * len(thresholds)
    with np.errstate(invalid="ignore", over="ignore"):
        for s in range(0, n, m):
            k = min(n, s + m) - s
            e, o, t = err[:k], ok[:k], tmp[:k]
            np.isfinite(gf[s : s + k], out=o)
            if vf is not None:
                o &= vf[s : s + k]
            np.subtract(pf[s : s + k], gf[s : s + k], out=e)
            np.abs(e, out=e)
            n_valid += int(np.count_nonzero(o))
            if zero:  # copyto(where=) is cheap on the long valid runs of real masks
                np.copyto(e, 0, where=np.logical_not(o, out=t))
            if want_sum:
                total += float(e.sum())
            for i, thr in enumerate(thresholds):  # NaN errors are never above
                np.greater(e, thr, out=t)
                if not zero or thr < 0:
                    t &= o
                counts[i] += int(np.count_nonzero(t))
    return n_valid, total, counts


def reduce_values(values: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return values
    if reduction == "sum":
        return values.sum()
    if values.numel() == 0:  # documented rule: mean over an empty set is NaN
        return torch.tensor(float("nan"), dtype=values.dtype, device=values.device)
    return values.mean()


def check_reduction(reduction: str) -> None:
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")


def abs_error(pred: Tensor, gt: Tensor) -> Tensor:
    """Full-map ``|pred - gt|`` (a fresh tensor the caller may modify in place)."""
    p, g = cpu_view(pred), cpu_view(gt)
    if p is None or g is None:
        return (pred - gt).abs()
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf at invalid pixels
        out = np.subtract(p, g)
        np.abs(out, out=out)
    return torch.from_numpy(out)


def count_valid(mask: Tensor) -> int:
    """Number of True pixels (exact integer)."""
    m = cpu_view(mask)
    return int(np.count_nonzero(m)) if m is not None else int(torch.count_nonzero(mask))


def zero_invalid(err: Tensor, valid: Tensor) -> Tensor:
    """``err`` with invalid pixels set to 0 (in place where ``err`` is a fresh numpy map)."""
    e, v = cpu_view(err), cpu_view(valid)
    if e is None or v is None:
        return torch.where(valid, err, torch.zeros((), dtype=err.dtype, device=err.device))
    np.copyto(e, 0, where=~v)
    return err


def count_above(x: Tensor, threshold: float, valid: Tensor | None = None) -> int:
    """Number of pixels with ``x > threshold`` (and ``valid``); NaN is never above."""
    a = cpu_view(x)
    v = None if valid is None else cpu_view(valid)
    if a is None or (valid is not None and v is None):
        above = x > threshold
        return int(torch.count_nonzero(above if valid is None else above & valid))
    with np.errstate(invalid="ignore"):
        above = np.greater(a, threshold)
    if v is not None:
        above &= v
    return int(np.count_nonzero(above))


def masked_mean(total: Tensor, n: int) -> Tensor:
    """``total / n`` in total's dtype; NaN when ``n`` is 0 (the documented empty rule)."""
    if n == 0:
        return torch.full((), float("nan"), dtype=total.dtype, device=total.device)
    return total / n


def as_percent(count: int, n: int, like: Tensor) -> Tensor:
    """``100 * count / n`` as a 0-dim tensor of ``like``'s dtype/device (NaN if ``n`` is 0).

    Rounded like the previous ``bool.to(dtype).mean() * 100``: the quotient of two exactly
    representable counts, correctly rounded to the dtype, times 100 in the dtype.
    """
    q = float("nan") if n == 0 else count / n
    return torch.tensor(q, dtype=like.dtype, device=like.device) * 100.0
