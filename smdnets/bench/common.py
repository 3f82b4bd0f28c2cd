"""What the benchmarks of ``smdnets bench`` share: printed columns, scratch folders, inputs.

The benchmarks are :mod:`smdnets.bench.model` (SMD head, training vs GT resolution, end to end),
:mod:`smdnets.bench.predict` (dense prediction vs output size) and :mod:`smdnets.bench.data`
(sampling and metrics at 4K, data loading); the runner is :mod:`smdnets.bench.runner`. Each
``bench_<name>(ctx)`` returns ``(table, notes)``: a pandas DataFrame (one row per measured
configuration, times in seconds) and a list of lines saying how it was measured. Reference
implementations ("straightforward" formulations used as baselines) are defined next to the
benchmark that uses them, and are checked for numeric agreement in the same run.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "CPU_HIDDEN",
    "DISPLAY",
    "PAPER_HIDDEN",
    "cleanup",
    "close_outputs",
    "median_of",
    "piecewise_disparity",
    "random_mixture",
    "scratch_dir",
    "to_mib",
]

#: Columns printed per benchmark (the CSV files hold all columns).
DISPLAY = {
    "head": [
        "impl",
        "pass",
        "points",
        "median_s",
        "points_per_s",
        "gflops",
        "frac_of_matmul",
        "ratio_ref_over_smd",
        "max_abs_diff",
    ],
    "predict": [
        "method",
        "chunk",
        "scale",
        "out_size",
        "out_mpx",
        "median_s",
        "s_per_mpx",
        "peak_anon_mib",
        "delta_anon_mib",
        "ru_maxrss_mib",
        "vs_x1",
        "note",
    ],
    "train_gt": [
        "gt_scale",
        "gt_size",
        "points",
        "step_median_s",
        "sampling_median_s",
        "ratio_vs_x1",
    ],
    "sampling": [
        "op",
        "size",
        "impl",
        "median_s",
        "ref_s",
        "ref_measured_on",
        "speedup",
        "max_abs_diff",
        "agree",
    ],
    "data": ["what", "format", "profile", "median_s", "pairs_per_s", "step_s", "data_over_step"],
    "train_profile": [
        "preset",
        "impl",
        "step_ms",
        "steps_per_s",
        "speedup",
        "conv_fwd",
        "conv_bwd",
        "head_matmul",
        "batch_norm",
        "optimizer",
        "batch",
        "other",
        "loss_max_abs_diff",
    ],
    "e2e": [
        "backbone",
        "profile",
        "via",
        "it_per_s",
        "s_per_it",
        "infer_ms_x1",
        "infer_ms_x4",
        "infer_ms_original",
    ],
    "kernels": [
        "name",
        "variant",
        "size",
        "seconds",
        "ratio_vs_official",
        "ratio_vs_previous",
        "target",
        "target_met",
        "max_abs_diff_vs_previous",
        "check",
    ],
    "full_predict": [
        "impl",
        "scale",
        "out_size",
        "chunk",
        "median_s",
        "official_s",
        "time_vs_official",
        "time_vs_previous",
        "peak_rss_gib",
        "official_peak_gib",
        "peak_vs_x1",
        "max_abs_diff_px",
    ],
    "full_train": [
        "impl",
        "input",
        "gt_size",
        "points",
        "median_s",
        "official_s",
        "time_vs_official",
        "target_s",
        "peak_rss_gib",
    ],
    "precision": [
        "metric",
        "float32",
        "bfloat16",
        "mean_diff",
        "rel_diff_pct",
        "max_abs_diff_per_image",
        "pixels_over_1px_pct",
        "images",
    ],
}

PAPER_HIDDEN = (1024, 512, 256, 128)
CPU_HIDDEN = (256, 128, 64)


def to_mib(b: float) -> float:
    return b / 2**20


def median_of(ts) -> float:
    return statistics.median(ts)


def scratch_dir(ctx, name: str) -> Path:
    """A per-run temporary folder (removed by the runner)."""
    root = getattr(ctx, "scratch_dir", None)
    if root is None:
        root = Path(tempfile.mkdtemp(prefix="smdnets-bench-"))
        ctx.scratch_dir = root
    path = root / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def close_outputs(mm: dict, folder: Path, pattern: str) -> bool:
    """Flush and drop the memory-mapped outputs of one prediction and delete their files.

    Returns whether the disparity is finite (checked on every 64th row: the files are large).
    """
    disp = mm["disparity"]
    finite = bool(np.isfinite(disp[0, :: max(1, disp.shape[1] // 64)]).all())
    for k in list(mm):
        mm[k].flush()
        del mm[k]
    for p in folder.glob(pattern):
        p.unlink()
    return finite


def cleanup(ctx) -> None:
    """Remove the temporary folder of a run."""
    root = getattr(ctx, "scratch_dir", None)
    if root is not None:
        shutil.rmtree(root, ignore_errors=True)
        ctx.scratch_dir = None


def piecewise_disparity(h: int, w: int, *, objects: int = 24, seed: int = 0) -> np.ndarray:
    """A float32 (h, w) disparity map with depth discontinuities (input px, 2..190).

    Slanted background plane plus rectangles, discs and thin bars, each a slanted plane (the
    structure of the synthetic benchmark, without rendering images).
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = xx / w, yy / h
    disp = (20 + 30 * u + 10 * v).astype(np.float32)
    for k in range(objects):
        base, gx, gy = rng.uniform(30, 170), rng.uniform(-10, 10), rng.uniform(-10, 10)
        plane = base + gx * u + gy * v
        cx, cy = rng.uniform(0, 1), rng.uniform(0, 1)
        kind = k % 3
        if kind == 0:
            rw, rh = rng.uniform(0.03, 0.2), rng.uniform(0.03, 0.2)
            m = (np.abs(u - cx) < rw) & (np.abs(v - cy) < rh)
        elif kind == 1:
            r = rng.uniform(0.02, 0.12)
            m = (u - cx) ** 2 + ((v - cy) * h / w) ** 2 < r**2
        else:  # thin bar, 2-6 px wide
            m = (np.abs(u - cx) < rng.uniform(1, 3) / w) & (np.abs(v - cy) < 0.3)
        disp = np.where(m & (plane > disp), plane, disp)
    return np.minimum(disp, 190.0).astype(np.float32)


def random_mixture(h: int, w: int, seed: int = 0):
    """Bimodal MixtureParams (h, w) like a network's output: most pixels have overlapping modes.

    mu1 ~ U(0, 192) px; 60 % of pixels mu2 = mu1 + N(0, 2), 40 % mu2 ~ U(0, 192);
    b1, b2 ~ U(0.5, 5) px; pi ~ U(0.05, 0.95).
    """
    from smdnets.mixture import MixtureParams

    g = torch.Generator().manual_seed(seed)
    n = h * w
    mu1 = torch.rand(n, generator=g) * 192
    far = torch.rand(n, generator=g) < 0.4
    mu2 = torch.where(far, torch.rand(n, generator=g) * 192, mu1 + 2 * torch.randn(n, generator=g))
    b1 = 0.5 + 4.5 * torch.rand(n, generator=g)
    b2 = 0.5 + 4.5 * torch.rand(n, generator=g)
    pi = 0.05 + 0.9 * torch.rand(n, generator=g)
    return MixtureParams(*(t.view(h, w) for t in (mu1, b1, mu2, b2, pi)))
