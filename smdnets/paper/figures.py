"""Helpers of the figure notebooks: Fig. 3 (output maps), Fig. 5 (ultra resolution, memory) and
Figs. 1 / 7 (point clouds and flying pixels).

The notebooks only orchestrate; everything they compute lives here, with tests
(``tests/test_figures.py``). Runs come from the run store (:mod:`smdnets.engine.experiments`), so
the figure notebooks reuse the weights the table notebooks trained:

- Fig. 3: :func:`output_maps` of ``psm-bimodal-dda10`` on one test pair, at the GT resolution.
- Fig. 5: :func:`multires_predictions` of one input at increasing output scales (Eq. 6 at any
  continuous location), :func:`zoom_panels` for the side-by-side zoom levels against the original
  PSM nearest-upsampled, and :func:`measure_memory`: the peak memory of one prediction per output
  scale, each in a FRESH process through :func:`smdnets.engine.measure.run_child` and
  :class:`smdnets.engine.measure.PeakRSS` (the ``smdnets bench`` machinery). The table is written to
  :func:`fig5_memory_path` = ``<runs_dir>/fig5_memory_<profile>.csv``.
- Figs. 1 / 7: :func:`cloud_comparison` back-projects the GT-resolution predictions of the
  original backbone and of SMD to 3D points (:mod:`smdnets.pointcloud`), counts flying pixels,
  writes PLY files; :func:`plot_point_clouds` renders them as matplotlib scatter views.

Coordinates follow the package convention (pixel (i, j) covers [j, j+1) x [i, i+1)); zoom
windows are given in INPUT pixels so that one window selects the same scene region at every
output scale.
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

from smdnets.engine import experiments
from smdnets.engine.evaluate import predict_sample, resize_nearest
from smdnets.engine.measure import PeakRSS, rss_anon_bytes, ru_maxrss_bytes, run_child, write_csv

__all__ = [
    "CLOUD_PRESETS",
    "FIG3_PRESET",
    "FIG5_MEMORY_METHODS",
    "FIG5_PRESETS",
    "FIG5_SCALES",
    "child_memory",
    "cloud_comparison",
    "fig5_memory_path",
    "load_runs",
    "map_statistics",
    "measure_memory",
    "memory_peaks",
    "method_of",
    "multires_predictions",
    "nominal_camera",
    "original_prediction",
    "output_maps",
    "plot_fig3",
    "plot_memory",
    "plot_point_clouds",
    "plot_scales",
    "plot_zoom_levels",
    "point_cloud",
    "predict_gt",
    "test_pair",
    "zoom_center",
    "zoom_panels",
]

#: Fig. 3: the paper's model (PSM backbone, bimodal head, DDA rho = 10).
FIG3_PRESET = "psm-bimodal-dda10"
#: Fig. 5: SMD (queried at every scale) vs the original PSM (input resolution, nearest-upsampled).
FIG5_PRESETS = {"SMD": "psm-bimodal-dda10", "PSM": "psm-original"}
#: Fig. 5 output scales per profile (factor on each side of the input). Paper: 540x960 input at
#: x16 = 8640x15360 = 133 Mpx (the paper's 128 Mpx).
FIG5_SCALES = {"tiny": (1, 2, 4), "cpu": (1, 2, 4, 8, 16), "paper": (1, 2, 4, 8, 16)}
#: Fig. 5 methods whose memory is measured per profile (one fresh process per method and
#: scale, a few seconds each: tiny measures SMD only to stay within its budget).
FIG5_MEMORY_METHODS = {"tiny": ("SMD",), "cpu": ("SMD", "PSM"), "paper": ("SMD", "PSM")}
#: Figs. 1 / 7: original backbone vs SMD, binocular (Fig. 1, PSM) and active (Fig. 7, HSM).
CLOUD_PRESETS = {
    "binocular": {"original": "psm-original", "SMD": "psm-bimodal-dda10"},
    "active": {"original": "hsm-active-disparity-random", "SMD": "hsm-active-bimodal-random"},
}


# ---------------------------------------------------------------------------------------------
# Runs and samples


def load_runs(
    presets: dict[str, str], *, profile: str, seed: int = 0, runs_dir=None, progress=False
) -> dict[str, experiments.Run]:
    """Train (if not cached) the runs of ``{label: preset}``; returns ``{label: Run}``."""
    return {
        label: experiments.run(
            preset,
            profile,
            overrides={"optim.seed": seed},
            runs_dir=runs_dir,
            evaluate=False,
            progress=progress,
        )
        for label, preset in presets.items()
    }


def test_pair(run: experiments.Run, index: int = 0, split: str | None = None):
    """Test pair ``index`` of a run's dataset (default: its test split), a StereoSample."""
    from smdnets.engine.builders import build_dataset

    data = build_dataset(run.config, split)
    if not 0 <= index < len(data):
        raise ValueError(f"pair index {index} out of range: the split has {len(data)} pairs")
    return data[index]


def method_of(run: experiments.Run) -> tuple[str, str]:
    """(method, postprocess) of :func:`~smdnets.engine.evaluate.predict_sample` for a config."""
    cfg = run.config
    method = "smd" if cfg.model.method == "smd" else "original"
    return method, cfg.eval.postprocess if method == "original" else "none"


def _batch(sample):
    left = sample.left[None]
    right = None if sample.right is None else sample.right[None]
    return left, right


def predict_gt(model, run: experiments.Run, sample) -> np.ndarray:
    """A run's prediction of ``sample`` on the GT grid (input px), as the paper evaluates it.

    SMD is queried at the GT pixel centres; the original backbone predicts at the input
    resolution and is nearest-upsampled (with the run's post-processing, e.g. SM).
    """
    method, post = method_of(run)
    left, right = _batch(sample)
    out = predict_sample(
        model,
        left,
        right,
        out_size=tuple(sample.disp.shape),
        method=method,
        postprocess_name=post,
        chunk=run.config.eval.chunk,
    )
    return out["disparity"][0].float().numpy()


# ---------------------------------------------------------------------------------------------
# Fig. 3


def output_maps(model, sample, *, out_size=None, chunk: int | None = None) -> dict[str, np.ndarray]:
    """The bimodal head's maps of one pair (Fig. 3): mu1, mu2, pi, 1 - pi, entropy h and d.

    Args:
        model: a trained SMDNet with a bimodal head.
        sample: a StereoSample; maps are computed at its GT grid unless ``out_size`` is given.
        out_size: (H, W) output grid.
        chunk: query points per head call.

    Returns:
        dict of float32 (H, W) arrays: ``mu1``, ``mu2`` (input px), ``pi`` (weight of mode 1),
        ``1-pi``, ``b1``, ``b2`` (input px), ``entropy`` (nats, Eq. 7) and ``d`` (Eq. 6 estimate).
    """
    if model.head.output != "bimodal":
        raise ValueError(f"Fig. 3 needs a bimodal head, got output={model.head.output!r}")
    left, right = _batch(sample)
    size = tuple(out_size) if out_size is not None else tuple(sample.disp.shape)
    kw = {} if chunk is None else {"chunk": int(chunk)}
    maps = model.predict(left, right, out_size=size, **kw)
    out = {k: np.asarray(maps[k][0], dtype=np.float32) for k in ("mu1", "mu2", "pi", "b1", "b2")}
    out["1-pi"] = 1.0 - out["pi"]
    out["entropy"] = np.asarray(maps["entropy"][0], dtype=np.float32)
    out["d"] = np.asarray(maps["disparity"][0], dtype=np.float32)
    return out


def plot_fig3(sample, maps: dict[str, np.ndarray], *, title: str = ""):
    """Fig. 3 panels: left image, GT, mu1, mu2, pi, 1 - pi, entropy and the estimate d."""
    from smdnets.plotting import show_maps

    gt = sample.disp.numpy().astype(np.float64).copy()
    gt[~sample.valid.numpy()] = np.nan
    lo, hi = float(np.nanmin(gt)), float(np.nanmax(gt))
    image = sample.left.permute(1, 2, 0).numpy()
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    panels = {
        "left image (input)": image,
        "GT disparity": gt,
        "mu1": maps["mu1"],
        "mu2": maps["mu2"],
        "pi": maps["pi"],
        "1 - pi": maps["1-pi"],
        "entropy h [nats]": maps["entropy"],
        "estimate d (Eq. 6)": maps["d"],
    }
    disp = (lo, hi)
    ranges = {"GT disparity": disp, "mu1": disp, "mu2": disp, "estimate d (Eq. 6)": disp}
    ranges.update({"pi": (0, 1), "1 - pi": (0, 1)})
    cmaps = {"pi": "coolwarm", "1 - pi": "coolwarm", "entropy h [nats]": "viridis"}
    fig = show_maps(panels, ncols=4, cmaps=cmaps, ranges=ranges)
    if title:
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
    return fig


def map_statistics(maps: dict[str, np.ndarray], sample, *, band: int = 3) -> pd.DataFrame:
    """Fig. 3 read quantitatively: the maps on the GT boundary band vs elsewhere.

    Args:
        maps: :func:`output_maps` of ``sample``.
        sample: the StereoSample (GT grid = the maps' grid).
        band: dilation (px) of the GT boundaries (:func:`smdnets.sampling.boundary_mask`).

    Returns:
        DataFrame indexed by region (``boundary band``, ``elsewhere``) with pixels, mean
        entropy (nats), mean mode separation ``|mu1 - mu2|`` (input px), the share of pixels whose
        estimate is mu1, and the EPE of the estimate (input px).
    """
    from smdnets.sampling import boundary_mask, dilate

    valid = sample.valid.numpy()
    near = dilate(boundary_mask(sample.disp, valid=sample.valid), band).numpy() & valid
    err = np.abs(maps["d"] - sample.disp.numpy())
    sep = np.abs(maps["mu1"] - maps["mu2"])
    is_mu1 = np.isclose(maps["d"], maps["mu1"]).astype(float)
    rows = {}
    for name, region in (("boundary band", near), ("elsewhere", valid & ~near)):
        n = int(region.sum())
        values = [maps["entropy"], sep, is_mu1, err]
        means = [float(a[region].mean()) if n else math.nan for a in values]
        rows[name] = dict(zip(["entropy [nats]", "|mu1 - mu2| [px]", "estimate = mu1",
                               "EPE [px]"], means), pixels=n)  # fmt: skip
    return pd.DataFrame(rows).T.rename_axis("region")


# ---------------------------------------------------------------------------------------------
# Fig. 5: multi-resolution predictions and zoom levels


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
    left, right = _batch(sample)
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
        out[float(s)] = arr[0] if isinstance(arr, np.ndarray) else arr[0].numpy()
    return out


def original_prediction(model, run: experiments.Run, sample) -> np.ndarray:
    """The backbone's own disparity at the INPUT resolution (input px), with the run's
    post-processing; nearest upsampling is left to the display (``interpolation="nearest"``)."""
    method, post = method_of(run)
    left, right = _batch(sample)
    out = predict_sample(
        model, left, right, out_size=tuple(left.shape[-2:]), method=method, postprocess_name=post
    )
    return out["disparity"][0].float().numpy()


def zoom_center(
    sample, *, window: int | None = None, threshold: float = 1.0
) -> tuple[float, float]:
    """(x, y) in input px of the ``window``-sized region with the most GT boundary pixels.

    Args:
        sample: a StereoSample (GT at any resolution).
        window: side of the region in input px (default: a quarter of the input height).
        threshold: disparity jump (input px) that marks a boundary.
    """
    from smdnets.sampling import boundary_mask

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
    return fig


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
    return fig


# ---------------------------------------------------------------------------------------------
# Fig. 5: peak memory per output scale, each in a fresh process


def fig5_memory_path(runs_dir=None, profile: str = "cpu") -> Path:
    """Where Fig. 5's memory table goes: ``<runs_dir>/fig5_memory_<profile>.csv``."""
    return experiments.runs_root(runs_dir) / f"fig5_memory_{profile}.csv"


def child_memory(
    *, config: dict, checkpoint: str, inputs: str, scale: float, method: str, chunk: int,
    folder: str, device: str = "cpu",
) -> dict:  # fmt: skip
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
    mp, post = ("smd", "none") if cfg.model.method == "smd" else ("original", cfg.eval.postprocess)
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
            disp = predict_sample(model, left, right, out_size=tuple(left.shape[-2:]),
                                  method=mp, postprocess_name=post)["disparity"]  # fmt: skip
            mm[...] = resize_nearest(disp.float(), tuple(out_size)).cpu().numpy()
            del disp
    seconds = time.perf_counter() - start
    finite = bool(np.isfinite(mm[0, :: max(1, out_size[0] // 64)]).all())
    mm.flush()
    del mm
    path.unlink()
    cuda_peak = torch.cuda.max_memory_allocated() if device.startswith("cuda") else None
    return {"seconds": seconds, "peak_anon": peak.peak, "base_anon": base,
            "ru_maxrss": ru_maxrss_bytes(), "out_size": list(out_size), "finite": finite,
            "cuda_peak": cuda_peak}  # fmt: skip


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

            method = "smd" if run.config.model.method == "smd" else "original"
            for s in scales:
                res = run_child(
                    "smdnets.paper.figures:child_memory",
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
                ho, wo = res["out_size"]
                mib = 2.0**20
                rows.append(
                    {
                        "method": label,
                        "preset": run.config.preset,
                        "scale": float(s),
                        "out_size": f"{ho}x{wo}",
                        "out_mpx": ho * wo / 1e6,
                        "seconds": res["seconds"],
                        "peak_anon_mib": res["peak_anon"] / mib,
                        "delta_anon_mib": (res["peak_anon"] - res["base_anon"]) / mib,
                        "ru_maxrss_mib": res["ru_maxrss"] / mib,
                        "cuda_peak_mib": (
                            res["cuda_peak"] / mib if res["cuda_peak"] is not None else math.nan
                        ),
                        "finite": res["finite"],
                    }
                )
    finally:
        if folder is None:
            shutil.rmtree(scratch, ignore_errors=True)
    df = pd.DataFrame(rows)
    for label in df["method"].unique():
        mine = df["method"] == label
        ref = df.loc[mine & (df["scale"] == 1.0), "peak_anon_mib"]
        df.loc[mine, "vs_x1"] = (
            df.loc[mine, "peak_anon_mib"] / ref.iloc[0] if len(ref) else math.nan
        )
    return df


def memory_peaks(df: pd.DataFrame, method: str = "SMD", column: str = "peak_anon_mib") -> dict:
    """{scale: peak} of one method: the input of ``report.claim_constant_memory``."""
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
        ax1.plot(sel["out_mpx"], sel["ru_maxrss_mib"], ls=":", color=f"C{i}",
                 label=f"{label}: ru_maxrss (incl. mapped output)")  # fmt: skip
        ax2.plot(sel["out_mpx"], sel["seconds"], marker="o", color=f"C{i}", label=label)
    ax1.set(xscale="log", xlabel="output pixels (Mpx)", ylabel="peak memory (MiB)",
            title="peak anonymous RSS (fresh process)")  # fmt: skip
    ax1.set_ylim(bottom=0)
    ax2.set(xscale="log", yscale="log", xlabel="output pixels (Mpx)", ylabel="seconds",
            title="time of one prediction")  # fmt: skip
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------------------
# Figs. 1 and 7: point clouds and flying pixels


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
        return {"focal": cam[0, 0] * sx, "baseline": float(calib["baseline"]),
                "doffs": float(calib.get("doffs", 0.0)) * sx, "cx": cam[0, 2] * sx,
                "cy": cam[1, 2] * sx, "source": "calib.txt"}  # fmt: skip
    return {"focal": float(W), "baseline": 1.0, "doffs": 0.0, "cx": W / 2, "cy": H / 2,
            "source": "nominal (focal = GT width, baseline = 1)"}  # fmt: skip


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
    depth = disparity_to_depth(d_gt, focal=cam["focal"], baseline=cam["baseline"],
                               doffs=cam["doffs"])  # fmt: skip
    if valid is not None:
        depth[~np.asarray(valid, dtype=bool)] = np.inf
    points, index = depth_to_points(depth, focal=cam["focal"], cx=cam["cx"], cy=cam["cy"])
    image = resize_nearest(sample.left, tuple(sample.disp.shape)).permute(1, 2, 0).numpy()
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    colors = (np.clip(image.reshape(-1, 3)[index], 0, 1) * 255).round().astype(np.uint8)
    return points, colors, index


def cloud_comparison(
    models: dict, runs: dict[str, experiments.Run], sample, *, out_dir=None, rel_tol=0.05,
    band=3, camera: dict | None = None,
) -> tuple[pd.DataFrame, dict]:  # fmt: skip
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
    from smdnets.sampling import boundary_mask, dilate

    cam = camera or nominal_camera(sample)
    gt, valid = sample.disp.numpy(), sample.valid.numpy()
    gt_t = torch.from_numpy(gt)
    ok = valid & np.isfinite(gt) & (gt > 0)
    region = (dilate(boundary_mask(gt_t, valid=torch.from_numpy(ok)), band).numpy()) & ok
    preds = {"GT": gt}
    for label, run in runs.items():
        preds[label] = predict_gt(models[label], run, sample)
    rows, clouds = [], {}
    for label, disp in preds.items():
        points, colors, index = point_cloud(disp, sample, camera=cam, valid=ok)
        err = np.abs(disp - gt)
        flying_map = region & (err > rel_tol * np.where(ok, gt, np.inf))
        stats = flying_pixels(disp, gt, valid=ok, rel_tol=rel_tol, band=band)
        path = None
        if out_dir is not None:
            path = write_ply(Path(out_dir) / f"{label.replace(' ', '_')}.ply", points, colors)
        clouds[label] = {"disp": disp, "points": points, "colors": colors, "index": index,
                         "flying": flying_map.ravel()[index], "flying_map": flying_map}  # fmt: skip
        rows.append(
            {
                "method": label,
                "preset": runs[label].config.preset if label in runs else "-",
                "points": len(points),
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
        ax.set(xlabel="X", ylabel="Z (depth)", zlabel="-Y", xlim=(lo[0], hi[0]),
               ylim=(lo[2], hi[2]), zlim=(-hi[1], -lo[1]))  # fmt: skip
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
    return fig
