"""``smdnets.paper.sizing``, the name the reproduction plan gives the sample-size rule.

The code is :mod:`smdnets.paper.stats.sizing` (since the paper package was grouped into
sub-packages); this module re-exports its public names, the same objects.
"""

from __future__ import annotations

from smdnets.paper.stats.sizing import (
    FRACTION,
    MAX_IMAGES,
    MAX_SEEDS,
    half_width,
    outcome_summary,
    plan_outcome,
    plan_summary,
    required_sizes,
    size_plan,
    target_half_width,
)

__all__ = [
    "FRACTION",
    "MAX_IMAGES",
    "MAX_SEEDS",
    "half_width",
    "outcome_summary",
    "plan_outcome",
    "plan_summary",
    "required_sizes",
    "size_plan",
    "target_half_width",
]
