"""The pre-registered rule that turns a paired comparison into *held*, *not held* or *inconclusive*.

Every check of a claim compares two rows of a table on one metric (lower is better), e.g.
"SEE3 of the bimodal head < SEE3 of L1 regression". The reproduced numbers come as arrays
``(n_seeds, n_images)``: runs are paired by seed (same data order) and images are paired across
rows (the same test pairs), so the rule works on paired differences.

The rule (fixed here, before any result is looked at):

1. The effect is the relative difference of the means, ``mean(A) / mean(B) - 1`` (-0.2: A is
   20 % lower), where a row's mean is the mean over seeds of its per-seed image means.
2. Its standard error adds two sources: the spread of the per-seed effects over seeds
   (``var_s / n_seeds``) and the sampling of the test images (a paired bootstrap over images,
   the same resampled images for A and B and every seed).
3. The interval is ``effect +- t * se`` at :data:`LEVEL` (two-sided), ``t`` the Student-t quantile
   with ``n_seeds - 1`` degrees of freedom (normal for one seed, where only the images vary).
4. *less* (A < B): **held** if the interval lies below 0, **not held** if it lies above 0,
   **inconclusive** if it straddles 0. *on par* (A no worse than B within ``tolerance``):
   **held** if the upper end is <= ``tolerance``, **not held** if the lower end is above it.
5. A claim holds if all its checks hold, is not held if any check is not held, is missing if a
   number is missing, and is inconclusive otherwise.

Numbers without replicates (the paper's own table entries, one memory measurement) give a
zero-width interval: the rule then reduces to the comparison of the two numbers, which is how
the paper's own numbers are checked (they all hold there).

For an inconclusive check, :func:`seeds_needed` estimates how many seeds the observed spread
would need for the interval to exclude 0 (a power estimate at the observed effect).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

__all__ = [
    "LEVEL",
    "MAGNITUDES",
    "Check",
    "compare",
    "combine",
    "magnitude",
    "paired_interval",
    "seeds_needed",
    "t_quantile",
]

#: Two-sided level of every interval (fixed before any result).
LEVEL = 0.90

#: Bootstrap replicates over images, and their seed (the verdicts are deterministic).
N_BOOT = 2000
BOOT_SEED = 0

HELD, NOT_HELD, INCONCLUSIVE, MISSING = "held", "not held", "inconclusive", "missing"

#: The readings of :func:`magnitude`, beside the direction verdict.
SMALLER, CONTAINS, LARGER, NO_PAPER = (
    "smaller than the paper's effect",
    "contains the paper's effect",
    "larger than the paper's effect",
    "no paper effect",  # not "n/a": pandas reads that back as NaN
)
MAGNITUDES = (SMALLER, CONTAINS, LARGER, NO_PAPER)


def t_quantile(p: float, df: int) -> float:
    """Quantile ``p`` of Student's t with ``df`` degrees of freedom (``df`` <= 0: the normal).

    Exact for df 1 and 2; the Cornish-Fisher expansion (Abramowitz & Stegun 26.7.5) for df >= 3,
    accurate to ~1e-3 at p = 0.95.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if df <= 0:
        return NormalDist().inv_cdf(p)
    if df == 1:
        return math.tan(math.pi * (p - 0.5))
    if df == 2:
        return (2 * p - 1) / math.sqrt(2 * p * (1 - p))
    z = NormalDist().inv_cdf(p)
    n = float(df)
    return (
        z
        + (z**3 + z) / (4 * n)
        + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * n**2)
        + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * n**3)
        + (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / (92160 * n**4)
    )


def _as_samples(x) -> np.ndarray:
    """(n_seeds, n_images) float array; a scalar becomes (1, 1)."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        a = a.reshape(1, 1)
    elif a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2:
        raise ValueError(f"samples must be (n_seeds, n_images), got shape {a.shape}")
    return a


def paired_interval(a, b, *, level: float = LEVEL) -> dict:
    """Relative effect ``mean(a) / mean(b) - 1`` with its interval (rule steps 1-3).

    Args:
        a, b: per-seed, per-image values of the two rows, ``(n_seeds, n_images)``, paired
            (row i of both is one seed, column j one test pair); NaN entries (an image without
            edges for SEE) are left out of that image mean. Scalars: the paper's numbers.
        level: two-sided level.
    Returns:
        dict with ``effect``, ``lo``, ``hi``, ``n_seeds``, ``n_images``, ``var_seed`` (the
        variance of the per-seed effects, 0 for one seed) and ``var_images`` (the bootstrap
        variance of the effect over images).
    """
    a, b = _as_samples(a), _as_samples(b)
    if a.shape != b.shape:
        raise ValueError(f"paired samples need the same shape, got {a.shape} and {b.shape}")
    n_seeds, n_images = a.shape
    with np.errstate(invalid="ignore", divide="ignore"):
        ma, mb = np.nanmean(a, axis=1), np.nanmean(b, axis=1)
        effect = float(ma.mean() / mb.mean() - 1.0)
        per_seed = ma / mb - 1.0
    var_seed = float(np.var(per_seed, ddof=1)) if n_seeds > 1 else 0.0
    var_images = 0.0
    if n_images > 1:
        rng = np.random.default_rng(BOOT_SEED)
        idx = rng.integers(0, n_images, size=(N_BOOT, n_images))
        # a resample may draw only NaN images (e.g. no edges for SEE): that replicate is NaN
        with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            boot_a = np.nanmean(a[:, idx], axis=2).mean(axis=0)  # (N_BOOT,)
            boot_b = np.nanmean(b[:, idx], axis=2).mean(axis=0)
            boot = boot_a / boot_b - 1.0
        var_images = float(np.nanvar(boot, ddof=1))
    se = math.sqrt(var_seed / n_seeds + var_images)
    half = t_quantile(0.5 + level / 2, n_seeds - 1) * se
    return {
        "mean_a": float(ma.mean()),
        "mean_b": float(mb.mean()),
        "effect": effect,
        "lo": effect - half,
        "hi": effect + half,
        "n_seeds": n_seeds,
        "n_images": n_images,
        "var_seed": var_seed,
        "var_images": var_images,
    }


def seeds_needed(
    effect: float,
    var_seed: float,
    var_images: float,
    *,
    margin: float = 0.0,
    level: float = LEVEL,
    max_seeds: int = 100,
) -> int | None:
    """Seeds for which the interval at the observed spread would exclude ``margin``.

    Args:
        effect: the observed relative effect.
        var_seed: variance of the per-seed effects (from at least 2 seeds).
        var_images: bootstrap variance over images (does not shrink with seeds).
        margin: 0 for *less*, the tolerance for *on par*.
    Returns:
        the smallest number of seeds (2..max_seeds), or None when no number of seeds would do
        (no effect observed, or the image sampling alone is too wide: more test pairs needed).
    """
    gap = abs(effect - margin)
    if not math.isfinite(gap) or gap == 0.0:
        return None
    for n in range(2, max_seeds + 1):
        if t_quantile(0.5 + level / 2, n - 1) * math.sqrt(var_seed / n + var_images) < gap:
            return n
    return None


@dataclass(frozen=True)
class Check:
    """One paired comparison of a claim and its verdict (see the module docstring)."""

    label: str
    verdict: str
    effect: float = float("nan")
    lo: float = float("nan")
    hi: float = float("nan")
    kind: str = "less"  # "less" (A < B) or "par" (A <= B * (1 + tolerance))
    tolerance: float = 0.0
    n_seeds: int = 0
    n_images: int = 0
    seeds_needed: int | None = None
    mean_a: float = float("nan")
    mean_b: float = float("nan")
    var_seed: float = float("nan")
    var_images: float = float("nan")

    def describe(self) -> str:
        """``label: 1.13 vs 1.29, -12.3 % [-20.1, -4.5] -> held`` (means, relative effect and
        its 90 % interval)."""
        if self.verdict == MISSING:
            return f"missing: {self.label}"
        if self.lo == self.hi:
            core = f"{100 * self.effect:+.1f} %"
        else:
            core = f"{100 * self.effect:+.1f} % [{100 * self.lo:+.1f}, {100 * self.hi:+.1f}]"
        tol = f", tolerance +{100 * self.tolerance:.0f} %" if self.kind == "par" else ""
        more = ""
        if self.verdict == INCONCLUSIVE and self.n_seeds > 1:
            more = (
                f"; ~{self.seeds_needed} seeds would decide it"
                if self.seeds_needed
                else "; more seeds alone would not decide it"
            )
        means = f"{self.mean_a:.2f} vs {self.mean_b:.2f}, "
        return f"{self.label}: {means}{core}{tol} -> {self.verdict}{more}"


def compare(a, b, label: str, *, kind: str = "less", tolerance: float = 0.0) -> Check:
    """The verdict of one check: A lower than B (``kind="less"``) or on par (``"par"``).

    Args:
        a, b: the two rows' values: ``(n_seeds, n_images)`` arrays, or scalars (the paper's
            numbers), or None when missing.
        label: what is compared, e.g. ``"SEE3 bimodal vs L1"``.
        kind: ``"less"`` or ``"par"``.
        tolerance: relative tolerance of ``"par"`` (A may exceed B by this fraction).
    """
    if kind not in ("less", "par"):
        raise ValueError(f"kind must be 'less' or 'par', got {kind!r}")
    if a is None or b is None:
        return Check(label, MISSING, kind=kind, tolerance=tolerance)
    ci = paired_interval(a, b)
    margin = tolerance if kind == "par" else 0.0
    if not all(math.isfinite(ci[k]) for k in ("effect", "lo", "hi")):
        return Check(label, MISSING, kind=kind, tolerance=tolerance)
    if kind == "less":
        verdict = HELD if ci["hi"] < 0 else NOT_HELD if ci["lo"] > 0 else INCONCLUSIVE
        if ci["lo"] == ci["hi"] == 0.0:
            verdict = NOT_HELD  # equal numbers: A is not lower
    else:
        verdict = HELD if ci["hi"] <= margin else NOT_HELD if ci["lo"] > margin else INCONCLUSIVE
    needed = None
    if verdict == INCONCLUSIVE and ci["n_seeds"] > 1:
        needed = seeds_needed(ci["effect"], ci["var_seed"], ci["var_images"], margin=margin)
    return Check(
        label,
        verdict,
        effect=ci["effect"],
        lo=ci["lo"],
        hi=ci["hi"],
        kind=kind,
        tolerance=tolerance,
        n_seeds=ci["n_seeds"],
        n_images=ci["n_images"],
        seeds_needed=needed,
        mean_a=ci["mean_a"],
        mean_b=ci["mean_b"],
        var_seed=ci["var_seed"],
        var_images=ci["var_images"],
    )


def combine(checks: list[Check]) -> str:
    """A claim's verdict from its checks (rule step 5)."""
    verdicts = [c.verdict for c in checks]
    if not verdicts or MISSING in verdicts:
        return MISSING
    if NOT_HELD in verdicts:
        return NOT_HELD
    if all(v == HELD for v in verdicts):
        return HELD
    return INCONCLUSIVE


def magnitude(lo: float, hi: float, paper_effect: float) -> str:
    """Does the reproduced interval contain the paper's own effect, or exclude it on one side?

    The "small telescopes" reading of a replication (Simonsohn 2015), reported beside the
    direction verdict of :func:`compare` (which it does not change): an interval that excludes
    zero may still exclude the paper's effect too, e.g. DDA lowers SEE here but by less than in
    the paper.

    Args:
        lo, hi: the reproduced relative effect's interval (``mean(A) / mean(B) - 1``).
        paper_effect: the same relative effect on the paper's printed numbers.

    Returns:
        :data:`SMALLER` (the interval lies between zero's side and the paper's effect, i.e. on
        zero's side of it), :data:`CONTAINS`, :data:`LARGER` (beyond it, away from zero), or
        :data:`NO_PAPER` when the paper's effect is zero, unknown or the interval is missing.
    """
    if not all(math.isfinite(v) for v in (lo, hi, paper_effect)) or paper_effect == 0.0:
        return NO_PAPER
    if lo <= paper_effect <= hi:
        return CONTAINS
    toward_zero = hi < paper_effect if paper_effect > 0 else lo > paper_effect
    return SMALLER if toward_zero else LARGER
