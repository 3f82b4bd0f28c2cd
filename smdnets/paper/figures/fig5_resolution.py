"""Fig. 5 (ultra resolution): predictions at any output scale, zoom levels and peak memory.

- :func:`multires_predictions` of one input at increasing output scales (Eq. 6 at any
  continuous location), :func:`zoom_panels` for the side-by-side zoom levels against the original
  PSM nearest-upsampled.
- :func:`measure_memory`: the peak memory of one prediction per output scale, each in a FRESH
  process through :func:`smdnets.engine.measure.run_child` and
  :class:`smdnets.engine.measure.PeakRSS` (the ``smdnets bench`` machinery). The table is written
  to :func:`fig5_memory_path` = ``<runs_dir>/fig5_memory_<profile>.csv``.

Zoom windows are given in INPUT pixels so that one window selects the same scene region at every
output scale. Used by ``notebooks/fig5_ultra_resolution.ipynb``.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from smdnets.arrays import to_numpy
from smdnets.engine import experiments
from smdnets.engine.config import predict_method
from smdnets.engine.measure import PeakRSS, rss_anon_bytes, ru_maxrss_bytes, run_child, write_csv
from smdnets.engine.predictors import build_predictor, resize_nearest
from smdnets.paper.figures.runs import batch_of, predict_gt
from smdnets.plotting import style_memory_time_axes

__all__ = [
    "FIG5_MEMORY_METHODS",
    "FIG5_PRESETS",
    "FIG5_SCALES",
    "child_memory",
    "fig5_memory_path",
    "measure_memory",
    "memory_peaks",
    "multires_predictions",
    "original_prediction",
    "plot_memory",
    "plot_scales",
    "plot_zoom_levels",
    "write_memory_csv",
    "zoom_center",
    "zoom_panels",
]

#: Fig. 5: SMD (queried at every scale) vs the original PSM (input resolution, nearest-upsampled).
FIG5_PRESETS = {"SMD": "psm-bimodal-dda10", "PSM": "psm-original"}
#: Fig. 5 output scales per profile (factor on each side of the input). Paper: 540x960 input at
#: x16 = 8640x15360 = 133 Mpx (the paper's 128 Mpx).
FIG5_SCALES = {"tiny": (1, 2, 4), "cpu": (1, 2, 4, 8, 16), "paper": (1, 2, 4, 8, 16)}
#: Fig. 5 methods whose memory is measured per profile (one fresh process per method and
#: scale, a few seconds each: tiny measures SMD only to stay within its budget).
FIG5_MEMORY_METHODS = {"tiny": ("SMD",), "cpu": ("SMD", "PSM"), "paper": ("SMD", "PSM")}


# ---------------------------------------------------------------------------------------------
# Multi-resolution predictions and zoom levels


def multires_predictions(
    model, sample, scales, *, chunk: int | None = None, folder=None
) -> dict[float, np.ndarray]:
    """SMD disparity (Eq. 6, input px) of one input at each output ``scale`` (x input size).

    Args:
        model: a trained SMDNet.
        sample: the StereoSample whose input is queried.
        scales: output/input factors, e.g. (1, 2, 4); non-integer factors are allowed.
        chunk: query points per head call.
        folder: if given, outputs are written into memory-mapped ``.npy`` files there (large
            scales); else they are held in memory.

    Returns:
        {scale: (round(h s), round(w s)) float32 array}.
    """
    left, right = batch_of(sample)
    kw = {} if chunk is None else {"chunk": int(chunk)}
    out = {}
    for s in scales:
        size = model.output_size(tuple(left.shape[-2:]), None, float(s))
        outputs = None
        if folder is not None:
            Path(folder).mkdir(parents=True, exist_ok=True)
            path = Path(folder) / f"disparity_x{float(s):g}.npy"
            mm = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(1, *size))
            outputs = {"disparity": mm}
        maps = model.predict(left, right, out_size=size, outputs=outputs, keys=["disparity"], **kw)
        arr = maps["disparity"]
        out[float(s)] = to_numpy(arr[0])
    return out


def original_prediction(model, run: experiments.Run, sample) -> np.ndarray:
    """:func:`~smdnets.paper.figures.runs.predict_gt` on the input grid (``grid="input"``)."""
    return predict_gt(model, run, sample, grid="input")


def zoom_center(
    sample, *, window: int | None = None, threshold: float = 1.0
) -> tuple[float, float]:
    """(x, y) in input px of the ``window``-sized region with the most GT boundary pixels.

    Args:
        sample: a StereoSample (GT at any resolution).
        window: side of the region in input px (default: a quarter of the input height).
        threshold: disparity jump (input px) that marks a boundary.
    """
    from smdnets.boundaries import boundary_mask

    h, w = sample.left.shape[-2:]
    window = int(window or max(4, h // 4))
    edges = boundary_mask(sample.disp, threshold=threshold, valid=sample.valid).float()
    # boundary density on the input grid, then a box filter of the window size
    density = torch.nn.functional.adaptive_avg_pool2d(edges[None, None], (h, w))
    k = min(window, h, w)
    box = torch.nn.functional.avg_pool2d(density, k, stride=1)[0, 0]
    flat = int(torch.argmax(box))
    y0, x0 = divmod(flat, box.shape[1])
    return float(x0 + k / 2), float(y0 + k / 2)


def _window(arr: np.ndarray, center, size_in: float, scale: float) -> np.ndarray:
    """Square crop of ``size_in`` input px around ``center`` (input px) of a map at ``scale``."""
    from smdnets.plotting import zoom

    return zoom(arr, (center[0] * scale, center[1] * scale), max(1, int(round(size_in * scale))))


def zoom_panels(
    preds: dict[float, np.ndarray], original: np.ndarray, center, windows
) -> dict[str, dict[float, np.ndarray]]:
    """Crops of the same scene regions at every output scale (Fig. 5's zoom levels).

    Args:
        preds: {scale: SMD map} from :func:`multires_predictions`.
        original: the original backbone's map at input resolution (scale 1).
        center: (x, y) in input px.
        windows: region sides in input px, e.g. (64, 16, 8) = zoom levels.

    Returns:
        {"SMD x<s>": {window: crop}, ..., "original (nearest)": {window: crop}}; the
        original's crops are at input resolution (display them with nearest interpolation).
    """
    out = {f"SMD x{s:g}": {w: _window(p, center, w, s) for w in windows} for s, p in preds.items()}
    out["original (nearest)"] = {w: _window(original, center, w, 1.0) for w in windows}
    return out


def plot_zoom_levels(panels, *, vmin=None, vmax=None, title: str = ""):
    """Rows = methods / scales, columns = zoom levels (window sides in input px)."""
    import matplotlib.pyplot as plt

    rows = list(panels)
    windows = list(next(iter(panels.values())))
    fig, axes = plt.subplots(
        len(rows), len(windows), figsize=(3.0 * len(windows), 2.6 * len(rows)), squeeze=False
    )
    for i, name in enumerate(rows):
        for j, w in enumerate(windows):
            crop = panels[name][w]
            ax = axes[i, j]
            ax.imshow(crop, cmap="magma", vmin=vmin, vmax=vmax, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"window {w:g} input px", fontsize=9)
            if j == 0:
                ax.set_ylabel(f"{name}\n{crop.shape[0]}x{crop.shape[1]} px", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)


def plot_scales(preds: dict[float, np.ndarray], original: np.ndarray, *, vmin=None, vmax=None):
    """Full maps side by side: the original at input resolution and SMD at every scale."""
    import matplotlib.pyplot as plt

    items = [(f"original {original.shape[0]}x{original.shape[1]}", original)]
    items += [(f"SMD x{s:g}: {p.shape[0]}x{p.shape[1]}", p) for s, p in preds.items()]
    fig, axes = plt.subplots(1, len(items), figsize=(3.4 * len(items), 2.2), squeeze=False)
    for ax, (name, arr) in zip(axes[0], items):
        step = max(1, arr.shape[0] // 1024)  # display at most ~1k rows (paper: 133 Mpx maps)
        ax.imshow(arr[::step, ::step], cmap="magma", vmin=vmin, vmax=vmax, interpolation="nearest")
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)


# ---------------------------------------------------------------------------------------------
# Peak memory per output scale, each in a fresh process


def fig5_memory_path(runs_dir=None, profile: str = "cpu") -> Path:
    """Where Fig. 5's memory table goes: ``<runs_dir>/fig5_memory_<profile>.csv``."""
    return experiments.runs_root(runs_dir) / f"fig5_memory_{profile}.csv"


def child_memory(
    *,
    config: dict,
    checkpoint: str,
    inputs: str,
    scale: float,
    method: str,
    chunk: int,
    folder: str,
    device: str = "cpu",
) -> dict:
    """One (method, scale) measurement, run in a fresh process by :func:`measure_memory`.

    ``method="smd"``: ``SMDNet.predict`` of the disparity into a memory-mapped ``.npy`` file.
    ``method="original"``: the backbone's prediction at input resolution, nearest-upsampled to
    the output size (a full-size tensor, as a competitor must produce it), copied into a
    memory-mapped file. Peak anonymous RSS is sampled by :class:`smdnets.engine.measure.PeakRSS`.
    """
    from smdnets.engine.config import from_dict

    cfg = from_dict(config)
    run = experiments.Run(dir=Path(checkpoint).parent, config=cfg)
    model = run.load_model(device)
    data = np.load(inputs)
    left = torch.from_numpy(data["left"]).to(device)
    right = torch.from_numpy(data["right"]).to(device) if "right" in data.files else None
    out_size = model.output_size(tuple(left.shape[-2:]), None, float(scale))
    path = Path(folder) / f"{method}_x{float(scale):g}.npy"
    mm = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(1, *out_size))
    mp = predict_method(cfg)
    post = cfg.eval.postprocess if mp == "original" else "none"
    if method == "smd" and mp != "smd":
        raise ValueError(f"method 'smd' needs an SMD run, got model.method={cfg.model.method!r}")
    # warm-up on an 8x8 output (lazy initialisation, oneDNN primitives); baseline after it
    model.predict(left, right, out_size=(8, 8), chunk=chunk, keys=["disparity"])
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    base = rss_anon_bytes()
    start = time.perf_counter()
    with PeakRSS() as peak:
        if method == "smd":
            model.predict(left, right, out_size=out_size, chunk=chunk, outputs={"disparity": mm})
        else:
            predictor = build_predictor(method=mp, post_process=post)
            disp = predictor(model, left, right, out_size=tuple(left.shape[-2:])).disparity
            mm[...] = to_numpy(resize_nearest(disp.float(), tuple(out_size)))
            del disp
    seconds = time.perf_counter() - start
    finite = bool(np.isfinite(mm[0, :: max(1, out_size[0] // 64)]).all())
    mm.flush()
    del mm
    path.unlink()
    cuda_peak = torch.cuda.max_memory_allocated() if device.startswith("cuda") else None
    return {
        "seconds": seconds,
        "peak_anon": peak.peak,
        "base_anon": base,
        "ru_maxrss": ru_maxrss_bytes(),
        "out_size": list(out_size),
        "finite": finite,
        "cuda_peak": cuda_peak,
    }


def measure_memory(
    runs: dict[str, experiments.Run],
    sample,
    scales,
    *,
    chunk: int | None = None,
    threads: int | None = None,
    device: str = "cpu",
    folder=None,
) -> pd.DataFrame:
    """Peak memory and time of one prediction per (method, output scale), each in a FRESH process.

    Args:
        runs: ``{label: Run}``; SMD runs are queried at each scale, runs of the original methods
            predict at input resolution and are nearest-upsampled (e.g. Fig. 5's PSM).
        sample: the StereoSample whose input is used.
        scales: output/input factors.
        chunk: query points per head call (default: the run's ``eval.chunk``).
        threads: torch threads in the children (default: this process's).
        device: ``cpu`` or ``cuda`` (then ``cuda_peak_mib`` holds the device peak).
        folder: scratch folder of the memory-mapped outputs (default: a temporary one).

    Returns:
        DataFrame: method, preset, scale, out_size, out_mpx, seconds, peak_anon_mib (peak
        anonymous RSS of the child: heap + tensors, not the mapped output pages),
        delta_anon_mib (peak minus the RSS before predict), ru_maxrss_mib (all resident
        pages, including the mapped output written), cuda_peak_mib, finite, vs_x1.
    """
    threads = int(threads or torch.get_num_threads())
    scratch = Path(folder) if folder is not None else Path(tempfile.mkdtemp(prefix="smd_fig5_"))
    scratch.mkdir(parents=True, exist_ok=True)
    try:
        inputs = scratch / "inputs.npz"
        arrays = {"left": sample.left[None].numpy()}
        if sample.right is not None:
            arrays["right"] = sample.right[None].numpy()
        np.savez(inputs, **arrays)
        rows = []
        for label, run in runs.items():
            from smdnets.engine.config import to_dict

            method = predict_method(run.config)
            for s in scales:
                res = run_child(
                    "smdnets.paper.figures.fig5_resolution:child_memory",
                    {
                        "config": to_dict(run.config),
                        "checkpoint": str(run.checkpoint),
                        "inputs": str(inputs),
                        "scale": float(s),
                        "method": method,
                        "chunk": int(chunk or run.config.eval.chunk),
                        "folder": str(scratch),
                        "device": device,
                    },
                    threads=threads,
                )
                rows.append(_memory_row(label, run, float(s), res))
    finally:
        if folder is None:
            shutil.rmtree(scratch, ignore_errors=True)
    return _with_vs_x1(pd.DataFrame(rows))


def _memory_row(label: str, run: experiments.Run, scale: float, res: dict) -> dict:
    """One row of :func:`measure_memory` from a :func:`child_memory` result (bytes -> MiB)."""
    ho, wo = res["out_size"]
    mib = 2.0**20
    return {
        "method": label,
        "preset": run.config.preset,
        "scale": scale,
        "out_size": f"{ho}x{wo}",
        "out_mpx": ho * wo / 1e6,
        "seconds": res["seconds"],
        "peak_anon_mib": res["peak_anon"] / mib,
        "delta_anon_mib": (res["peak_anon"] - res["base_anon"]) / mib,
        "ru_maxrss_mib": res["ru_maxrss"] / mib,
        "cuda_peak_mib": res["cuda_peak"] / mib if res["cuda_peak"] is not None else math.nan,
        "finite": res["finite"],
    }


def _with_vs_x1(df: pd.DataFrame) -> pd.DataFrame:
    """Add ``vs_x1``: each method's peak relative to its scale-1 peak (NaN without one)."""
    for label in df["method"].unique():
        mine = df["method"] == label
        ref = df.loc[mine & (df["scale"] == 1.0), "peak_anon_mib"]
        df.loc[mine, "vs_x1"] = (
            df.loc[mine, "peak_anon_mib"] / ref.iloc[0] if len(ref) else math.nan
        )
    return df


def memory_peaks(df: pd.DataFrame, method: str = "SMD", column: str = "peak_anon_mib") -> dict:
    """{scale: peak} of one method: the input of
    :func:`smdnets.paper.tables.claims.claim_constant_memory`."""
    sel = df[df["method"] == method]
    if sel.empty:
        raise ValueError(f"no rows of method {method!r}; methods: {sorted(df['method'].unique())}")
    return {float(s): float(v) for s, v in zip(sel["scale"], sel[column])}


def write_memory_csv(df: pd.DataFrame, path) -> Path:
    """Write the memory table atomically to ``path`` (see :func:`fig5_memory_path`)."""
    path = Path(path)
    return write_csv(df, path.parent, path.stem)


def plot_memory(df: pd.DataFrame, *, title: str = ""):
    """Peak memory (and time) vs output pixels, one line per method."""
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    for i, (label, sel) in enumerate(df.groupby("method", sort=False)):
        sel = sel.sort_values("out_mpx")
        ax1.plot(sel["out_mpx"], sel["peak_anon_mib"], marker="o", color=f"C{i}", label=label)
        ax1.plot(
            sel["out_mpx"],
            sel["ru_maxrss_mib"],
            ls=":",
            color=f"C{i}",
            label=f"{label}: ru_maxrss (incl. mapped output)",
        )
        ax2.plot(sel["out_mpx"], sel["seconds"], marker="o", color=f"C{i}", label=label)
    style_memory_time_axes(
        ax1,
        ax2,
        memory_title="peak anonymous RSS (fresh process)",
        time_title="time of one prediction",
    )
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)
