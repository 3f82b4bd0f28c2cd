"""Depth discontinuities of a GT disparity map: the boundary mask and its dilation.

Used by DDA sampling (:func:`smdnets.sampling.dda_points`, which re-exports both functions) and
by the Soft Edge Error (:func:`smdnets.metrics.soft_edge_error`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from smdnets.arrays import as_mask, as_tensor, cpu_view

__all__ = [
    "boundary_mask",
    "dilate",
    "jump_maps",
    "window_or",
]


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

    Non-finite values need no separate test (see ``jump_maps``); the one difference to a
    finiteness test is that two finite values whose difference overflows the dtype (beyond
    1.7e38 in float32) are not a jump. CPU maps are processed in cache-sized row blocks of
    numpy views (no copy).
    """
    disp = as_tensor(disp, "disp")
    if disp.dim() < 2:
        raise ValueError(f"disp must be (..., H, W), got shape {tuple(disp.shape)}")
    d = disp if disp.is_floating_point() else disp.float()
    valid = as_mask(valid, d)
    a = cpu_view(d)
    v = None if valid is None else cpu_view(valid)
    if a is not None and (valid is None or v is not None):
        return torch.from_numpy(jump_maps(a, threshold, v, np))
    return jump_maps(d, threshold, valid, torch)


def jump_maps(d, threshold: float, valid, xp, *, finite: bool = False):
    """Both-sides mask of 4-connected jumps > threshold; ``xp`` is numpy or torch.

    Non-finite GT needs no separate ``isfinite`` pass (the slowest op here): a pair with an
    inf has ``|diff|`` inf (or NaN for inf - inf) and a NaN gives NaN, so ``thr < |diff| < inf``
    holds exactly for finite jumps. Only finite values whose difference overflows the dtype
    (``|d| > 1.7e38`` in float32) are not counted, unlike a finiteness test. ``finite=True``
    (the caller knows every value is finite) skips the ``< inf`` test.
    """
    if xp is np and d.ndim == 2:
        return _jumps_np2d(d, threshold, valid, finite)
    mask = xp.zeros(d.shape, dtype=bool if xp is np else torch.bool)
    if xp is not np:
        mask = mask.to(d.device)
    for axis in (-1, -2):
        n = d.shape[axis]
        if n < 2:
            continue
        hi = (Ellipsis, slice(1, None)) if axis == -1 else (Ellipsis, slice(1, None), slice(None))
        lo = (Ellipsis, slice(None, -1)) if axis == -1 else (Ellipsis, slice(None, -1), slice(None))
        if xp is np:
            with np.errstate(invalid="ignore", over="ignore"):
                diff = np.subtract(d[hi], d[lo])
                np.abs(diff, out=diff)
                jump = diff > threshold
                if not finite:
                    jump &= diff < np.inf
        else:
            diff = (d[hi] - d[lo]).abs_()
            jump = diff > threshold
            if not finite:
                jump &= diff < math.inf
        if valid is not None:
            jump &= valid[hi]
            jump &= valid[lo]
        mask[hi] |= jump
        mask[lo] |= jump
    return mask


_JUMP_ROWS = 32  # rows per block: temporaries of 32 x W stay in cache (measured 30 % faster)


def _jumps_np2d(d: np.ndarray, threshold: float, valid, finite: bool) -> np.ndarray:
    """``jump_maps`` for one numpy (H, W) map, in row blocks with reused buffers."""
    h, w = d.shape
    mask = np.zeros((h, w), bool)
    buf = np.empty((_JUMP_ROWS, w), d.dtype)
    jb = np.empty((_JUMP_ROWS, w), bool)
    tb = np.empty((_JUMP_ROWS, w), bool)

    def mark(a, b, m, out_a, out_b):  # pairs (a, b) of m rows: mark both sides of each jump
        diff = np.subtract(a, b, out=buf[:m, : a.shape[1]])
        np.abs(diff, out=diff)
        jump = np.greater(diff, threshold, out=jb[:m, : a.shape[1]])
        if not finite:
            jump &= np.less(diff, np.inf, out=tb[:m, : a.shape[1]])
        if valid is not None:
            jump &= out_a[1]
            jump &= out_b[1]
        out_a[0][...] |= jump
        out_b[0][...] |= jump

    with np.errstate(invalid="ignore", over="ignore"):
        for r0 in range(0, h, _JUMP_ROWS):
            r1 = min(h, r0 + _JUMP_ROWS)
            m = r1 - r0
            if w > 1:  # horizontal pairs (j, j + 1) of rows r0..r1
                va = None if valid is None else valid[r0:r1, 1:]
                vb = None if valid is None else valid[r0:r1, :-1]
                mark(d[r0:r1, 1:], d[r0:r1, :-1], m, (mask[r0:r1, 1:], va), (mask[r0:r1, :-1], vb))
            m2 = min(r1, h - 1) - r0  # vertical pairs (r, r + 1), r in [r0, r1), r + 1 < h
            if m2 > 0:
                va = None if valid is None else valid[r0 + 1 : r0 + 1 + m2]
                vb = None if valid is None else valid[r0 : r0 + m2]
                mark(
                    d[r0 + 1 : r0 + 1 + m2],
                    d[r0 : r0 + m2],
                    m2,
                    (mask[r0 + 1 : r0 + 1 + m2], va),
                    (mask[r0 : r0 + m2], vb),
                )
    return mask


def dilate(mask, rho: int) -> Tensor:
    """Binary dilation with a ``rho x rho`` square kernel (separable max filter).

    ``rho`` = 0 or 1 returns the mask unchanged (the paper's "rho = 0": sample exactly on the
    boundary). For odd ``rho`` the kernel is centred; for even ``rho`` it follows OpenCV's
    default anchor ``rho // 2``: output pixel ``i`` is the max over input ``i - rho//2`` to
    ``i + rho - 1 - rho//2`` (e.g. offsets -5..4 for rho = 10), in both axes.

    On CPU this is ``cv2.dilate`` (zero border; it uses OpenCV's own thread pool, see
    ``cv2.setNumThreads``), elsewhere a log-doubling of shifted ORs with the same result.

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
    m = cpu_view(mask)
    if m is not None and mask.dim() >= 2 and mask.numel() > 0:
        # OpenCV's box dilation: one SIMD pass per axis, 3-5x the log-doubling below on CPU;
        # its default anchor (rho // 2) is the documented convention; zero-padded border.
        import cv2

        kernel = np.ones((rho, rho), np.uint8)
        flat = np.ascontiguousarray(m).view(np.uint8).reshape(-1, *m.shape[-2:])
        out = np.empty_like(flat)
        for i in range(flat.shape[0]):
            cv2.dilate(flat[i], kernel, dst=out[i], borderType=cv2.BORDER_CONSTANT, borderValue=0)
        return torch.from_numpy(out.view(bool).reshape(m.shape))
    return _dilate_torch(mask, rho)


def _dilate_torch(mask: Tensor, rho: int) -> Tensor:
    """:func:`dilate` in torch ops (CUDA, or CPU where OpenCV does not apply); rho >= 2."""
    lo = rho // 2
    return window_or(window_or(mask, rho, lo, dim=-1), rho, lo, dim=-2)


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


def window_or(x: Tensor, rho: int, lo: int, dim: int) -> Tensor:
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
