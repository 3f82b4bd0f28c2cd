"""Sample sizes fixed in advance: seeds and test pairs from a pilot build's spread.

Every check's interval (rule of :mod:`smdnets.paper.stats.verdicts`) has the half-width

    h(n_s, n_i) = t_{0.95, n_s - 1} * sqrt(var_seed / n_s + var_images * n_pilot / n_i)

where ``var_seed`` is the variance of the per-seed effects and ``var_images`` the bootstrap
variance over the ``n_pilot`` test pairs of the pilot (it shrinks as ``1 / n_i`` with more
pairs; more pairs cost only evaluation, since the synthetic benchmark generates as many as
asked). A check is **powered** at ``(n_s, n_i)`` when ``h`` is at most :data:`FRACTION` of the
distance the paper's own effect keeps from the decision boundary (0 for "A < B", the tolerance
for "on par"): if the true effect were the paper's, the interval would then exclude the boundary.
:func:`required_sizes` finds the fewest seeds, then the fewest pairs, within the caps
(:data:`MAX_SEEDS`, :data:`MAX_IMAGES`); checks that cannot reach it are **underpowered** and
listed as such before the build. The real-data checks have a fixed number of pairs (the shipped
KITTI frame and Middlebury scenes), so only seeds can help them.

The pilot's spread comes from 2 seeds (1 degree of freedom): its ``var_seed`` is itself
uncertain, which the plan states rather than hides.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from smdnets.paper.stats.verdicts import LEVEL, t_quantile

__all__ = [
    "FRACTION",
    "MAX_IMAGES",
    "MAX_SEEDS",
    "half_width",
    "plan_summary",
    "required_sizes",
    "size_plan",
    "target_half_width",
]

#: The half-width may be at most this fraction of the paper effect's distance to the boundary.
FRACTION = 0.5
#: Caps that the 2 h 30 min cpu budget allows (a seed is one training per row; a pair is only
#: evaluation).
MAX_SEEDS, MAX_IMAGES = 8, 200
#: Test-pair counts tried, from the pilot's up to the cap.
IMAGE_STEP = 10


def half_width(
    var_seed: float,
    var_images: float,
    *,
    n_seeds: int,
    n_images: int,
    pilot_images: int,
    level: float = LEVEL,
) -> float:
    """Half-width of the interval at ``n_seeds`` x ``n_images`` for a pilot's variances."""
    if n_seeds < 1 or n_images < 1 or pilot_images < 1:
        raise ValueError(
            f"sizes must be >= 1, got {n_seeds} seeds, {n_images} images, "
            f"{pilot_images} pilot images"
        )
    se = math.sqrt(var_seed / n_seeds + var_images * pilot_images / n_images)
    return t_quantile(0.5 + level / 2, n_seeds - 1) * se


def target_half_width(
    kind: str, paper_effect: float, tolerance: float = 0.0, fraction: float = FRACTION
) -> float:
    """:data:`FRACTION` of the paper effect's distance to the decision boundary (NaN if none)."""
    boundary = tolerance if kind == "par" else 0.0
    if not math.isfinite(paper_effect):
        return float("nan")
    return fraction * abs(paper_effect - boundary)


def required_sizes(
    var_seed: float,
    var_images: float,
    target: float,
    *,
    pilot_images: int,
    max_seeds: int = MAX_SEEDS,
    max_images: int = MAX_IMAGES,
    min_seeds: int = 2,
) -> tuple[int, int] | None:
    """The fewest seeds, then the fewest test pairs, whose half-width is <= ``target``.

    Returns:
        (n_seeds, n_images), or None when no size within the caps reaches ``target``.
    """
    if not all(math.isfinite(v) for v in (var_seed, var_images, target)) or target <= 0:
        return None
    images = sorted({pilot_images, *range(pilot_images, max_images + 1, IMAGE_STEP), max_images})
    images = [n for n in images if pilot_images <= n <= max(max_images, pilot_images)]
    for n_s in range(min_seeds, max_seeds + 1):
        for n_i in images:
            w = half_width(
                var_seed, var_images, n_seeds=n_s, n_images=n_i, pilot_images=pilot_images
            )
            if w <= target:
                return n_s, n_i
    return None


def size_plan(
    checks: pd.DataFrame,
    *,
    fraction: float = FRACTION,
    max_seeds: int = MAX_SEEDS,
    max_images: int = MAX_IMAGES,
    fixed_images=("table5", "table7"),
) -> pd.DataFrame:
    """The seeds and test pairs each check needs, from a pilot's ``checks.csv``.

    Args:
        checks: :func:`smdnets.paper.reference.result_files.checks_records` of the pilot (columns
            check_id, label, kind, tolerance, paper_effect, n_seeds, n_images, var_seed,
            var_images).
        fraction, max_seeds, max_images: see :data:`FRACTION`, :data:`MAX_SEEDS`,
            :data:`MAX_IMAGES`.
        fixed_images: check-id prefixes whose test pairs cannot grow (the shipped real data).

    Returns:
        One line per check: check_id, label, target (half-width, relative), pilot_half_width,
        seeds, images (None when underpowered) and ``plan``: ``powered``, ``underpowered`` or
        ``no spread`` (the pilot gave no seed variance, e.g. one seed or a missing number).
    """
    records = []
    for c in checks.to_dict("records"):
        tol = c.get("tolerance", 0.0)
        tol = 0.0 if tol is None or (isinstance(tol, float) and math.isnan(tol)) else float(tol)
        target = target_half_width(c["kind"], float(c["paper_effect"]), tol, fraction)
        n_s, n_i = int(c.get("n_seeds") or 0), int(c.get("n_images") or 0)
        var_s, var_i = float(c.get("var_seed", np.nan)), float(c.get("var_images", np.nan))
        fixed = str(c["check_id"]).startswith(tuple(fixed_images))
        record = {
            "check_id": c["check_id"],
            "label": c["label"],
            "target": target,
            "pilot_half_width": np.nan,
            "seeds": None,
            "images": None,
        }
        if n_s < 2 or n_i < 1 or not math.isfinite(var_s) or not math.isfinite(var_i):
            records.append({**record, "plan": "no spread"})
            continue
        record["pilot_half_width"] = half_width(
            var_s, var_i, n_seeds=n_s, n_images=n_i, pilot_images=n_i
        )
        found = required_sizes(
            var_s,
            var_i,
            target,
            pilot_images=n_i,
            max_seeds=max_seeds,
            max_images=n_i if fixed else max_images,
        )
        if found is None:
            records.append({**record, "plan": "underpowered"})
        else:
            records.append({**record, "seeds": found[0], "images": found[1], "plan": "powered"})
    return pd.DataFrame(records)


def plan_summary(plan: pd.DataFrame) -> str:
    """Markdown: how many checks the plan powers, the seeds and test pairs that takes, and the
    underpowered ones."""
    powered = plan[plan["plan"] == "powered"]
    under = plan[plan["plan"] == "underpowered"]
    none = plan[plan["plan"] == "no spread"]
    text = f"**{len(powered)} of {len(plan)} checks powered** within {MAX_SEEDS} seeds and "
    text += f"{MAX_IMAGES} test pairs"
    if len(powered):
        seeds = int(powered["seeds"].max())
        images = int(powered["images"].max())
        text += f" (all of them at {seeds} seeds and {images} pairs)"
    text += f"; {len(under)} underpowered"
    if len(under):
        ids = ", ".join(f"{k} ({n})" for k, n in under["check_id"].value_counts().items())
        text += f" ({ids})"
    text += f"; {len(none)} without a pilot spread (one seed or a missing number)."
    return text
