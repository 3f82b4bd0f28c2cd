"""Fig. 3 (method overview): the bimodal head's output maps of one test pair.

:func:`output_maps` of ``psm-bimodal-dda10`` (:data:`FIG3_PRESET`) on one test pair, at the GT
resolution; :func:`plot_fig3` draws them, :func:`map_statistics` reads them on and off the
boundaries. Used by ``notebooks/fig3_method_overview.ipynb``.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from smdnets.paper.figures.runs import batch_of

__all__ = [
    "FIG3_PRESET",
    "map_statistics",
    "output_maps",
    "plot_fig3",
]

#: Fig. 3: the paper's model (PSM backbone, bimodal head, DDA rho = 10).
FIG3_PRESET = "psm-bimodal-dda10"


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
    left, right = batch_of(sample)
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
    from smdnets.figure_style import legible

    return legible(fig)


def map_statistics(maps: dict[str, np.ndarray], sample, *, band: int = 3) -> pd.DataFrame:
    """Fig. 3 read quantitatively: the maps on the GT boundary band vs elsewhere.

    Args:
        maps: :func:`output_maps` of ``sample``.
        sample: the StereoSample (GT grid = the maps' grid).
        band: dilation (px) of the GT boundaries (:func:`smdnets.boundaries.boundary_mask`).

    Returns:
        DataFrame indexed by region (``boundary band``, ``elsewhere``) with pixels, mean
        entropy (nats), mean mode separation ``|mu1 - mu2|`` (input px), the share of pixels whose
        estimate is mu1, and the EPE of the estimate (input px).
    """
    from smdnets.boundaries import boundary_mask, dilate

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
        rows[name] = dict(
            zip(["entropy [nats]", "|mu1 - mu2| [px]", "estimate = mu1", "EPE [px]"], means),
            pixels=n,
        )
    return pd.DataFrame(rows).T.rename_axis("region")
