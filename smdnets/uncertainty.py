"""How well the predicted uncertainty ranks the errors: sparsification curves and AUSE.

Beyond the paper (which shows entropy maps, Fig. 3): if the entropy ``h`` of the bimodal
mixture (:func:`smdnets.mixture.entropy`) is a useful uncertainty, removing the pixels with the
highest ``h`` first should lower the remaining error fastest. The *sparsification curve* is the
mean error of the pixels kept after removing the fraction ``f`` with the highest uncertainty;
the *oracle* curve removes by the true error instead. The area between the two (AUSE, Ilg et
al. 2018) is 0 for a perfect ranking and grows as the ranking gets worse; a random ranking
gives a flat curve.
"""

from __future__ import annotations

import numpy as np

from smdnets.arrays import to_numpy

__all__ = [
    "ause",
    "sparsification_curve",
]


def sparsification_curve(error, uncertainty, *, steps: int = 20, valid=None):
    """Mean remaining error after removing the most uncertain fractions of the pixels.

    Args:
        error: (...) absolute error per pixel (e.g. ``|pred - gt|``, px).
        uncertainty: (...) score of the same shape; higher = less certain (e.g. entropy, nats).
        steps: number of removal fractions, evenly spaced in [0, 1).
        valid: optional bool mask; only these pixels are ranked.

    Returns:
        (fractions (steps,), mean error of the kept pixels (steps,)).
    """
    err, unc = to_numpy(error, np.float64).ravel(), to_numpy(uncertainty, np.float64).ravel()
    if err.shape != unc.shape:
        raise ValueError(
            f"error and uncertainty must have the same size, got {err.size} and {unc.size}"
        )
    keep = np.isfinite(err) & np.isfinite(unc)
    if valid is not None:
        keep &= to_numpy(valid, np.float64).ravel().astype(bool)
    if not keep.any():
        raise ValueError("no valid pixels to rank (all masked out or non-finite)")
    err, unc = err[keep], unc[keep]
    order = np.argsort(-unc, kind="stable")  # most uncertain first
    # suffix means: mean of err[order][k:] for every k, in one pass
    sorted_err = err[order]
    suffix = np.cumsum(sorted_err[::-1])[::-1]
    counts = np.arange(len(err), 0, -1)
    fractions = np.linspace(0.0, 1.0, steps, endpoint=False)
    removed = np.floor(fractions * len(err)).astype(int)
    return fractions, suffix[removed] / counts[removed]


def ause(error, uncertainty, *, steps: int = 20, valid=None) -> dict:
    """Area under the sparsification error: uncertainty curve minus the oracle curve.

    Returns:
        dict with ``ause`` (trapezoid area over the removal fraction, in error units),
        ``fractions``, ``curve``, ``oracle`` and ``random`` (the flat mean-error line).
    """
    fractions, curve = sparsification_curve(error, uncertainty, steps=steps, valid=valid)
    _, oracle = sparsification_curve(error, error, steps=steps, valid=valid)
    gap = curve - oracle
    area = float(np.sum((gap[1:] + gap[:-1]) / 2 * np.diff(fractions)))
    return {
        "ause": area,
        "fractions": fractions,
        "curve": curve,
        "oracle": oracle,
        "random": np.full_like(curve, curve[0]),
    }
