"""Evaluation at the ground-truth resolution: one row of the paper's metrics per image.

The protocol of the paper: the SMD head is queried densely on the GT grid (3840x2160 for
UnrealStereo4K although the input is 960x540); competitors predict at the input resolution and
are *nearest*-upsampled to the GT grid (Table 4's note). Disparities stay in input px, so the
numbers of every method share one unit. ``resolution="input"`` evaluates instead on the input
grid against the GT sampled at the input pixel centres (Table 3's "eval 960x540" rows).

Methods: the predictors of :mod:`smdnets.engine.predictors`, ``smd`` (the head's estimate,
Eq. 6), ``original`` (the backbone's own regression), and post-processing of the original
output: ``bf`` (weighted median) and ``sm`` (single-modal average; with a CE-trained backbone
the paper's "CE+SM").
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm  # text bars everywhere: tqdm.auto warns in kernels without ipywidgets

from smdnets import metrics, uncertainty
from smdnets.engine.predictors import (
    BF_LABELS,
    POSTPROCESS,
    PREDICT_METHODS,
    build_predictor,
    resize_nearest,
)

__all__ = [
    "BF_LABELS",
    "METHODS",
    "POSTPROCESS",
    "RESOLUTIONS",
    "evaluate",
    "resize_nearest",
]

#: the prediction methods of the registry (:mod:`smdnets.engine.predictors`): what
#: :func:`smdnets.engine.config.predict_method` maps each ``model.method`` to.
METHODS = PREDICT_METHODS
RESOLUTIONS = ("gt", "input")


def evaluate(
    model,
    dataset,
    *,
    method: str = "smd",
    postprocess_name: str = "none",
    resolution: str = "gt",
    device: str | torch.device | None = None,
    chunk: int | None = None,
    chunk_bytes: int | None = None,
    max_images: int | None = None,
    save_dir: str | Path | None = None,
    with_uncertainty: bool = False,
    bf_kw: dict | None = None,
    progress: bool = False,
    precision: str = "float32",
) -> pd.DataFrame:
    """Per-image metrics of ``model`` on ``dataset`` (the paper's columns, one row per image).

    Args:
        model: an :class:`smdnets.model.SMDNet`.
        dataset: a dataset of :class:`smdnets.data.StereoSample` (GT disp in input px at GT res).
        method, postprocess_name: the predictor (:func:`smdnets.engine.predictors.build_predictor`:
            ``smd``, or ``original`` with ``none``, ``bf`` or ``sm``), checked before any image.
        resolution: ``gt`` (the paper's protocol) or ``input`` (GT sampled at input centres).
        device: where to run (default: the model's device).
        chunk: points per head call; default: from ``chunk_bytes``.
        chunk_bytes: activation bytes per head call (default
            :data:`smdnets.query.DEFAULT_CHUNK_BYTES`).
        max_images: evaluate only the first images.
        save_dir: if given, raw float predictions are written as PFM (``<name>.pfm``, input px)
            and colour maps as PNG.
        with_uncertainty: add ``AUSE`` of the entropy against the error (probabilistic heads).
        bf_kw: options of the BF weighted median.
        progress: show a progress bar.
        precision: ``"float32"`` or ``"bfloat16"`` (smd only; :mod:`smdnets.precision`).

    Returns:
        DataFrame with columns name, SEE3_avg, SEE3_s1, SEE3_s2, SEE5_*, EPE_avg, EPE_s1..3,
        n_edges, n_valid, seconds (and AUSE), one row per image.
    """
    if resolution not in RESOLUTIONS:
        raise ValueError(f"unknown resolution {resolution!r}; valid: {list(RESOLUTIONS)}")
    predictor = build_predictor(
        method=method,
        post_process=postprocess_name,
        chunk=chunk,
        chunk_bytes=chunk_bytes,
        with_entropy=with_uncertainty,
        bf_kw=bf_kw,
        precision=precision,
    )
    if len(dataset) == 0:
        raise ValueError("the dataset is empty: nothing to evaluate (check root and split)")
    device = torch.device(device) if device is not None else next(model.parameters()).device
    n = len(dataset) if max_images is None else min(max_images, len(dataset))
    rows = []
    for i in tqdm(range(n), disable=not progress, desc="evaluate"):
        sample = dataset[i]
        left, right, gt, valid, edges = _sample_on(sample, device, resolution)
        start = time.perf_counter()
        out = predictor(model, left, right, out_size=tuple(gt.shape[-2:])).as_dict()
        seconds = time.perf_counter() - start
        pred = out["disparity"][0].float().cpu()
        row = _image_row(sample.name, pred, out, gt, valid, edges, seconds, with_uncertainty)
        if save_dir is not None:
            _save_prediction(Path(save_dir), sample.name, pred, gt, valid)
        rows.append(row)
    return pd.DataFrame(rows)


def _sample_on(sample, device: torch.device, resolution: str) -> tuple:
    """(left, right, gt, valid, edges): (1, C, h, w) views on ``device``, GT at ``resolution``."""
    left = sample.left[None].to(device)
    right = None if sample.right is None else sample.right[None].to(device)
    gt, valid = sample.disp, sample.valid
    edges = getattr(sample, "edges", None)
    if resolution == "input":
        size = tuple(left.shape[-2:])
        gt, valid = resize_nearest(gt, size), resize_nearest(valid, size)
        edges = None if edges is None else resize_nearest(edges, size)
    return left, right, gt, valid, edges


def _image_row(name, pred, out, gt, valid, edges, seconds, with_uncertainty) -> dict:
    """One image's row: the paper's metrics of ``pred`` (H, W) in input px, seconds, AUSE."""
    row = {
        "name": name,
        **metrics.paper_metrics(pred, gt, valid, edges),
        "seconds": seconds,
    }
    if with_uncertainty and "entropy" in out:
        err = (pred - gt).abs()
        row["AUSE"] = uncertainty.ause(err, out["entropy"][0].cpu(), valid=valid)["ause"]
    return row


def _save_prediction(save_dir: Path, name: str, pred, gt, valid) -> None:
    from smdnets.data.io import write_pfm
    from smdnets.plotting import colorize, save_png

    stem = save_dir / name.replace("/", "_")
    stem.parent.mkdir(parents=True, exist_ok=True)
    write_pfm(stem.with_suffix(".pfm"), pred.numpy())
    finite = gt[valid] if valid.any() else pred.reshape(-1)
    lo, hi = float(finite.min()), float(finite.max())
    save_png(stem.with_name(stem.name + "_disp.png"), colorize(pred, vmin=lo, vmax=hi))
    err = np.where(valid.numpy(), (pred - gt).abs().numpy(), np.nan)
    save_png(stem.with_name(stem.name + "_err.png"), colorize(err, cmap="hot", vmin=0, vmax=4))
