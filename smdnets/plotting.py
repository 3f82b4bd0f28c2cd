"""Disparity, error and uncertainty maps as images and figures (Figs. 2, 3, 5, 6 and 7).

Colour conventions follow common stereo practice: disparity in ``magma`` (near = bright) with a
range shared by every panel of one figure, absolute error in ``hot`` clipped at a stated
maximum, uncertainty (entropy, nats) in ``viridis``. Invalid GT pixels are drawn black.
All functions take numpy arrays or tensors of shape (H, W).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from smdnets.arrays import to_numpy
from smdnets.files import atomic_write_bytes

__all__ = [
    "colorize",
    "compare_scene",
    "fill_sparse",
    "save_png",
    "seed_dots",
    "show_maps",
    "style_memory_time_axes",
    "zoom",
]


def colorize(values, *, cmap: str = "magma", vmin=None, vmax=None, invalid=None) -> np.ndarray:
    """Map an (H, W) array to an (H, W, 3) uint8 RGB image.

    Args:
        values: (H, W) array (disparity in px, error in px, entropy in nats, ...).
        cmap: a matplotlib colormap name.
        vmin, vmax: colour range (default: the finite min / max).
        invalid: optional (H, W) bool mask drawn black (as are non-finite values).
    """
    import matplotlib

    v = to_numpy(values, np.float64)
    if v.ndim != 2:
        raise ValueError(f"colorize expects an (H, W) map, got shape {v.shape}")
    bad = ~np.isfinite(v)
    if invalid is not None:
        bad |= to_numpy(invalid, np.float64).astype(bool)
    good = v[~bad]
    lo = float(good.min()) if vmin is None and good.size else (vmin or 0.0)
    hi = float(good.max()) if vmax is None and good.size else (vmax if vmax is not None else 1.0)
    scaled = np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = matplotlib.colormaps[cmap](np.nan_to_num(scaled))[..., :3]
    rgb[bad] = 0
    return (rgb * 255).round().astype(np.uint8)


def save_png(path, rgb: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB image as PNG, atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"could not encode {path} as PNG (an (H, W, 3) uint8 array?)")
    return atomic_write_bytes(path, buf.tobytes())


def show_maps(panels: dict, *, ncols: int = 3, cmaps: dict | None = None, ranges=None, size=3.2):
    """A grid of labelled map panels: {title: (H, W) array or (H, W, 3) image}.

    Args:
        panels: titles to arrays; 3-channel arrays are shown as images.
        ncols: panels per row.
        cmaps: optional per-title colormap names (default ``magma``).
        ranges: optional per-title (vmin, vmax).
        size: inches per panel width.

    Returns:
        The matplotlib Figure.
    """
    import matplotlib.pyplot as plt

    cmaps, ranges = cmaps or {}, ranges or {}
    n = len(panels)
    nrows = (n + ncols - 1) // ncols
    first = to_numpy(next(iter(panels.values())), np.float64)
    aspect = first.shape[0] / first.shape[1]
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(size * ncols, size * aspect * nrows + 0.4 * nrows), squeeze=False
    )
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (title, arr) in zip(axes.ravel(), panels.items()):
        a = to_numpy(arr, np.float64)
        if a.ndim == 3:
            ax.imshow(np.clip(a, 0, 1) if a.max() <= 1 else a.astype(np.uint8))
        else:
            vmin, vmax = ranges.get(title, (None, None))
            im = ax.imshow(
                np.ma.masked_invalid(a), cmap=cmaps.get(title, "magma"), vmin=vmin, vmax=vmax
            )
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)


def zoom(arr, center, size: int):
    """Square crop of ``size`` pixels around ``center`` = (x, y), clipped to the image."""
    a = to_numpy(arr, np.float64) if not isinstance(arr, np.ndarray) else arr
    h, w = a.shape[:2]
    x0 = int(np.clip(center[0] - size // 2, 0, max(w - size, 0)))
    y0 = int(np.clip(center[1] - size // 2, 0, max(h - size, 0)))
    return a[y0 : y0 + size, x0 : x0 + size]


def style_memory_time_axes(ax_memory, ax_time, *, memory_title: str, time_title: str) -> None:
    """The two panels of a memory / time vs output-size plot (Fig. 5, the performance page):
    log output pixels, memory from 0, log time, grids and small legends."""
    ax_memory.set(
        xscale="log", xlabel="output pixels (Mpx)", ylabel="peak memory (MiB)", title=memory_title
    )
    ax_memory.set_ylim(bottom=0)
    ax_time.set(
        xscale="log",
        yscale="log",
        xlabel="output pixels (Mpx)",
        ylabel="time (s)",
        title=time_title,
    )
    for ax in (ax_memory, ax_time):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)


def seed_dots(
    ax,
    labels,
    per_seed,
    *,
    lo=None,
    hi=None,
    paper=None,
    xlabel="",
    paper_label="",
    same_axis: bool = False,
):
    """One line per row: its seeds as dots, their mean with an interval bar (``lo``, ``hi``;
    NaN: no bar) and, when given, the paper's value as a diamond: on the same axis
    (``same_axis``, values already on one scale) or on a second (top) axis.

    Args:
        ax: the matplotlib Axes.
        labels: row labels (top to bottom).
        per_seed: per row, a 1D array of the seeds' values.
        lo, hi: per row, the interval around the mean (None or NaN: none).
        paper: per row, the paper's value (None or NaN: none).
        xlabel, paper_label: the bottom and top axis labels (with ``same_axis``: the
            legend entry of the diamonds).
        same_axis: draw the paper's values on ``ax`` itself.
    """
    labels = list(labels)
    y = np.arange(len(labels))[::-1].astype(float)
    for yi, values in zip(y, per_seed):
        values = np.asarray(values, dtype=float)
        ax.plot(values, np.full(len(values), yi), "o", ms=4, color="C0", alpha=0.6)
        if len(values):
            ax.plot([values.mean()], [yi], "|", ms=12, mew=2, color="C0")
    if lo is not None and hi is not None:
        for yi, a, b in zip(y, lo, hi):
            if np.isfinite(a) and np.isfinite(b):
                ax.hlines(yi, a, b, color="C0", lw=2)
    ax.set_yticks(y, labels, fontsize=8)
    ax.set_xlabel(xlabel, fontsize=8, color="C0")
    ax.grid(axis="x", alpha=0.3)
    if paper is not None and same_axis and np.isfinite(np.asarray(paper, dtype=float)).any():
        ax.plot(
            np.asarray(paper, dtype=float),
            y,
            "D",
            mfc="none",
            color="C3",
            ms=6,
            label=paper_label or "paper",
        )
        ax.legend(fontsize=8, loc="best", frameon=False)
    elif paper is not None and np.isfinite(np.asarray(paper, dtype=float)).any():
        top = ax.twiny()
        top.plot(np.asarray(paper, dtype=float), y, "D", mfc="none", color="C3", ms=6)
        top.set_xlabel(paper_label, fontsize=8, color="C3")
        top.tick_params(axis="x", colors="C3", labelsize=7)
    ax.tick_params(axis="x", labelsize=7)
    return ax


def fill_sparse(arr, size: int = 5) -> np.ndarray:
    """A sparse map (NaN where there is no value, e.g. KITTI's LiDAR GT) with each empty pixel
    given the largest value within ``size`` px, for display only (valid pixels keep theirs)."""
    import cv2

    a = to_numpy(arr, np.float32) if not isinstance(arr, np.ndarray) else arr.astype(np.float32)
    if size <= 1:
        return a
    empty = ~np.isfinite(a)
    low = np.float32(-1e30)  # cv2.dilate does not keep -inf
    filled = cv2.dilate(np.where(empty, low, a), np.ones((size, size), np.uint8))
    return np.where(empty, np.where(filled > low, filled, np.nan), a)


def compare_scene(
    image,
    gt,
    disparity: dict,
    error: dict,
    *,
    center,
    patch: int,
    vmax_error=None,
    sparse: int = 0,
    title: str = "",
    size: float = 2.6,
):
    """A real scene, two methods: left image, GT and each prediction on one colour scale;
    their absolute-error maps on one scale; and the zoomed crop (``patch`` px around
    ``center`` = (x, y)) of each. Three rows of four panels:

    1. left image, GT, prediction of each method (``magma``, the GT's range);
    2. the absolute error of each method, full and zoomed (``hot``, ``[0, vmax_error]``,
       default the 99th percentile of both);
    3. zoom of the image, the GT and each prediction.

    ``sparse`` > 1: the GT and the error maps are sparse (KITTI) and drawn dilated by that many
    px (:func:`fill_sparse`) so that the points show; the numbers are not changed.
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    methods = list(disparity)
    if len(methods) != 2:
        raise ValueError(f"compare_scene shows two methods, got {methods}")
    gt = to_numpy(gt, np.float64)
    finite = gt[np.isfinite(gt)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    errs = {m: to_numpy(error[m], np.float64) for m in methods}
    pooled = np.concatenate([e[np.isfinite(e)] for e in errs.values()])
    emax = (
        float(vmax_error)
        if vmax_error
        else float(np.percentile(pooled, 99))
        if pooled.size
        else 1.0
    )
    show_gt = fill_sparse(gt, sparse) if sparse > 1 else gt
    show_err = {m: fill_sparse(e, sparse) if sparse > 1 else e for m, e in errs.items()}
    H, W = gt.shape
    aspect = H / W
    fig, axes = plt.subplots(
        3, 4, figsize=(4 * size, 3 * size * aspect + 1.0), squeeze=False, layout="constrained"
    )
    x0 = int(np.clip(center[0] - patch // 2, 0, max(W - patch, 0)))
    y0 = int(np.clip(center[1] - patch // 2, 0, max(H - patch, 0)))
    img = np.clip(to_numpy(image, np.float64), 0, 1)
    d_kw = {"cmap": "magma", "vmin": lo, "vmax": hi, "interpolation": "nearest"}
    e_kw = {"cmap": "hot", "vmin": 0.0, "vmax": emax, "interpolation": "nearest"}

    def show(ax, arr, text, box=False, **kw):
        im = ax.imshow(np.ma.masked_invalid(arr) if arr.ndim == 2 else arr, **kw)
        ax.set_title(text, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        if box:
            ax.add_patch(Rectangle((x0 - 0.5, y0 - 0.5), patch, patch, fill=False, ec="c", lw=1))
        return im

    a, b = methods
    show(axes[0, 0], img, "left image", box=True)
    d_im = show(axes[0, 1], show_gt, "ground truth", box=True, **d_kw)
    show(axes[0, 2], to_numpy(disparity[a], np.float64), f"{a}", box=True, **d_kw)
    show(axes[0, 3], to_numpy(disparity[b], np.float64), f"{b}", box=True, **d_kw)
    show(axes[1, 0], show_err[a], f"{a}: |error|", box=True, **e_kw)
    e_im = show(axes[1, 1], show_err[b], f"{b}: |error|", box=True, **e_kw)
    show(axes[1, 2], zoom(show_err[a], center, patch), f"{a}: |error|, zoom", **e_kw)
    show(axes[1, 3], zoom(show_err[b], center, patch), f"{b}: |error|, zoom", **e_kw)
    show(axes[2, 0], zoom(img, center, patch), "image, zoom")
    show(axes[2, 1], zoom(show_gt, center, patch), "GT, zoom", **d_kw)
    show(axes[2, 2], zoom(to_numpy(disparity[a], np.float64), center, patch), f"{a}, zoom", **d_kw)
    show(axes[2, 3], zoom(to_numpy(disparity[b], np.float64), center, patch), f"{b}, zoom", **d_kw)
    # one colour bar per row, beside its row: a bar shared by rows 1 and 3 spans row 2 too and
    # covers the error bar
    for row, im, label in (
        (0, d_im, "disparity (px)"),
        (1, e_im, "|error| (px)"),
        (2, d_im, "disparity (px)"),
    ):
        fig.colorbar(im, ax=axes[row, :].tolist(), shrink=0.9, label=label, pad=0.01)
    note = f"disparity {lo:.1f}-{hi:.1f} px, error clipped at {emax:.2f} px"
    if sparse > 1:
        note += f"; sparse GT and errors drawn dilated by {sparse} px"
    fig.suptitle(f"{title}: {note}" if title else note, fontsize=9)
    from smdnets.figure_style import legible

    return legible(fig)
