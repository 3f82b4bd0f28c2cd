"""Evaluation at the ground-truth resolution: one row of the paper's metrics per image.

The protocol of the paper: the SMD head is queried densely on the GT grid (3840x2160 for
UnrealStereo4K although the input is 960x540); competitors predict at the input resolution and
are *nearest*-upsampled to the GT grid (Table 4's note). Disparities stay in input px, so the
numbers of every method share one unit. ``resolution="input"`` evaluates instead on the input
grid against the GT sampled at the input pixel centres (Table 3's "eval 960x540" rows).

Methods: ``smd`` (the head's estimate, Eq. 6), ``original`` (the backbone's own regression),
and post-processing of the original output: ``bf`` (weighted median,
:func:`smdnets.postprocess.weighted_median`) and ``sm`` (single-modal weighted average over the
backbone's probability volume, :func:`smdnets.postprocess.single_modal`; with a CE-trained
backbone this is the paper's "CE+SM").
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from tqdm import tqdm  # text bars everywhere: tqdm.auto warns in kernels without ipywidgets

from smdnets import metrics, postprocess, uncertainty
from smdnets.engine.config import PREDICT_METHOD
from smdnets.precision import check_precision

__all__ = [
    "BF_LABELS",
    "METHODS",
    "POSTPROCESS",
    "RESOLUTIONS",
    "evaluate",
    "predict_sample",
    "resize_nearest",
]

#: the prediction methods: what :func:`smdnets.engine.config.predict_method` maps each
#: ``model.method`` (:data:`smdnets.engine.config.METHODS`) to.
METHODS = tuple(dict.fromkeys(PREDICT_METHOD.values()))
POSTPROCESS = ("none", "bf", "sm")
RESOLUTIONS = ("gt", "input")
#: Disparity labels of the BF weighted median (Ma et al. filter one label slice each).
BF_LABELS = 128


def _check(name: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ValueError(f"unknown {name} {value!r}; valid: {list(valid)}")


def resize_nearest(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Nearest resampling of (..., h, w) maps by pixel centres (``nearest-exact``).

    Under the package convention (pixel j covers [j, j+1)) an output pixel takes the value of
    the input pixel that contains its centre, for any (also non-integer) factor.
    """
    lead = x.shape[:-2]
    flat = x.reshape(-1, 1, *x.shape[-2:])
    dtype = flat.dtype
    out = F.interpolate(flat.float(), size=tuple(size), mode="nearest-exact")
    return out.to(dtype).reshape(*lead, *size)


def predict_sample(
    model,
    left: torch.Tensor,
    right: torch.Tensor | None,
    *,
    out_size: tuple[int, int],
    method: str = "smd",
    postprocess_name: str = "none",
    chunk: int | None = None,
    chunk_bytes: int | None = None,
    with_entropy: bool = False,
    bf_kw: dict | None = None,
    precision: str = "float32",
) -> dict[str, torch.Tensor]:
    """Dense prediction of one method for a batch, on an (H_out, W_out) grid.

    Args:
        model: an :class:`smdnets.model.SMDNet` (its backbone gives the original outputs).
        left, right: (B, C, h, w) input images in [0, 1] (right None for monocular).
        out_size: output grid (H_out, W_out), output px.
        method: ``smd`` or ``original``.
        postprocess_name: ``none``, ``bf`` or ``sm`` (original method only).
        chunk: points per head call (smd); default: from ``chunk_bytes``.
        chunk_bytes: activation bytes per head call (smd; default
            :data:`smdnets.query.DEFAULT_CHUNK_BYTES`); give chunk or chunk_bytes.
        with_entropy: also return the entropy map (smd, probabilistic heads).
        bf_kw: keyword arguments of :func:`smdnets.postprocess.weighted_median`.
        precision: ``"float32"`` or ``"bfloat16"`` (smd only; :mod:`smdnets.precision`).

    Returns:
        dict with ``disparity`` (B, H_out, W_out) in input px, and ``entropy`` when asked.
    """
    _check("method", method, METHODS)
    _check("postprocess", postprocess_name, POSTPROCESS)
    if method != "smd" and check_precision(precision) != "float32":
        raise ValueError(f"precision {precision!r} applies to method='smd' only")
    if method == "smd":
        if postprocess_name != "none":
            raise ValueError("post-processing (bf, sm) applies to method='original' only")
        keys = ["disparity"]
        if with_entropy and model.head.output != "disparity":
            keys.append("entropy")
        maps = model.predict(
            left, right, out_size=out_size, chunk=chunk, chunk_bytes=chunk_bytes, keys=keys,
            precision=precision,
        )  # fmt: skip
        return {k: torch.as_tensor(v) for k, v in maps.items()}
    disp, logits = model.original_outputs(left, right)
    if postprocess_name == "sm":
        if logits is None:
            raise ValueError(f"{type(model.backbone).__name__} has no cost volume for SM")
        disp = postprocess.single_modal(logits, dim=1)
    elif postprocess_name == "bf":
        guide = left.mean(dim=1) if left.shape[1] > 1 else left[:, 0]
        # network output is continuous: quantise it to BF_LABELS labels between its min and max
        options = {"num_labels": BF_LABELS, **(bf_kw or {})}
        disp = torch.stack(
            [postprocess.weighted_median(d, g, **options) for d, g in zip(disp, guide)]
        )
    return {"disparity": resize_nearest(disp, out_size)}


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
        method, postprocess_name: see :func:`predict_sample`.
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
        precision: ``"float32"`` or ``"bfloat16"`` (see :func:`predict_sample`).

    Returns:
        DataFrame with columns name, SEE3_avg, SEE3_s1, SEE3_s2, SEE5_*, EPE_avg, EPE_s1..3,
        n_edges, n_valid, seconds (and AUSE), one row per image.
    """
    _check("resolution", resolution, RESOLUTIONS)
    if len(dataset) == 0:
        raise ValueError("the dataset is empty: nothing to evaluate (check root and split)")
    device = torch.device(device) if device is not None else next(model.parameters()).device
    n = len(dataset) if max_images is None else min(max_images, len(dataset))
    rows = []
    for i in tqdm(range(n), disable=not progress, desc="evaluate"):
        sample = dataset[i]
        left, right, gt, valid, edges = _sample_on(sample, device, resolution)
        start = time.perf_counter()
        out = predict_sample(
            model,
            left,
            right,
            out_size=tuple(gt.shape[-2:]),
            method=method,
            postprocess_name=postprocess_name,
            chunk=chunk,
            chunk_bytes=chunk_bytes,
            with_entropy=with_uncertainty,
            bf_kw=bf_kw,
            precision=precision,
        )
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
