"""Figs. 1 and 7 (point clouds and flying pixels): original backbone vs SMD in 3D.

:func:`cloud_comparison` back-projects the GT-resolution predictions of the original backbone and
of SMD to 3D points (:mod:`smdnets.pointcloud`), counts flying pixels and writes PLY files;
:func:`plot_point_clouds` renders them as matplotlib scatter views. Fig. 1 is binocular (PSM),
Fig. 7 active (HSM): :data:`CLOUD_PRESETS`. Used by ``notebooks/fig1_fig7_point_clouds.ipynb``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from smdnets.engine import experiments
from smdnets.engine.evaluate import resize_nearest
from smdnets.paper.figures.runs import predict_gt

__all__ = [
    "CLOUD_PRESETS",
    "cloud_comparison",
    "clouds_of",
    "nominal_camera",
    "plot_point_clouds",
    "point_cloud",
]

#: Figs. 1 / 7: original backbone vs SMD, binocular (Fig. 1, PSM) and active (Fig. 7, HSM).
CLOUD_PRESETS = {
    "binocular": {"original": "psm-original", "SMD": "psm-bimodal-dda10"},
    "active": {"original": "hsm-active-disparity-random", "SMD": "hsm-active-bimodal-random"},
}


def nominal_camera(sample) -> dict:
    """Camera of a sample: its calibration when present (Middlebury), else a nominal one.

    The synthetic benchmark has no calibration: focal = GT width (px, a ~53 degree field of
    view) and baseline = 1 (depth in baseline units). Flying-pixel counts do not depend on it.
    Returns ``{"focal", "baseline", "doffs", "cx", "cy", "source"}`` on the GT grid.
    """
    H, W = sample.disp.shape
    calib = sample.calib or {}
    if "cam0" in calib and "baseline" in calib:
        cam = np.asarray(calib["cam0"], dtype=float).reshape(3, 3)
        sx = W / float(calib.get("width", W))
        return {
            "focal": cam[0, 0] * sx,
            "baseline": float(calib["baseline"]),
            "doffs": float(calib.get("doffs", 0.0)) * sx,
            "cx": cam[0, 2] * sx,
            "cy": cam[1, 2] * sx,
            "source": "calib.txt",
        }
    return {
        "focal": float(W),
        "baseline": 1.0,
        "doffs": 0.0,
        "cx": W / 2,
        "cy": H / 2,
        "source": "nominal (focal = GT width, baseline = 1)",
    }


def point_cloud(disp, sample, *, camera: dict | None = None, valid=None):
    """3D points of a disparity map on the GT grid of ``sample``.

    Args:
        disp: (H, W) disparity in INPUT px (the package unit) on the GT grid.
        sample: the StereoSample (for the scale GT/input and the colours).
        camera: :func:`nominal_camera` dict (default: that of the sample).
        valid: optional (H, W) bool: pixels to keep (e.g. where the GT exists).

    Returns:
        (points (M, 3), colours (M, 3) uint8, flat pixel index (M,)).
    """
    from smdnets.pointcloud import depth_to_points, disparity_to_depth

    cam = camera or nominal_camera(sample)
    d_gt = np.asarray(disp, dtype=np.float64) * float(sample.scale)  # GT-grid px
    depth = disparity_to_depth(
        d_gt, focal=cam["focal"], baseline=cam["baseline"], doffs=cam["doffs"]
    )
    if valid is not None:
        depth[~np.asarray(valid, dtype=bool)] = np.inf
    points, index = depth_to_points(depth, focal=cam["focal"], cx=cam["cx"], cy=cam["cy"])
    image = resize_nearest(sample.left, tuple(sample.disp.shape)).permute(1, 2, 0).numpy()
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    colors = (np.clip(image.reshape(-1, 3)[index], 0, 1) * 255).round().astype(np.uint8)
    return points, colors, index


def clouds_of(
    preds: dict, sample, *, camera: dict | None = None, rel_tol: float = 0.05, band: int = 3
) -> dict:
    """Point clouds of disparity maps on the GT grid of ``sample``, flying pixels flagged.

    Args:
        preds: ``{label: (H, W) disparity in INPUT px on the GT grid}`` (e.g. the GT and the
            predictions of :func:`smdnets.paper.figures.runs.predict_gt`).
        sample: the StereoSample (GT, valid mask, colours, calibration).
        camera: :func:`nominal_camera` dict (default: that of the sample).
        rel_tol, band: a pixel within ``band`` px of a GT depth boundary is flying when its
            error exceeds ``rel_tol`` x its GT disparity (:func:`smdnets.pointcloud.flying_pixels`).

    Returns:
        ``{label: {"disp", "points", "colors", "index", "flying", "flying_map"}}``: points
        where the GT is valid and positive; ``flying`` flags the points, ``flying_map`` is the
        (H, W) mask.
    """
    from smdnets.boundaries import boundary_mask, dilate

    cam = camera or nominal_camera(sample)
    gt = sample.disp.numpy()
    ok = sample.valid.numpy() & np.isfinite(gt) & (gt > 0)
    region = dilate(boundary_mask(torch.from_numpy(gt), valid=torch.from_numpy(ok)), band).numpy()
    region &= ok
    clouds = {}
    for label, disp in preds.items():
        disp = np.asarray(disp)
        points, colors, index = point_cloud(disp, sample, camera=cam, valid=ok)
        flying_map = region & (np.abs(disp - gt) > rel_tol * np.where(ok, gt, np.inf))
        clouds[label] = {
            "disp": disp,
            "points": points,
            "colors": colors,
            "index": index,
            "flying": flying_map.ravel()[index],
            "flying_map": flying_map,
        }
    return clouds


def cloud_comparison(
    models: dict,
    runs: dict[str, experiments.Run],
    sample,
    *,
    out_dir=None,
    rel_tol=0.05,
    band=3,
    camera: dict | None = None,
) -> tuple[pd.DataFrame, dict]:
    """Point clouds of GT and of each run's prediction, with flying-pixel counts.

    Args:
        models: ``{label: SMDNet}`` (loaded from ``runs``).
        runs: ``{label: Run}`` (the methods: the original backbone, SMD).
        sample: the StereoSample.
        out_dir: if given, PLY files ``<label>.ply`` (and ``gt.ply``) are written there.
        rel_tol, band: of :func:`smdnets.pointcloud.flying_pixels`.
        camera: see :func:`nominal_camera`.

    Returns:
        (table with one row per method: points, flying, band_pixels, flying_fraction, EPE on
        valid GT, PLY path; clouds ``{label: {"disp", "points", "colors", "index", "flying",
        "flying_map"}}``: ``flying`` flags the points (pixels of zero or negative disparity
        have no point), ``flying_map`` is the (H, W) mask counted in the table).
    """
    from smdnets.pointcloud import flying_pixels, write_ply

    gt = sample.disp.numpy()
    ok = sample.valid.numpy() & np.isfinite(gt) & (gt > 0)
    preds = {"GT": gt}
    for label, run in runs.items():
        preds[label] = predict_gt(models[label], run, sample)
    clouds = clouds_of(preds, sample, camera=camera, rel_tol=rel_tol, band=band)
    rows = []
    for label, c in clouds.items():
        stats = flying_pixels(c["disp"], gt, valid=ok, rel_tol=rel_tol, band=band)
        path = None
        if out_dir is not None:
            name = f"{label.replace(' ', '_')}.ply"
            path = write_ply(Path(out_dir) / name, c["points"], c["colors"])
        err = np.abs(c["disp"] - gt)
        rows.append(
            {
                "method": label,
                "preset": runs[label].config.preset if label in runs else "-",
                "points": len(c["points"]),
                "flying": stats["count"],
                "band_pixels": stats["band_pixels"],
                "flying_fraction": stats["fraction"],
                "EPE": float(err[ok].mean()) if ok.any() else math.nan,
                "ply": str(path) if path is not None else "",
            }
        )
    return pd.DataFrame(rows), clouds


def plot_point_clouds(clouds: dict, *, max_points: int = 20000, seed: int = 0, title: str = ""):
    """Scatter views of point clouds: rows = methods, columns = oblique 3D view and top view.

    Points are coloured by the image; flying pixels (see :func:`cloud_comparison`) in red. The
    top view (X vs depth Z) shows boundary bleeding as points strung out between surfaces. All
    rows share the box of the first cloud (the GT: 0.5-99.5 percentiles + 10 %); points
    outside it are not drawn (their number is in the title).
    """
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    ref = next(iter(clouds.values()))["points"]
    lo, hi = np.percentile(ref, 0.5, axis=0), np.percentile(ref, 99.5, axis=0)
    pad = 0.1 * (hi - lo) + 1e-9
    lo, hi = lo - pad, hi + pad
    fig = plt.figure(figsize=(9, 3.2 * len(clouds)))
    for i, (label, c) in enumerate(clouds.items()):
        pts, col, fly = c["points"], c["colors"] / 255.0, c["flying"]
        inside = np.all((pts >= lo) & (pts <= hi), axis=1)
        idx = np.flatnonzero(inside)
        if len(idx) > max_points:
            idx = rng.choice(idx, max_points, replace=False)
        p, cc, f = pts[idx], col[idx].copy(), fly[idx]
        cc[f] = (1.0, 0.0, 0.0)
        ax = fig.add_subplot(len(clouds), 2, 2 * i + 1, projection="3d")
        ax.scatter(p[:, 0], p[:, 2], -p[:, 1], c=cc, s=0.5, depthshade=False, linewidths=0)
        ax.set(
            xlabel="X",
            ylabel="Z (depth)",
            zlabel="-Y",
            xlim=(lo[0], hi[0]),
            ylim=(lo[2], hi[2]),
            zlim=(-hi[1], -lo[1]),
        )
        ax.view_init(elev=20, azim=-60)
        ax.set_title(f"{label}: oblique view", fontsize=9)
        ax2 = fig.add_subplot(len(clouds), 2, 2 * i + 2)
        ax2.scatter(p[:, 0], p[:, 2], c=cc, s=0.3, linewidths=0)
        ax2.set(xlabel="X", ylabel="Z (depth)", xlim=(lo[0], hi[0]), ylim=(hi[2], lo[2]))
        ax2.set_title(
            f"{label}: top view, {int(fly.sum())} flying (red), {int((~inside).sum())} outside",
            fontsize=9,
        )
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)
