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

from smdnets.arrays import as_tensor, check_2d, cpu_view, valid_map
from smdnets.boundaries import boundary_mask, dilate, jump_maps

__all__ = [
    "check_n",
    "dda_points",
    "lookup_nearest",
    "points_from_pixels",
    "random_points",
]


def _draw(region: Tensor, n: int, generator, replacement: bool, count: int | None = None) -> Tensor:
    """Draw ``n`` flat pixel indices uniformly from the True pixels of ``region`` (H, W).

    With replacement and a known ``count`` of True pixels covering >= 1/32 of the map, the draw
    is by rejection (uniform pixels of the whole map, kept where ``region`` is True): exactly
    uniform and independent like the index list below, without the ``nonzero`` pass that
    materialises every region pixel (the slowest step of DDA for the dense off-band region).
    """
    if replacement and count is not None and 32 * count >= region.numel() and count > 0:
        return _draw_rejection(region, n, generator, count)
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


def _draw_rejection(region: Tensor, n: int, generator, count: int) -> Tensor:
    """``n`` uniform draws (with replacement) from the True pixels of ``region`` by rejection."""
    flat = region.reshape(-1)
    flat_np = cpu_view(flat)
    total = flat.numel()
    gen_device = generator.device if generator is not None else region.device
    picks, got = [], 0
    while got < n:
        # 10 % + 64 extra candidates: one round almost always suffices (acceptance count/total)
        k = int((n - got) * total / count * 1.1) + 64
        cand = torch.randint(total, (k,), generator=generator, device=gen_device)
        cand = cand.to(region.device)
        if flat_np is not None:  # numpy's fancy indexing is ~3x torch's for these sizes
            c = cand.numpy()
            cand = torch.from_numpy(c[flat_np[c]])
        else:
            cand = cand[flat[cand]]
        picks.append(cand)
        got += cand.numel()
    return torch.cat(picks)[:n]


def points_from_pixels(disp: Tensor, flat: Tensor, generator) -> tuple[Tensor, Tensor]:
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
    disp = check_2d(disp)
    check_n(n)
    ok = valid_map(disp, valid)
    if not bool(ok.any()):
        raise ValueError("disp has no valid pixel (all masked, NaN or inf): nothing to sample")
    flat = _draw(ok, int(n), generator, replacement)
    return points_from_pixels(disp, flat, generator)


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

    The boundary mask (:func:`~smdnets.boundaries.boundary_mask`, 4-connected jumps >
    ``threshold``) is dilated by a ``rho x rho`` kernel (:func:`~smdnets.boundaries.dilate`).
    ``n // 2`` points are drawn from the valid pixels of that band and ``n - n // 2`` from the
    remaining valid pixels, each a pixel chosen uniformly
    (with replacement) plus a uniform sub-pixel offset. When one region is empty (no boundary,
    or the band covers every valid pixel) all ``n`` points come from the other region.
    A region covering >= 1/32 of the map is drawn by rejection (uniform map pixels kept inside
    the region), which is exactly uniform too but consumes the generator differently from an
    index-list draw: a seed fixes the points of this sampler, not of another uniform one.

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
    disp = check_2d(disp)
    check_n(n)
    if int(rho) != rho or rho < 0:
        raise ValueError(f"rho must be a non-negative integer (kernel size in px), got {rho}")
    ok = valid_map(disp, valid)
    c_ok = _count(ok)
    if c_ok == 0:
        raise ValueError("disp has no valid pixel (all masked, NaN or inf): nothing to sample")
    a = cpu_view(disp if disp.is_floating_point() else disp.float())
    if a is not None:
        # ok already excludes non-finite GT, so no inf test; no validity ands if all is valid
        v = None if c_ok == ok.numel() else ok.numpy()
        edges = torch.from_numpy(jump_maps(a, threshold, v, np, finite=True))
    else:
        edges = boundary_mask(disp, threshold, ok)
    band = dilate(edges, rho)
    band &= ok
    rest = ok & ~band
    # counts decide the split and the draw method (one cheap pass each, no index lists)
    c_band = _count(band)
    c_rest = c_ok - c_band  # band is a subset of ok
    n = int(n)
    n_band = n // 2
    if c_band == 0:
        n_band = 0
    elif c_rest == 0:
        n_band = n
    parts = []
    if n_band > 0:
        parts.append(_draw(band, n_band, generator, replacement, c_band))
    if n - n_band > 0:
        parts.append(_draw(rest, n - n_band, generator, replacement, c_rest))
    return points_from_pixels(disp, torch.cat(parts), generator)


def lookup_nearest(disp, coords) -> Tensor:
    """GT value at continuous points by nearest lookup: the pixel ``(floor(y), floor(x))``.

    Args:
        disp: (H, W) map, or (B, H, W) with ``coords`` (B, N, 2).
        coords: (..., 2) (x, y) in pixels of disp's grid, inside ``[0, W] x [0, H]``; the far
            edge ``x = W`` (``y = H``) maps to the last pixel.

    Returns:
        values of shape ``coords.shape[:-1]``, dtype of ``disp``.
    """
    disp = as_tensor(disp, "disp")
    coords = as_tensor(coords, "coords").to(disp.device)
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


def _count(mask: Tensor) -> int:
    """Number of True entries (numpy's count on CPU: ~4x torch's at one thread)."""
    m = cpu_view(mask)
    return int(np.count_nonzero(m)) if m is not None else int(torch.count_nonzero(mask))


def check_n(n) -> None:
    if int(n) != n or n <= 0:
        raise ValueError(f"n (number of points) must be a positive integer, got {n}")
