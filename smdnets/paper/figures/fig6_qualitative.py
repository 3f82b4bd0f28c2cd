"""Fig. 6: disparity and error maps of every Table 4 method on one test pair, with zooms.

:func:`fig6_maps` predicts one test pair of the synthetic (or real) benchmark with the runs of
Table 4's rows for one backbone (original, +BF, +SM, +CE+SM, +Ours), at the GT resolution and
with the evaluation protocol of :func:`smdnets.engine.predictors.build_predictor` (competitors
nearest-upsampled). The zoomed patch is centred on a depth discontinuity chosen from the GT
alone (:func:`discontinuity_center`), never from the predictions, so the choice cannot favour
a method. :func:`plot_fig6` draws the figure: one row per method with the full disparity map,
its absolute error, and both zoomed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F

from smdnets import metrics
from smdnets.boundaries import boundary_mask
from smdnets.engine import experiments
from smdnets.engine.config import predict_method

__all__ = [
    "Qualitative",
    "discontinuity_center",
    "error_range",
    "fig6_maps",
    "plot_fig6",
]


@dataclass
class Qualitative:
    """Maps of one test pair, at the GT resolution (H, W), disparities in input px.

    Attributes:
        name: the test pair.
        image: (H, W, 3) left image, nearest-upsampled from the input to the GT grid.
        gt, valid: (H, W) ground truth and its validity.
        disparity, error: method -> (H, W) predicted disparity and ``|pred - gt|`` (NaN where
            the GT is invalid).
        metrics: per-method metrics of this pair (rows = methods; SEE3_avg, EPE_avg, ...).
        center: (x, y) GT px of the zoom patch centre; patch: its side in GT px.
        profile, seed, backbone: where the runs came from; runs: method -> run directory name.
    """

    name: str
    image: np.ndarray
    gt: np.ndarray
    valid: np.ndarray
    disparity: dict[str, np.ndarray]
    error: dict[str, np.ndarray]
    metrics: pd.DataFrame
    center: tuple[int, int]
    patch: int
    profile: str
    seed: int
    backbone: str
    runs: dict[str, str] = field(default_factory=dict)


def discontinuity_center(gt, valid=None, *, patch: int, threshold: float = 1.0):
    """(x, y) of a depth discontinuity to zoom on, from the GT only.

    Among boundary pixels (:func:`smdnets.boundaries.boundary_mask`) whose ``patch`` x ``patch``
    window lies inside the image, the one whose window spans the largest disparity range, ties
    broken by the density of boundary pixels in the window (first in raster order after that).

    Args:
        gt: (H, W) disparity (input px); valid: (H, W) bool or None.
        patch: window side in pixels of the gt grid.
        threshold: disparity jump (px) that marks a boundary.
    """
    gt = torch.as_tensor(gt, dtype=torch.float32)
    valid = torch.ones_like(gt, dtype=torch.bool) if valid is None else torch.as_tensor(valid)
    H, W = gt.shape
    k = max(1, min(int(patch), H, W)) | 1  # odd window so that it is centred
    edges = boundary_mask(gt, threshold=threshold, valid=valid)
    big = torch.finfo(torch.float32).max
    hi = F.max_pool2d(torch.where(valid, gt, -big)[None, None], k, 1, k // 2)[0, 0]
    lo = -F.max_pool2d(torch.where(valid, -gt, -big)[None, None], k, 1, k // 2)[0, 0]
    density = F.avg_pool2d(edges.float()[None, None], k, 1, k // 2)[0, 0]
    score = (hi - lo).clamp(min=0) + 1e-3 * density
    inside = torch.zeros_like(edges)
    r = k // 2
    inside[r : max(H - r, r + 1), r : max(W - r, r + 1)] = True
    candidates = edges & valid & inside
    if not candidates.any():
        return W // 2, H // 2
    score = torch.where(candidates, score, torch.full_like(score, -1.0))
    idx = int(torch.argmax(score))
    return idx % W, idx // W


def fig6_maps(
    *,
    profile: str,
    seed: int = 0,
    runs_dir=None,
    backbone: str = "psm",
    index: int = 0,
    split: str = "in-domain",
    patch: int | None = None,
    overrides: dict | None = None,
) -> Qualitative:
    """Predict one test pair with every Table 4 method of ``backbone`` (Fig. 6).

    The runs are those of Table 4 (trained if not cached). ``split`` is a Table 4 split
    (``in-domain`` or ``out-of-domain``); ``index`` the test pair; ``patch`` the zoom side in
    GT px (default: a quarter of the smaller GT side); ``overrides`` are config keys applied
    to every run (as in :func:`smdnets.paper.tables.synthetic.reproduce`).
    """
    from smdnets.engine.predictors import build_predictor, resize_nearest
    from smdnets.engine.training_data import build_dataset
    from smdnets.paper.tables.synthetic import rows

    selected = [r for r in rows("table4") if r.backbone == backbone and r.split == split]
    if not selected:
        valid = sorted({(r.backbone, r.split) for r in rows("table4")})
        raise ValueError(f"no Table 4 rows for backbone={backbone!r}, split={split!r}: {valid}")
    disparity, errors, per_method, runs = {}, {}, [], {}
    sample = None
    for row in selected:
        config = experiments.resolve(
            row.preset, profile, {"optim.seed": int(seed), **(overrides or {})}
        )
        run = experiments.run(config, runs_dir=runs_dir, evaluate=False, progress=False)
        runs[row.variant] = run.dir.name
        data = build_dataset(config, row.eval_split or config.data.test_split)
        if not 0 <= index < len(data):
            raise ValueError(f"index {index} out of range: the test split has {len(data)} pairs")
        sample = data[index]
        model = run.load_model()
        right = None if sample.right is None else sample.right[None]
        predictor = build_predictor(
            method=predict_method(config),
            post_process=row.postprocess or config.eval.postprocess,
            chunk=config.eval.chunk,
        )
        out = predictor(model, sample.left[None], right, out_size=tuple(sample.disp.shape[-2:]))
        pred = out.disparity[0].float().cpu()
        row_metrics = metrics.paper_metrics(pred, sample.disp, sample.valid, sample.edges)
        per_method.append({"method": row.variant, **row_metrics})
        disparity[row.variant] = pred.numpy()
        err = (pred - sample.disp).abs()
        errors[row.variant] = torch.where(sample.valid, err, torch.nan).numpy()
    H, W = sample.disp.shape[-2:]
    image = resize_nearest(sample.left, (H, W))
    image = image.repeat(3, 1, 1) if image.shape[0] == 1 else image[:3]
    side = int(patch) if patch is not None else max(8, min(H, W) // 4)
    center = discontinuity_center(sample.disp, sample.valid, patch=side)
    return Qualitative(
        name=sample.name,
        image=image.permute(1, 2, 0).numpy(),
        gt=torch.where(sample.valid, sample.disp, torch.nan).numpy(),
        valid=sample.valid.numpy(),
        disparity=disparity,
        error=errors,
        metrics=pd.DataFrame(per_method).set_index("method"),
        center=center,
        patch=side,
        profile=profile,
        seed=int(seed),
        backbone=backbone,
        runs=runs,
    )


def error_range(q: Qualitative, percentile: float = 99.0) -> float:
    """Shared upper end of the error colour scale: a percentile over every method's errors."""
    pooled = np.concatenate([e[np.isfinite(e)] for e in q.error.values()])
    return float(np.percentile(pooled, percentile)) if pooled.size else 1.0


def plot_fig6(q: Qualitative, *, max_error: float | None = None, size: float = 2.6):
    """Fig. 6: image and GT on top, then per method disparity, error and their zooms.

    Disparities share the GT's colour range (``magma``); errors share ``[0, max_error]`` px
    (``hot``; default :func:`error_range`). The white box on the full maps is the zoomed patch.
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from smdnets.plotting import zoom

    finite = q.gt[np.isfinite(q.gt)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    emax = error_range(q) if max_error is None else float(max_error)
    H, W = q.gt.shape
    methods = list(q.disparity)
    n_rows = 1 + len(methods)
    aspect = H / W
    fig, axes = plt.subplots(
        n_rows,
        4,
        figsize=(size * (2 + 2 * aspect) * 1.2, size * aspect * n_rows * 1.3 + 0.6),
        gridspec_kw={"width_ratios": [1, 1, aspect, aspect]},
        squeeze=False,
        layout="constrained",
    )
    x0 = int(np.clip(q.center[0] - q.patch // 2, 0, max(W - q.patch, 0)))
    y0 = int(np.clip(q.center[1] - q.patch // 2, 0, max(H - q.patch, 0)))

    def box(ax):
        ax.add_patch(Rectangle((x0 - 0.5, y0 - 0.5), q.patch, q.patch, fill=False, ec="w", lw=1))

    def show(ax, arr, title, **kw):
        ax.imshow(np.ma.masked_invalid(arr) if arr.ndim == 2 else arr, **kw)
        ax.set_title(title, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])

    disp_kw = {"cmap": "magma", "vmin": lo, "vmax": hi, "interpolation": "nearest"}
    err_kw = {"cmap": "hot", "vmin": 0.0, "vmax": emax, "interpolation": "nearest"}
    show(axes[0, 0], np.clip(q.image, 0, 1), f"left image ({q.name})")
    show(axes[0, 1], q.gt, "ground truth", **disp_kw)
    show(axes[0, 2], zoom(np.clip(q.image, 0, 1), q.center, q.patch), "image, zoom")
    show(axes[0, 3], zoom(q.gt, q.center, q.patch), "GT, zoom", **disp_kw)
    box(axes[0, 0])
    box(axes[0, 1])
    for i, m in enumerate(methods, start=1):
        stats = q.metrics.loc[m]
        tag = f"SEE3 {stats['SEE3_avg']:.2f}, EPE {stats['EPE_avg']:.2f}"
        show(axes[i, 0], q.disparity[m], f"{m}: disparity", **disp_kw)
        im = axes[i, 1].imshow(np.ma.masked_invalid(q.error[m]), **err_kw)
        axes[i, 1].set_title(f"{m}: |error| ({tag})", fontsize=8)
        axes[i, 1].set_xticks([])
        axes[i, 1].set_yticks([])
        show(axes[i, 2], zoom(q.disparity[m], q.center, q.patch), f"{m}: zoom", **disp_kw)
        show(axes[i, 3], zoom(q.error[m], q.center, q.patch), f"{m}: error zoom", **err_kw)
        box(axes[i, 0])
        box(axes[i, 1])
    disp_im = axes[0, 1].images[0]
    fig.colorbar(disp_im, ax=axes[:, 3].tolist(), shrink=0.45, label="disparity (px)")
    fig.colorbar(im, ax=axes[:, 3].tolist(), shrink=0.45, label="|error| (px)")
    fig.suptitle(
        f"Fig. 6 ({q.backbone.upper()}, profile {q.profile}, seed {q.seed}): disparity in input "
        f"px (range {lo:.1f}-{hi:.1f}), error clipped at {emax:.2f} px",
        fontsize=9,
    )
    from smdnets.figure_style import legible

    return legible(fig)
