"""The data of the 1D toy of Fig. 2 (:mod:`smdnets.paper.figures.fig2_toy`): a disparity step along
one row, random continuous samples of it, and the fixed smooth feature of the row coordinate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["ToyStep", "fourier_features", "make_step"]


@dataclass(frozen=True)
class ToyStep:
    """A disparity step along one row, x in [0, 1], disparities in px.

    Args:
        x0: position of the discontinuity in [0, 1] (row-width units).
        d_left: background disparity at x = 0 (px).
        d_right: foreground disparity at x = x0 (px).
        slope_left, slope_right: slants of the two segments in px per unit x.
        noise: standard deviation (px) of the Gaussian noise added to training samples.
    """

    x0: float = 0.53
    d_left: float = 10.0
    d_right: float = 30.0
    slope_left: float = 0.0
    slope_right: float = 0.0
    noise: float = 0.0

    def surfaces(self, x: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """Both segments extended over the whole row: (2, N) px (row 0 left, row 1 right)."""
        left = self.d_left + self.slope_left * x
        right = self.d_right + self.slope_right * (x - self.x0)
        stack = torch.stack if isinstance(x, Tensor) else np.stack
        return stack([left, right])

    def __call__(self, x: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """Noise-free GT disparity d(x), same shape as ``x`` (px)."""
        s = self.surfaces(x)
        where = torch.where if isinstance(x, Tensor) else np.where
        return where(x < self.x0, s[0], s[1])


def make_step(
    n: int,
    *,
    x0: float = 0.53,
    d_left: float = 10.0,
    d_right: float = 30.0,
    slope_left: float = 0.0,
    slope_right: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
) -> tuple[Tensor, Tensor, ToyStep]:
    """Random continuous samples of a disparity step along one row.

    Args:
        n: number of samples.
        x0, d_left, d_right, slope_left, slope_right, noise: see :class:`ToyStep`.
        seed: seed of the sample positions and of the noise.

    Returns:
        ``(x, d, step)``: x (n,) float32 uniform in [0, 1) (row-width units), d (n,) float32 px
        (GT plus noise), and the :class:`ToyStep` describing the noise-free GT.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"n must be an int >= 2 (number of samples), got {n!r}")
    if not 0.0 < x0 < 1.0:
        raise ValueError(f"x0 must lie strictly inside (0, 1) (the row), got {x0!r}")
    if noise < 0:
        raise ValueError(f"noise must be a standard deviation >= 0 px, got {noise!r}")
    step = ToyStep(x0, d_left, d_right, slope_left, slope_right, noise)
    gen = torch.Generator().manual_seed(int(seed))
    x = torch.rand(n, generator=gen)
    d = step(x)
    if noise > 0:
        d = d + noise * torch.randn(n, generator=gen)
    return x, d.float(), step


def fourier_features(x: Tensor, bands: int = 6) -> Tensor:
    """Fixed low-bandwidth embedding of the row coordinate: the smooth "backbone feature".

    ``[2x - 1, cos(pi k x), sin(pi k x) for k = 1..bands]``. Frequencies are multiples of pi (not
    2 pi) so the embedding is not periodic on [0, 1]: the row's two ends are unrelated.

    Args:
        x: (...) coordinates in [0, 1] (row-width units).
        bands: number of frequencies; the shortest wavelength is 2 / bands row widths.

    Returns:
        (..., 1 + 2 * bands) features in [-1, 1], same dtype as ``x``.
    """
    if bands < 0:
        raise ValueError(f"bands must be >= 0, got {bands!r}")
    k = torch.arange(1, bands + 1, dtype=x.dtype, device=x.device)
    arg = math.pi * x[..., None] * k
    return torch.cat([2 * x[..., None] - 1, torch.cos(arg), torch.sin(arg)], dim=-1)
