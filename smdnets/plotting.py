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
    return fig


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
    ax_memory.set(xscale="log", xlabel="output pixels (Mpx)", ylabel="peak memory (MiB)",
                  title=memory_title)  # fmt: skip
    ax_memory.set_ylim(bottom=0)
    ax_time.set(xscale="log", yscale="log", xlabel="output pixels (Mpx)", ylabel="time (s)",
                title=time_title)  # fmt: skip
    for ax in (ax_memory, ax_time):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
