"""bfloat16 against float32 on a TRAINED model: what the opt-in precision changes in the metrics.

The full-width benchmarks (:mod:`smdnets.bench.fullwidth`) time ``precision="bfloat16"`` with
random weights, where untrained batch-norm statistics leave the activations unnormalised and the
rounding differences are an upper bound. Here the shipped checkpoint (the ``cpu``-profile
``psm-bimodal-dda10`` model, :func:`smdnets.engine.predict.shipped_checkpoint`) is evaluated on
generated test pairs of its profile with both precisions through the evaluation code
(:func:`smdnets.engine.evaluate.evaluate`, GT resolution): the paper's metrics of both, their
differences per image, and the largest per-pixel difference of the disparity. Part of
``smdnets bench`` (runner: :mod:`smdnets.bench.runner`).
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import torch

from smdnets.bench.data import profile_data

__all__ = [
    "bench_precision",
]

_METRICS = ("EPE_avg", "EPE_s1", "EPE_s3", "SEE3_avg", "SEE5_avg")


def _pixel_differences(model, dataset, n: int, precision: str) -> dict[str, float]:
    """Per-pixel abs(output(precision) - output(float32)) over the first ``n`` pairs on the GT
    grid, input px: ``max`` / ``mean`` / ``over_1px_pct`` of the disparity (the mode, Eq. 6) and
    ``max_modes``, the largest difference of mu1 or mu2 (the modes themselves)."""
    keys = ["disparity", "mu1", "mu2"]
    worst, total, over, count, worst_modes = 0.0, 0.0, 0, 0, 0.0
    for i in range(n):
        sample = dataset[i]
        left = sample.left[None]
        right = None if sample.right is None else sample.right[None]
        size = tuple(sample.disp.shape[-2:])
        ref = model.predict(left, right, out_size=size, keys=keys)
        got = model.predict(left, right, out_size=size, keys=keys, precision=precision)
        diff = (got["disparity"] - ref["disparity"]).abs()
        worst = max(worst, float(diff.max()))
        total += float(diff.sum())
        over += int((diff > 1.0).sum())
        count += diff.numel()
        for k in ("mu1", "mu2"):
            worst_modes = max(worst_modes, float((got[k] - ref[k]).abs().max()))
    return {
        "max": worst,
        "mean": total / max(count, 1),
        "over_1px_pct": 100.0 * over / max(count, 1),
        "max_modes": worst_modes,
    }


def bench_precision(ctx):
    """Metrics of the shipped model in float32 and bfloat16 on generated test pairs."""
    from smdnets.engine.config import override
    from smdnets.engine.evaluate import evaluate
    from smdnets.engine.predict import load_model_from_checkpoint
    from smdnets.engine.training_data import build_dataset
    from smdnets.precision import native_bf16

    n_test = ctx.pick(20, 8, 2)
    model, config = load_model_from_checkpoint(None)
    root = profile_data(ctx, config.profile, train=1, test=n_test)
    config = override(config, {"data.dataset": "unrealstereo4k", "data.root": str(root)})
    dataset = build_dataset(config)
    n = min(n_test, len(dataset))
    tables, seconds = {}, {}
    for precision in ("float32", "bfloat16"):
        start = time.perf_counter()
        tables[precision] = evaluate(model, dataset, max_images=n, precision=precision)
        seconds[precision] = time.perf_counter() - start
    ref, low = tables["float32"], tables["bfloat16"]
    rows = []
    for metric in _METRICS:
        if metric not in ref:
            continue
        diff = low[metric] - ref[metric]
        rows.append(
            {
                "metric": metric,
                "float32": float(ref[metric].mean()),
                "bfloat16": float(low[metric].mean()),
                "mean_diff": float(diff.mean()),
                "rel_diff_pct": 100.0 * float(diff.mean()) / float(ref[metric].mean()),
                "max_abs_diff_per_image": float(diff.abs().max()),
                "images": n,
                "pixels_over_1px_pct": np.nan,
            }
        )
    px = _pixel_differences(model, dataset, n, "bfloat16")
    rows.append(
        {
            "metric": "disparity px (per pixel)",
            "float32": np.nan,
            "bfloat16": np.nan,
            "mean_diff": px["mean"],
            "rel_diff_pct": np.nan,
            "max_abs_diff_per_image": px["max"],
            "images": n,
            "pixels_over_1px_pct": px["over_1px_pct"],
        }
    )
    rows.append(
        {
            "metric": "mu1, mu2 px (per pixel)",
            "float32": np.nan,
            "bfloat16": np.nan,
            "mean_diff": np.nan,
            "rel_diff_pct": np.nan,
            "max_abs_diff_per_image": px["max_modes"],
            "images": n,
            "pixels_over_1px_pct": np.nan,
        }
    )
    rows.append(
        {
            "metric": "evaluation seconds",
            "float32": seconds["float32"],
            "bfloat16": seconds["bfloat16"],
            "mean_diff": seconds["bfloat16"] - seconds["float32"],
            "rel_diff_pct": 100.0 * (seconds["bfloat16"] / seconds["float32"] - 1.0),
            "max_abs_diff_per_image": np.nan,
            "images": n,
            "pixels_over_1px_pct": np.nan,
        }
    )
    in_size = tuple(dataset[0].left.shape[-2:])
    gt_size = tuple(dataset[0].disp.shape[-2:])
    notes = [
        f"the shipped checkpoint ({config.preset}, {config.profile} profile: the width of that "
        f"profile, not the full-width network) on {n} generated test pairs of its profile "
        f"(input {in_size[0]}x{in_size[1]}, GT {gt_size[0]}x{gt_size[1]}), evaluated at GT "
        "resolution by smdnets.engine.evaluate with precision='float32' and 'bfloat16'; "
        f"{torch.get_num_threads()} thread(s).",
        "mean_diff = mean over images of (bfloat16 - float32) of the per-image metric; "
        "max_abs_diff_per_image = the largest per-image |difference|; the 'disparity px' row: "
        "|disparity(bfloat16) - disparity(float32)| over every GT pixel of the same pairs "
        "(mean, max, and pixels_over_1px_pct: the share that moves by more than 1 px); the "
        "'mu1, mu2' row: the largest per-pixel difference of the two modes themselves. "
        + (
            "Both modes move by less than 1 px, so every larger move of the disparity is a "
            "pixel where the mode of Eq. 6 switches between mu1 and mu2 (the two modes weigh "
            "almost the same there)."
            if px["max_modes"] < 1.0
            else "The modes themselves move by 1 px or more somewhere."
        ),
        f"native bfloat16 on this CPU (AMX / AVX512-BF16): {native_bf16()}; the seconds row "
        "includes the metrics at GT resolution, which do not change with the precision.",
    ]
    return pd.DataFrame(rows), notes
