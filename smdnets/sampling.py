"""Training-point sampling: boundary masks, random and DDA sampling, nearest GT lookup.

SMD-Nets supervises the head at N continuous points per crop (N = 50,000 in the paper). This
module draws those points from a ground-truth disparity map.

Coordinate convention (shared with :mod:`smdnets.query`): a point is ``(x, y)`` in pixels of the
map's own grid; pixel (row i, col j) covers ``[j, j+1) x [i, i+1)``. A sampled point is a pixel
index plus a uniform sub-pixel offset in ``[0, 1)``, and its GT value is read by *nearest* lookup,
i.e. the value of the pixel the point falls in (``floor``). The paper writes the image domain as
``[0, W-1]``; the half-open pixel convention used here makes multi-resolution alignment exact.

Invalid GT (``valid`` False, NaN or +-inf) is never sampled.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["boundary_mask", "dilate", "random_points", "dda_points", "lookup_nearest"]


def _as_tensor(x, name: str) -> Tensor:
    """Convert a numpy array (or tensor) to a tensor without copying where possible."""
    if isinstance(x, Tensor):
        return x
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.array(x, copy=not x.flags.writeable))
    raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}")


def isfinite(x: Tensor) -> Tensor:
    """``torch.isfinite(x)``; for CPU tensors without autograd through numpy, whose vectorised
    ``isfinite`` is ~20x faster on CPU (0.01 vs 0.2 ms for a 256x512 map, one thread)."""
    if x.device.type == "cpu" and not x.requires_grad and x.dtype in _NUMPY_FLOATS:
        return torch.from_numpy(np.isfinite(x.numpy()))
    return torch.isfinite(x)


_NUMPY_FLOATS = (torch.float32, torch.float64, torch.float16)


def _valid_map(disp: Tensor, valid, name: str = "disp") -> Tensor:
    """Validity = finite GT AND the optional ``valid`` mask (same shape, bool)."""
    if not disp.is_floating_point():
        disp = disp.float()
    ok = isfinite(disp)
    if valid is not None:
        valid = _as_tensor(valid, "valid").to(device=disp.device)
        if valid.shape != disp.shape:
            raise ValueError(
                f"valid must have the same shape as {name}, got {tuple(valid.shape)} "
                f"and {tuple(disp.shape)}"
            )
        ok = ok & valid.bool()
    return ok


def _check_2d(disp, name: str = "disp") -> Tensor:
    disp = _as_tensor(disp, name)
    if disp.dim() != 2:
        raise ValueError(f"{name} must be a single (H, W) map, got shape {tuple(disp.shape)}")
    return disp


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


def random_points(
    disp, n: int, valid=None, generator: torch.Generator | None = None, *, replacement=True
) -> tuple[Tensor, Tensor]:
    """Uniform random training points over the valid GT pixels (the paper's "random" sampling).

    Each point is a valid pixel chosen uniformly (with replacement by default) plus a uniform
    sub-pixel offset in [0, 1)^2, so points cover the valid area uniformly.

    Args:
        disp: (H, W) GT disparity (tensor or numpy), any units.
        n: number of points, > 0.
        valid: optional (H, W) bool mask; NaN/inf in ``disp`` are invalid too.
        generator: optional ``torch.Generator`` for reproducibility (its device is used).
        replacement: if False, pixels are distinct and ``n`` > number of valid pixels raises.

    Returns:
        coords (n, 2) float32 (x, y) in pixels of disp's grid, values (n,) = GT at the points
        (nearest: the pixel each point falls in), dtype of ``disp``.
    """
    disp = _check_2d(disp)
    _check_n(n)
    ok = _valid_map(disp, valid)
    if not bool(ok.any()):
        raise ValueError("disp has no valid pixel (all masked, NaN or inf): nothing to sample")
    flat = _draw(ok, int(n), generator, replacement)
    return _points_from_pixels(disp, flat, generator)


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


def lookup_nearest(disp, coords) -> Tensor:
    """GT value at continuous points by nearest lookup: the pixel ``(floor(y), floor(x))``.

    Args:
        disp: (H, W) map, or (B, H, W) with ``coords`` (B, N, 2).
        coords: (..., 2) (x, y) in pixels of disp's grid, inside ``[0, W] x [0, H]``; the far
            edge ``x = W`` (``y = H``) maps to the last pixel.

    Returns:
        values of shape ``coords.shape[:-1]``, dtype of ``disp``.
    """
    disp = _as_tensor(disp, "disp")
    coords = _as_tensor(coords, "coords").to(disp.device)
    if coords.shape[-1] != 2:
        raise ValueError(f"coords must be (..., 2) (x, y), got shape {tuple(coords.shape)}")
    if disp.dim() not in (2, 3):
        raise ValueError(f"disp must be (H, W) or (B, H, W), got shape {tuple(disp.shape)}")
    h, w = disp.shape[-2:]
    x, y = coords[..., 0], coords[..., 1]
    inside = (x >= 0) & (x <= w) & (y >= 0) & (y <= h)
    if not bool(inside.all()):
        bad = coords[~inside][0].tolist()
        raise ValueError(
            f"coords must lie inside the map [0, {w}] x [0, {h}] (x, y) px, e.g. got {bad}"
        )
    col = x.floor().long().clamp_(max=w - 1)
    row = y.floor().long().clamp_(max=h - 1)
    if disp.dim() == 2:
        return disp[row, col]
    if coords.dim() != 3 or coords.shape[0] != disp.shape[0]:
        raise ValueError(
            f"for disp (B, H, W) coords must be (B, N, 2), got {tuple(coords.shape)} "
            f"for disp {tuple(disp.shape)}"
        )
    return disp.reshape(disp.shape[0], -1).gather(1, row * w + col)


def _check_n(n) -> None:
    if int(n) != n or n <= 0:
        raise ValueError(f"n (number of points) must be a positive integer, got {n}")
