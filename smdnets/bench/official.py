"""Official-approach references of the ``kernels`` benchmark (:mod:`smdnets.bench.kernels`).

``official_*`` functions are faithful re-implementations (written here, not copied) of the
approach of the official SMD-Nets code (github.com/fabiotosi92/SMD-Nets,
``lib/evaluation_utils.py``, ``lib/utils.py``, ``lib/data/Loader.py``): numpy boolean gathers
for EPE/bad, full-map shifted copies for SEE, a padded-difference edge detector with an OpenCV
dilation and full-grid point generation for DDA, and a 2000-step trapezoid grid in normalised
disparity for the differential entropy. ``fine_entropy`` is a float64 reference integral.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "fine_entropy",
    "official_boundaries",
    "official_dda",
    "official_entropy",
    "official_eval_disp",
    "official_soft_edge_error",
]

# =============================================================================================
# official: re-implementations of the approach of the official SMD-Nets code (numpy / OpenCV)


def official_boundaries(gt: np.ndarray, threshold: float = 1.0, dilation: int = 0) -> np.ndarray:
    """Edge map as the official code builds it (``lib/utils.py``, ``get_boundaries``).

    A pixel is an edge where its disparity differs by more than ``threshold`` from its upper,
    lower, left or right neighbour: four padded full-map difference maps OR-ed together (no
    validity test: the official marks GT 0 as invalid only later, through the mask). With
    ``dilation`` > 0 the float map is dilated by an OpenCV ``dilation x dilation`` box.

    Args:
        gt: (H, W) float32 GT disparity (px).
        threshold: jump (px) defining an edge (official: 1).
        dilation: box size of the dilation (official DDA: 10; SEE: 0).

    Returns:
        (H, W) float32 map of 0/1 (the official keeps it as float for ``gt * edges``).
    """
    import cv2

    up = np.pad(np.abs(gt[1:, :] - gt[:-1, :]) > threshold, ((1, 0), (0, 0)))
    down = np.pad(np.abs(gt[:-1, :] - gt[1:, :]) > threshold, ((0, 1), (0, 0)))
    left = np.pad(np.abs(gt[:, 1:] - gt[:, :-1]) > threshold, ((0, 0), (1, 0)))
    right = np.pad(np.abs(gt[:, :-1] - gt[:, 1:]) > threshold, ((0, 0), (0, 1)))
    edges = (up | down | left | right).astype(np.float32)
    if dilation > 0:
        edges = cv2.dilate(edges, np.ones((dilation, dilation), np.uint8), iterations=1)
    return edges


def official_eval_disp(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray):
    """EPE and bad-1/2/3 the official way (``eval_disp``): boolean gather, then reductions.

    ``|gt[mask] - pred[mask]|`` materialises the valid pixels once; EPE is its mean and bad-D
    is ``100 * count(err > D) / count(mask)`` (paper: EPE sigma(D)).

    Args:
        pred, gt: (H, W) float32 disparities (px); mask: (H, W) bool valid pixels.

    Returns:
        (epe px, bad1 %, bad2 %, bad3 %); zeros when no pixel is valid (official rule).
    """
    n = int(mask.sum())
    if n == 0:
        return 0.0, 0.0, 0.0, 0.0
    err = np.abs(gt[mask] - pred[mask])
    return (float(err.mean()), *(100.0 * float((err > t).sum()) / n for t in (1.0, 2.0, 3.0)))


def _official_shift(a: np.ndarray, dy: int, dx: int, fill: float = 0.0) -> np.ndarray:
    """Full-map copy of ``a`` moved by (dy, dx) with ``fill`` entering at the border (np.roll)."""
    out = np.roll(a, dx, axis=1)
    if dx > 0:
        out[:, :dx] = fill
    elif dx < 0:
        out[:, dx:] = fill
    out = np.roll(out, dy, axis=0)
    if dy > 0:
        out[:dy, :] = fill
    elif dy < 0:
        out[dy:, :] = fill
    return out


def official_soft_edge_error(pred, gt, mask, k: int = 3, threshold: float = 1.0) -> float:
    """SEE_k the official way (``eval_edges`` / ``soft_edge_error``), incl. edge detection.

    ``SEE_k(p) = min_{q in N_k(p)} |gt(q) - pred(p)|`` computed for EVERY pixel as the
    minimum over k^2 full-map shifted copies of ``gt`` (zero-filled at the border, as the
    official code does), then averaged over the valid edge pixels.

    Args:
        pred, gt: (H, W) float32 (px); mask: (H, W) bool valid GT; k: odd window (3 or 5).

    Returns:
        mean SEE_k over valid edge pixels (0 when there is none, the official rule).
    """
    edges = official_boundaries(gt, threshold) > 0
    sel = mask & edges
    if not sel.any():
        return 0.0
    r = k // 2
    diffs = [
        np.abs(_official_shift(gt, dy, dx) - pred)
        for dy in range(-r, r + 1)
        for dx in range(-r, r + 1)
    ]
    return float(np.minimum.reduce(diffs)[sel].mean())


def official_dda(gt: np.ndarray, n: int, rho: int = 10, threshold: float = 1.0, rng=None):
    """DDA sampling the official way (``Loader.sampling``, ``sampling == "dda"``).

    Edge map dilated by an OpenCV ``rho x rho`` box; the sub-pixel grid of EVERY pixel is
    generated twice (for ``gt * (1 - edges)`` and ``gt * edges``), each point reads its GT by
    rounding to the nearest pixel and points with GT 0 (invalid, or outside the region) are
    dropped; then ``n // 2`` points are drawn from each set with ``np.random.choice``.

    Args:
        gt: (H, W) float32 GT disparity (px, 0 = invalid); n: points; rho: dilation (px).
        rng: numpy Generator (default: a fresh one).

    Returns:
        (n, 3) float32 rows (u, v, d): first the band points, then the others.
    """
    rng = np.random.default_rng() if rng is None else rng
    h, w = gt.shape
    edges = official_boundaries(gt, threshold, rho)
    v_grid, u_grid = np.mgrid[0:h, 0:w]
    u_grid, v_grid = u_grid.ravel().astype(np.float64), v_grid.ravel().astype(np.float64)

    def coords(region_gt):
        u = u_grid + rng.random(u_grid.size)
        v = v_grid + rng.random(v_grid.size)
        d = region_gt[
            np.clip(np.rint(v).astype(np.int64), 0, h - 1),
            np.clip(np.rint(u).astype(np.int64), 0, w - 1),
        ]
        keep = np.nonzero(d)
        return np.stack((u[keep], v[keep], d[keep]), axis=-1)

    others = coords(gt * (1.0 - edges))
    band = coords(gt * edges)
    if band.shape[0] == 0:
        everything = coords(gt)
        return everything[rng.choice(everything.shape[0], n)].astype(np.float32)
    n_band = min(n // 2, int(edges.sum()) // 2)
    pick_b = rng.choice(band.shape[0], n_band)
    pick_o = rng.choice(others.shape[0], n - n_band)
    return np.concatenate([band[pick_b], others[pick_o]], 0).astype(np.float32)


def official_entropy(mu1, b1, mu2, b2, pi, n: int = 2000, lo: float = -1.0, hi: float = 2.0):
    """Differential entropy the official way (``lib/utils.py``, ``differential_entropy``).

    ``h = -int p log p`` (paper Eq. 7) by the trapezoid rule on ``n`` steps of ``[lo, hi]``
    in NORMALISED disparity (d / maxdisp), every pixel evaluated at every grid node; terms
    with ``p < 1e-6`` are set to 0 (the official mask). Error: ~1e-2 nats when a scale is
    close to the grid step (3 / 2000).

    Args:
        mu1, b1, mu2, b2, pi: (H, W) float32 numpy arrays, normalised units; pi weights mode 1.
        n, lo, hi: grid (official: 2000 steps on [-1, 2]).

    Returns:
        (H, W) entropy in nats of the normalised disparity (add ``log(maxdisp)`` for px).
    """
    eps = 1e-6
    step = (hi - lo) / n

    def density(x):
        return pi * 0.5 / b1 * np.exp(-np.abs(x - mu1) / b1) + (1.0 - pi) * 0.5 / b2 * np.exp(
            -np.abs(x - mu2) / b2
        )

    # end nodes as the official sums them: p / 2 (not p log p / 2), both ~0 on [-1, 2]
    total = 0.5 * (density(lo) + density(hi))
    for k in range(1, n):
        p = density(lo + k * step)
        term = p * np.log(np.maximum(p, eps))
        term[p < eps] = 0.0
        total = total + term
    return -step * total


def fine_entropy(mu1: float, b1: float, mu2: float, b2: float, pi: float, n: int = 400_001):
    """Accuracy reference for one pixel: float64 trapezoid of ``-p log p`` (Eq. 7), n nodes.

    The grid spans ``[min(mu_k - 40 b_k), max(mu_k + 40 b_k)]`` (mass outside < 1e-17), with
    ``log p`` by logaddexp so that no node underflows; with >= 400 nodes per scale the rule's
    error is ~1e-7 nats.
    """
    lo = min(mu1 - 40 * b1, mu2 - 40 * b2)
    hi = max(mu1 + 40 * b1, mu2 + 40 * b2)
    x = np.linspace(lo, hi, max(n, int(400 * (hi - lo) / min(b1, b2))))
    la1 = math.log(max(pi, 1e-6)) - math.log(2 * b1) - np.abs(x - mu1) / b1
    la2 = math.log1p(-min(pi, 1 - 1e-6)) - math.log(2 * b2) - np.abs(x - mu2) / b2
    lp = np.logaddexp(la1, la2)
    f = -np.exp(lp) * lp
    return float(np.sum((f[1:] + f[:-1]) * 0.5 * np.diff(x)))
