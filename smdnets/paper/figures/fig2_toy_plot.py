"""Fig. 2 drawn: L1 regression bleeding across the step beside the mixture's jumping mode.

The fits it draws are :func:`smdnets.paper.figures.fig2_toy.fit_toy`'s
(:class:`~smdnets.paper.figures.fig2_toy.ToyResult`).
"""

from __future__ import annotations

import numpy as np

from smdnets.paper.figures.fig2_toy import ToyResult

__all__ = ["plot_toy"]


def _zoom(ax, r: ToyResult, styles, names, ylim, half: float = 0.04) -> None:
    """Inset (lower right) magnifying x0 +- half, where the bleeding happens."""
    ins = ax.inset_axes([0.56, 0.05, 0.42, 0.4])
    ins.plot(r.x, r.gt, "k-", lw=1)
    for style, name in zip(styles, names):
        ins.plot(r.x, getattr(r, name), style, lw=1.5)
    ins.set_xlim(r.step.x0 - half, r.step.x0 + half)
    ins.set_ylim(*ylim)
    ins.tick_params(labelsize=7)
    ax.indicate_inset_zoom(ins, edgecolor="0.4")


def plot_toy(l1_result: ToyResult, bimodal_result: ToyResult, *, tol: float = 1.0):
    """Fig. 2: (a) L1 regression bleeds across the step, (b) the mixture's mode jumps.

    Top row: disparity (px) along the row for each fit, with the GT and the training samples;
    in (b) the mixture density p(d | x) in gray, mu1 and mu2 dashed and the Eq. 6 estimate
    solid. Bottom row: (c) ``|estimate - GT|`` (px, log scale) of both fits with ``tol`` marked,
    (d) the mixture weights pi and 1 - pi.

    Args:
        l1_result: :func:`~smdnets.paper.figures.fig2_toy.fit_toy` result with ``kind="l1"``.
        bimodal_result: :func:`~smdnets.paper.figures.fig2_toy.fit_toy` result with
            ``kind="bimodal"``.
        tol: the tolerance (px) used for the bleeding widths in the legend.

    Returns:
        A matplotlib Figure.
    """
    import matplotlib.pyplot as plt

    if l1_result.kind != "l1" or bimodal_result.kind != "bimodal":
        raise ValueError(
            "plot_toy expects (l1_result, bimodal_result), got kinds "
            f"({l1_result.kind!r}, {bimodal_result.kind!r})"
        )
    r1, r2 = l1_result, bimodal_result
    fig, axes = plt.subplots(
        2,
        2,
        figsize=(11, 6.5),
        sharex=True,
        gridspec_kw={"height_ratios": [2.2, 1]},
        constrained_layout=True,
    )
    lo = min(r1.surfaces.min(), r2.surfaces.min())
    hi = max(r1.surfaces.max(), r2.surfaces.max())
    pad = 0.25 * (hi - lo)
    ylim = (lo - pad, hi + pad)

    ax = axes[0, 0]
    ax.scatter(r1.train_x, r1.train_d, s=3, c="0.6", label="training samples")
    ax.plot(r1.x, r1.gt, "k-", lw=1, label="GT")
    w1 = r1.bleeding_width(tol)
    ax.plot(r1.x, r1.estimate, "C3", lw=2, label=f"L1 regression (bleeds over {w1:.3f})")
    ax.set(
        title="(a) regression: a smooth curve interpolates the step",
        ylabel="disparity d [px]",
        ylim=ylim,
    )
    ax.legend(loc="upper left", fontsize=8)
    _zoom(ax, r1, ("C3",), ("estimate",), ylim)

    ax = axes[0, 1]
    dgrid = np.linspace(*ylim, 300)
    dens = r2.density(dgrid)
    ax.imshow(
        np.log1p(dens / dens.max() * 50),
        origin="lower",
        aspect="auto",
        cmap="Greys",
        extent=(0, 1, ylim[0], ylim[1]),
        alpha=0.7,
    )
    ax.plot(r2.x, r2.gt, "k-", lw=1, label="GT")
    ax.plot(r2.x, r2.mu1, "C0--", lw=1.2, label=r"$\mu_1$")
    ax.plot(r2.x, r2.mu2, "C1--", lw=1.2, label=r"$\mu_2$")
    w2 = r2.bleeding_width(tol)
    ax.plot(r2.x, r2.estimate, "C2", lw=2, label=f"mode, Eq. 6 (bleeds over {w2:.3f})")
    ax.set(title="(b) bimodal mixture: smooth parameters, the mode jumps", ylim=ylim)
    ax.legend(loc="upper left", fontsize=8)
    _zoom(ax, r2, ("C0--", "C1--", "C2"), ("mu1", "mu2", "estimate"), ylim)

    ax = axes[1, 0]
    for r, c, name in ((r1, "C3", "L1"), (r2, "C2", "bimodal mode")):
        err = np.abs(r.estimate[None] - r.surfaces).min(axis=0)
        ax.semilogy(r.x, np.maximum(err, 1e-3), c, lw=1.2, label=name)
    ax.axhline(tol, color="k", ls=":", lw=1, label=f"tol = {tol:g} px")
    ax.set(title="(c) distance to the nearest surface", ylabel="px", xlabel="x (row width = 1)")
    ax.legend(loc="upper left", fontsize=8)

    ax = axes[1, 1]
    ax.plot(r2.x, r2.pi, "C0", label=r"$\pi$ (mode 1)")
    ax.plot(r2.x, 1 - r2.pi, "C1", label=r"$1-\pi$ (mode 2)")
    ax.axvline(r2.step.x0, color="k", ls=":", lw=1)
    ax.set(title="(d) mixture weights", ylim=(-0.05, 1.05), xlabel="x (row width = 1)")
    ax.legend(loc="center left", fontsize=8)
    for a in axes.flat:
        a.set_xlim(0, 1)
    from smdnets.figure_style import legible

    return legible(fig)
