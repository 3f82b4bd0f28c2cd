"""Disparity to depth to 3D points, PLY export, and a flying-pixel count (Figs. 1 and 7).

A rectified stereo pair with focal length ``f`` (px) and baseline ``B`` maps a disparity ``d``
(px) at pixel ``(x, y)`` to depth ``Z = f B / (d + doffs)`` and to the camera-frame point
``X = (x - cx) Z / f, Y = (y - cy) Z / f``, with ``doffs`` the principal-point difference of
Middlebury's calibration (0 elsewhere). Pixel coordinates follow the package convention: the
centre of pixel ``(i, j)`` is at ``(j + 0.5, i + 0.5)``.

Over-smoothed disparities put points *between* a foreground object and its background: the
"flying pixels" the paper's point clouds show. :func:`flying_pixels` counts them: points whose
depth is off the ground truth by more than a relative tolerance while the GT there lies on a
depth discontinuity band, the failure that matters for 3D reconstruction.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from smdnets.arrays import to_numpy
from smdnets.files import atomic_write_bytes

from .sampling import boundary_mask, dilate

__all__ = [
    "depth_to_points",
    "disparity_to_depth",
    "flying_pixels",
    "read_ply",
    "write_ply",
]


def disparity_to_depth(disp, *, focal: float, baseline: float, doffs: float = 0.0, min_disp=1e-3):
    """Depth from disparity, ``Z = focal * baseline / (disp + doffs)``.

    Args:
        disp: (H, W) disparity in pixels of the grid the focal length refers to.
        focal: focal length in the same pixels.
        baseline: baseline in the unit wanted for depth (e.g. metres or millimetres).
        doffs: x-difference of the principal points (Middlebury ``doffs``), pixels.
        min_disp: disparities at or below this are invalid (depth ``inf``).

    Returns:
        (H, W) float64 depth in the unit of ``baseline``; ``inf`` where invalid.
    """
    if focal <= 0 or baseline <= 0:
        raise ValueError(f"focal and baseline must be positive, got {focal} and {baseline}")
    d = to_numpy(disp).astype(np.float64) + doffs
    depth = np.full(d.shape, np.inf)
    ok = np.isfinite(d) & (d > min_disp)
    depth[ok] = focal * baseline / d[ok]
    return depth


def depth_to_points(depth, *, focal: float, cx: float | None = None, cy: float | None = None):
    """Back-project a depth map to camera-frame points.

    Args:
        depth: (H, W) depth; non-finite entries are dropped.
        focal: focal length in pixels of the depth grid.
        cx, cy: principal point in pixels (default: the image centre).

    Returns:
        (points (M, 3) float64, index (M,) flat pixel index of each point).
    """
    depth = to_numpy(depth).astype(np.float64)
    h, w = depth.shape
    cx = w / 2 if cx is None else cx
    cy = h / 2 if cy is None else cy
    ys, xs = np.mgrid[0:h, 0:w]
    keep = np.isfinite(depth).ravel()
    z = depth.ravel()[keep]
    x = (xs.ravel()[keep] + 0.5 - cx) * z / focal
    y = (ys.ravel()[keep] + 0.5 - cy) * z / focal
    return np.stack([x, y, z], axis=1), np.flatnonzero(keep)


def write_ply(path, points, colors=None) -> Path:
    """Write a binary little-endian PLY point cloud atomically.

    Args:
        path: destination ``.ply`` file.
        points: (M, 3) float coordinates.
        colors: optional (M, 3) colours, uint8 or floats in [0, 1].
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {points.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property float {n}" for n in "xyz"]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ValueError(f"colors must match points {points.shape}, got {colors.shape}")
        if colors.dtype != np.uint8:
            colors = np.clip(np.round(colors * 255), 0, 255).astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += [f"property uchar {n}" for n in ("red", "green", "blue")]
    header.append("end_header")
    records = np.empty(len(points), dtype=fields)
    for i, n in enumerate("xyz"):
        records[n] = points[:, i]
    if colors is not None:
        for i, n in enumerate(("red", "green", "blue")):
            records[n] = colors[:, i]
    head = ("\n".join(header) + "\n").encode("ascii")
    return atomic_write_bytes(path, head + records.tobytes())


def read_ply(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY written by :func:`write_ply`: (points (M, 3), colours (M, 3) uint8 or None)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path} is not a PLY file (missing 'ply' magic or 'end_header')")
    header = data[:end].decode("ascii").splitlines()
    count = next(int(line.split()[-1]) for line in header if line.startswith("element vertex"))
    has_color = any(line.endswith(" red") for line in header)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] if has_color else []
    body = data[end + len(b"end_header\n") :]
    if len(body) != count * np.dtype(fields).itemsize:
        raise ValueError(f"{path} is truncated: {len(body)} bytes for {count} vertices")
    rec = np.frombuffer(body, dtype=fields)
    points = np.stack([rec[n] for n in "xyz"], axis=1)
    colors = np.stack([rec[n] for n in ("red", "green", "blue")], axis=1) if has_color else None
    return points, colors


def flying_pixels(pred_disp, gt_disp, *, valid=None, rel_tol=0.05, band=3, threshold=1.0):
    """Count boundary-bleeding points: off the GT depth by more than ``rel_tol`` near edges.

    A predicted disparity ``d`` at a pixel inside the ``band`` x ``band`` dilated GT boundary
    region (:func:`smdnets.boundaries.boundary_mask`, jumps > ``threshold``) counts as flying when
    ``|d - d_gt| > rel_tol * d_gt`` (the relative depth error equals the relative disparity
    error to first order, so no calibration is needed).

    Args:
        pred_disp: (H, W) predicted disparity (px), on the GT grid.
        gt_disp: (H, W) GT disparity (same units).
        valid: optional (H, W) bool mask of valid GT.
        rel_tol: relative tolerance.
        band: size of the dilation around GT boundaries, pixels.
        threshold: disparity jump that makes a boundary (px).

    Returns:
        dict with ``count`` (flying points), ``band_pixels`` (valid pixels in the band) and
        ``fraction`` (count / band_pixels, NaN if the band is empty).
    """
    import torch

    pred = torch.as_tensor(to_numpy(pred_disp), dtype=torch.float32)
    gt = torch.as_tensor(to_numpy(gt_disp), dtype=torch.float32)
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must have the same shape, got {tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    ok = torch.isfinite(gt) & (gt > 0)
    if valid is not None:
        ok &= torch.as_tensor(to_numpy(valid), dtype=torch.bool)
    region = dilate(boundary_mask(gt, threshold=threshold, valid=ok), band) & ok
    err = (pred - gt).abs()
    flying = region & (err > rel_tol * gt)
    n_band = int(region.sum())
    count = int(flying.sum())
    return {
        "count": count,
        "band_pixels": n_band,
        "fraction": count / n_band if n_band else float("nan"),
    }
