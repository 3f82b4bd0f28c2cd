"""The 1D toy of Fig. 2: a smooth network cannot jump, a mixture's mode can.

One image row carries a disparity step (background ``d_left`` px left of ``x0``, foreground
``d_right`` px from ``x0`` on, optionally slanted, optionally with a little Gaussian noise). The
row coordinate ``x`` is continuous in ``[0, 1]`` (the row's width is 1; a pixel of a ``W``-px row
is ``1 / W`` wide). A point's feature is a FIXED low-bandwidth Fourier embedding of ``x``
(:func:`~smdnets.paper.figures.fig2_toy_data.fourier_features`, standing in for the bilinearly
interpolated, hence smooth, backbone features of Eq. 3), fed to the real
:class:`smdnets.head.SMDHead` (sine MLP). The head is fitted
to random continuous samples of the row

- ``kind="l1"``: ``output="disparity"`` with the L1 loss on ``d`` (the regression baseline);
- ``kind="bimodal"``: ``output="bimodal"`` with the bimodal Laplacian NLL (Eqs. 4 and 8), and the
  estimate is the mode with the higher density (Eq. 6, :func:`smdnets.mixture.mode`).

Every output of the network is a smooth function of ``x``, so the regressed disparity must pass
through the values between the two surfaces; the mixture's parameters are smooth too, but the
argmax over its two modes switches abruptly. :func:`bleeding_width` measures the length of
``x`` where an estimate is more than ``tol`` px away from every surface: wide for L1, about a
grid step for the mixture. Everything runs on the CPU and is deterministic by ``seed``.

The row (:class:`~smdnets.paper.figures.fig2_toy_data.ToyStep`,
:func:`~smdnets.paper.figures.fig2_toy_data.make_step`) and its feature
(:func:`~smdnets.paper.figures.fig2_toy_data.fourier_features`) are in
:mod:`smdnets.paper.figures.fig2_toy_data`; the figure
(:func:`~smdnets.paper.figures.fig2_toy_plot.plot_toy`) is in
:mod:`smdnets.paper.figures.fig2_toy_plot`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from smdnets.head import SMDHead
from smdnets.losses import bimodal_nll, l1
from smdnets.mixture import MixtureParams, bimodal_log_prob, mode
from smdnets.paper.figures.fig2_toy_data import ToyStep, fourier_features, make_step

__all__ = [
    "KINDS",
    "TOY_PROFILES",
    "ToyResult",
    "bleeding_width",
    "fit_toy",
    "bleeding_table",
]

KINDS = ("l1", "bimodal")

#: Settings per profile (keyword arguments of :func:`fit_toy`). The toy runs on the CPU in every
#: profile: ``tiny`` is a smoke test (about a second per fit; numbers are noise), ``cpu`` the
#: default (10-50 s per fit on 2 shared cores), ``paper`` twice the samples and the steps and a
#: 2048-px row (about 4x ``cpu``). The paper's own head widths (1024, 512, 256, 128) are not
#: needed to show the effect and cost minutes per fit on a CPU.
TOY_PROFILES: dict[str, dict[str, Any]] = {
    "tiny": {"steps": 200, "n": 256, "hidden": (32, 32), "num_eval": 256, "lr": 3e-3},
    "cpu": {"steps": 1500, "n": 1024, "hidden": (64, 64), "num_eval": 1024, "lr": 3e-3},
    "paper": {"steps": 3000, "n": 2048, "hidden": (64, 64), "num_eval": 2048, "lr": 3e-3},
}


@dataclass
class ToyResult:
    """A fitted toy: dense curves on the evaluation grid (numpy, float64).

    Attributes:
        kind: ``"l1"`` or ``"bimodal"``.
        x: (N,) evaluation grid, pixel centres ``(i + 0.5) / N`` (row-width units).
        gt: (N,) noise-free GT disparity (px).
        surfaces: (2, N) the two segments extended over the row (px).
        estimate: (N,) disparity estimate (px): the regressed d, or the mode (Eq. 6).
        mu1, mu2, b1, b2, pi: (N,) mixture parameters (px; pi = weight of mode 1); for ``l1``
            mu1 = estimate and the others are None.
        train_x, train_d: (n,) training samples (row-width units, px).
        loss: (steps,) training loss per step (px for L1, nats for the NLL).
        step: the :class:`ToyStep` GT.
        settings: every argument of :func:`fit_toy` that produced this result.
    """

    kind: str
    x: np.ndarray
    gt: np.ndarray
    surfaces: np.ndarray
    estimate: np.ndarray
    mu1: np.ndarray
    mu2: np.ndarray | None
    b1: np.ndarray | None
    b2: np.ndarray | None
    pi: np.ndarray | None
    train_x: np.ndarray
    train_d: np.ndarray
    loss: np.ndarray
    step: ToyStep
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def grid_step(self) -> float:
        """Spacing of the evaluation grid (row-width units)."""
        return 1.0 / self.x.size

    def bleeding_width(self, tol: float = 1.0) -> float:
        """:func:`bleeding_width` of this estimate against both surfaces (row-width units)."""
        return bleeding_width(self.x, self.estimate, self.surfaces, tol)

    def error_width(self, tol: float = 1.0) -> float:
        """:func:`bleeding_width` against the GT curve itself: also counts a misplaced jump."""
        return bleeding_width(self.x, self.estimate, self.gt, tol)

    def summary(self, tol: float = 1.0) -> dict[str, Any]:
        """One table row: bleeding and error widths (row widths and grid cells), EPE (px)."""
        bleed, err = self.bleeding_width(tol), self.error_width(tol)
        return {
            "fit": self.kind,
            "bleeding width": bleed,
            "bleeding [grid cells]": bleed / self.grid_step,
            "error width": err,
            "error [grid cells]": err / self.grid_step,
            "EPE [px]": float(np.abs(self.estimate - self.gt).mean()),
            "steps": self.settings.get("steps"),
            "seed": self.settings.get("seed"),
        }

    def density(self, d: np.ndarray) -> np.ndarray:
        """Mixture density p(d | x) on the grid, (len(d), N) per px (bimodal only)."""
        if self.kind != "bimodal":
            raise ValueError("density needs a bimodal result (kind='bimodal')")
        params = MixtureParams(
            **{
                k: torch.as_tensor(getattr(self, k))[None, :]
                for k in ("mu1", "b1", "mu2", "b2", "pi")
            }
        )
        dd = torch.as_tensor(np.asarray(d, dtype=np.float64))[:, None].expand(-1, self.x.size)
        return bimodal_log_prob(dd, params.map(lambda t: t.expand_as(dd))).exp().numpy()


def fit_toy(
    kind: str = "bimodal",
    *,
    steps: int = 1500,
    seed: int = 0,
    hidden: tuple[int, ...] = (128, 64),
    n: int = 1024,
    num_eval: int = 1024,
    bands: int = 6,
    lr: float = 3e-3,
    max_disp: float = 40.0,
    scale_floor: float = 0.05,
    spread_init: bool = True,
    **step_kw: Any,
) -> ToyResult:
    """Fit the SMD head to a disparity step with L1 regression or the bimodal NLL.

    Full-batch Adam on ``n`` random continuous samples; the global torch RNG is left untouched
    (the head is initialised inside :func:`torch.random.fork_rng`), so results depend only on
    the arguments.

    Args:
        kind: ``"l1"`` (``SMDHead(output="disparity")`` + L1) or ``"bimodal"``
            (``SMDHead(output="bimodal")`` + bimodal Laplacian NLL, estimate = Eq. 6 mode).
        steps: optimisation steps.
        seed: seeds the samples, the noise and the head's initialisation.
        hidden: hidden widths of the head (sine activations, official init).
        n: number of training samples.
        num_eval: size N of the evaluation grid (pixel centres of an N-px row).
        bands: frequencies of :func:`~smdnets.paper.figures.fig2_toy_data.fourier_features` (the
            input's bandwidth).
        lr: Adam learning rate.
        max_disp: head output range [0, max_disp] px.
        scale_floor: smallest Laplacian scale b (px).
        spread_init: bimodal only: set the output biases of mu1 / mu2 so that both means start
            at the 10th / 90th percentile of the training disparities instead of both at
            max_disp / 2 (a common mixture-density-network initialisation). With identical
            starting means one mode can win everywhere and the other die (b large, weight ~0),
            and the surviving mode then regresses across the step like L1; on the ``cpu``
            setting this happened for some seeds without the spread.
        **step_kw: keyword arguments of :func:`~smdnets.paper.figures.fig2_toy_data.make_step` (x0,
            d_left, d_right, slopes, noise).

    Returns:
        A :class:`ToyResult` with the dense curves on the evaluation grid.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; valid kinds are {list(KINDS)}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    settings = dict(
        kind=kind,
        steps=steps,
        seed=seed,
        hidden=tuple(hidden),
        n=n,
        num_eval=num_eval,
        bands=bands,
        lr=lr,
        max_disp=max_disp,
        scale_floor=scale_floor,
        spread_init=spread_init,
        **step_kw,
    )
    x, d, step = make_step(n, seed=seed, **step_kw)
    lo, hi = (
        float(step.surfaces(np.array([0.0, 1.0])).min()),
        float(step.surfaces(np.array([0.0, 1.0])).max()),
    )
    if lo < 0 or hi > max_disp:
        raise ValueError(
            f"the step's disparities span [{lo:.1f}, {hi:.1f}] px, outside the head's range "
            f"[0, max_disp={max_disp}]; raise max_disp"
        )
    head = _toy_head(
        kind,
        d,
        bands=bands,
        hidden=hidden,
        max_disp=max_disp,
        scale_floor=scale_floor,
        spread_init=spread_init,
        seed=seed,
    )
    losses = _fit_head(head, kind, x, d, bands=bands, steps=steps, lr=lr)
    return _toy_result(
        head, kind, step, x, d, losses, bands=bands, num_eval=num_eval, settings=settings
    )


def _toy_head(kind, d, *, bands, hidden, max_disp, scale_floor, spread_init, seed) -> SMDHead:
    """The head of :func:`fit_toy`, initialised from ``seed`` without touching the global RNG;
    bimodal with ``spread_init``: the two means start at the 10th / 90th percentile of ``d``."""
    output = "disparity" if kind == "l1" else "bimodal"
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        head = SMDHead(
            1 + 2 * bands,
            output=output,
            hidden=tuple(hidden),
            max_disp=max_disp,
            scale_floor=scale_floor,
        )
    if kind == "bimodal" and spread_init:
        q = torch.quantile(d, torch.tensor([0.1, 0.9])).clamp(0.01 * max_disp, 0.99 * max_disp)
        with torch.no_grad():
            # Raw channel order (mu1, mu2, b1, b2, pi); mu = max_disp * sigmoid(raw).
            head.layers[-1].bias[:2] = torch.logit(q / max_disp)
    return head


def _fit_head(head, kind, x, d, *, bands, steps, lr) -> np.ndarray:
    """Full-batch Adam on the samples ``(x, d)``: L1 or the bimodal NLL; the loss per step."""
    feats = fourier_features(x, bands)[None]  # (1, n, F)
    target = d[None]  # (1, n)
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    losses = np.empty(steps)
    for i in range(steps):
        opt.zero_grad(set_to_none=True)
        params = head(feats)
        loss = l1(params.mu1, target) if kind == "l1" else bimodal_nll(params, target)
        loss.backward()
        opt.step()
        losses[i] = loss.item()
    return losses


def _toy_result(head, kind, step, x, d, losses, *, bands, num_eval, settings) -> ToyResult:
    """The fitted head's curves on the ``num_eval`` pixel centres of the row."""
    grid = (torch.arange(num_eval, dtype=torch.float32) + 0.5) / num_eval
    with torch.no_grad():
        params = head(fourier_features(grid, bands)[None]).map(lambda t: t[0].double())
        estimate = mode(params)
    get = lambda name: None if getattr(params, name) is None else getattr(params, name).numpy()  # noqa: E731
    xg = grid.double().numpy()
    return ToyResult(
        kind=kind,
        x=xg,
        gt=np.asarray(step(xg), dtype=np.float64),
        surfaces=np.asarray(step.surfaces(xg), dtype=np.float64),
        estimate=estimate.numpy(),
        mu1=get("mu1"),
        mu2=get("mu2"),
        b1=get("b1"),
        b2=get("b2"),
        pi=get("pi"),
        train_x=x.double().numpy(),
        train_d=d.double().numpy(),
        loss=losses,
        step=step,
        settings=settings,
    )


def bleeding_width(x, estimate, gt, tol: float = 1.0) -> float:
    """Length of the part of the row where the estimate is more than ``tol`` px off every surface.

    Each grid point stands for its cell between the midpoints to its neighbours (the end cells
    are mirrored), so on a uniform grid of spacing h the width is h times the number of points.

    Args:
        x: (N,) increasing coordinates (row-width units, or px: the result has x's units).
        estimate: (N,) disparity estimate (px).
        gt: (N,) one GT curve, or (K, N) K surfaces each evaluated over the whole row (e.g.
            :meth:`~smdnets.paper.figures.fig2_toy_data.ToyStep.surfaces`): a point bleeds when it
            is more than ``tol`` from all K.
        tol: tolerance in px (> 0).

    Returns:
        The bleeding length in units of x (0 when the estimate stays on the surfaces).
    """
    x = np.asarray(x, dtype=np.float64)
    est = np.asarray(estimate, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if x.ndim != 1 or x.size < 2 or est.shape != x.shape:
        raise ValueError(f"x and estimate must be (N,) with N >= 2, got {x.shape} and {est.shape}")
    if gt.ndim == 1:
        gt = gt[None]
    if gt.ndim != 2 or gt.shape[1] != x.size:
        raise ValueError(f"gt must be (N,) or (K, N) with N = {x.size}, got {gt.shape}")
    if not np.all(np.diff(x) > 0):
        raise ValueError("x must be strictly increasing")
    if not tol > 0:
        raise ValueError(f"tol must be > 0 px, got {tol!r}")
    mid = 0.5 * (x[1:] + x[:-1])
    edges = np.concatenate([[x[0] - (mid[0] - x[0])], mid, [x[-1] + (x[-1] - mid[-1])]])
    cells = np.diff(edges)
    # Non-finite estimates count as bleeding (they are on no surface).
    off = ~(np.abs(est[None] - gt) <= tol).any(axis=0)
    return float(cells[off].sum())


def bleeding_table(results, tol: float = 1.0):
    """The quantitative statement of Fig. 2 as a DataFrame, one row per fit.

    Args:
        results: iterable of :class:`ToyResult` (e.g. the L1 and the bimodal fit).
        tol: tolerance in px.

    Returns:
        pandas DataFrame with columns fit, bleeding width (row-width units: the length where the
        estimate is > tol px off BOTH surfaces), bleeding [grid cells], error width (> tol px off
        the GT curve; also counts a misplaced jump), error [grid cells], EPE [px], steps, seed.
    """
    import pandas as pd

    return pd.DataFrame([r.summary(tol) for r in results])
