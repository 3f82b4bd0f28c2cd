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

from smdnets.paper.stats.verdicts import HELD, LEVEL, MISSING, NOT_HELD, t_quantile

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


#: The keys that name one check in a plan, a pilot and a build's checks.csv.
CHECK_KEY = ["check_id", "label"]


def plan_outcome(plan: pd.DataFrame, pilot: pd.DataFrame, checks: pd.DataFrame) -> pd.DataFrame:
    """Each check's plan beside what a build decided: was a powered check decided, and was the
    pilot's spread a fair forecast of the interval the build got?

    The forecast is :func:`half_width` from the pilot's variances at the seeds and test pairs
    that the build actually ran (so an interim build is judged at its own sizes); the realized
    half-width is half the build's interval. "Powered" promises a decision only if the true
    effect is the paper's: a powered check whose reproduced effect is near 0 stays inconclusive
    with an interval as narrow as forecast, which is an outcome, not a failure of the plan.

    Args:
        plan: :func:`size_plan` of the pilot (the frozen plan's ``sizing.checks``).
        pilot: the pilot's ``checks.csv`` (var_seed, var_images, n_images).
        checks: the build's ``checks.csv`` (verdict, lo, hi, n_seeds, n_images).

    Returns:
        One line per check of ``checks`` (and of ``plan``, if a planned check is missing):
        check_id, label, plan (``not planned`` for a check the pilot did not have), verdict
        (``missing`` when the build has none), decided, n_seeds, n_images, forecast (half-width,
        relative), half_width (realized), ratio (realized / forecast).
    """
    planned = plan[CHECK_KEY + ["plan"]]
    spread = pilot[CHECK_KEY + ["var_seed", "var_images", "n_images"]].rename(
        columns={"n_images": "pilot_images"}
    )
    built = checks[CHECK_KEY + ["verdict", "lo", "hi", "n_seeds", "n_images"]]
    # the build's order, then any planned check the build lacks
    out = built.merge(planned, on=CHECK_KEY, how="left")
    lacking = planned.merge(built[CHECK_KEY], on=CHECK_KEY, how="left", indicator=True)
    lacking = lacking[lacking.pop("_merge") == "left_only"]
    out = pd.concat([out, lacking], ignore_index=True)
    out = out.merge(spread, on=CHECK_KEY, how="left")
    out["plan"] = out["plan"].fillna("not planned")
    out["verdict"] = out["verdict"].fillna(MISSING)
    out["decided"] = out["verdict"].isin([HELD, NOT_HELD])
    sizes = out[["n_seeds", "n_images", "pilot_images", "var_seed", "var_images"]].astype(float)
    usable = np.isfinite(sizes).all(axis=1) & (sizes["n_seeds"] >= 2)
    usable &= (sizes["n_images"] >= 1) & (sizes["pilot_images"] >= 1)
    forecast = [
        half_width(
            r.var_seed,
            r.var_images,
            n_seeds=int(r.n_seeds),
            n_images=int(r.n_images),
            pilot_images=int(r.pilot_images),
        )
        if ok
        else np.nan
        for r, ok in zip(sizes.itertuples(), usable)
    ]
    out["forecast"] = forecast
    out["half_width"] = (out["hi"] - out["lo"]) / 2
    out["ratio"] = out["half_width"] / out["forecast"].where(out["forecast"] > 0)
    columns = CHECK_KEY + ["plan", "verdict", "decided", "n_seeds", "n_images"]
    return out[columns + ["forecast", "half_width", "ratio"]]


def outcome_summary(outcome: pd.DataFrame, *, tag: str = "") -> str:
    """Markdown: how many of the powered checks a build decided, how many of the others, and
    how the realized half-widths compare with the pilot's forecast.

    Args:
        outcome: :func:`plan_outcome`.
        tag: e.g. ``"interim (97 of 192 shards)"``, printed first while the plan is incomplete.
    """

    def decided(frame: pd.DataFrame) -> str:
        held = int((frame["verdict"] == HELD).sum())
        not_held = int((frame["verdict"] == NOT_HELD).sum())
        return (
            f"{held + not_held} of {len(frame)} decided ({held} held, {not_held} not held), "
            f"{len(frame) - held - not_held} not"
        )

    powered = outcome[outcome["plan"] == "powered"]
    others = outcome[outcome["plan"] != "powered"]
    text = f"**{tag[0].upper() + tag[1:]}.** " if tag else ""
    if len(powered):
        text += f"Of the {len(powered)} checks the plan powered, {decided(powered)}; "
        text += f"of the {len(others)} others, {decided(others)}."
    else:
        text += f"The plan powered none of the {len(others)} checks: {decided(others)}."
    ratio = outcome["ratio"].dropna()
    if len(ratio):
        lo, mid, hi = np.quantile(ratio, [0.1, 0.5, 0.9])
        text += (
            f" The intervals came out a median {mid:.2f} times as wide as the pilot's spread "
            f"forecast at the same seeds and pairs (10-90 %: {lo:.2f}-{hi:.2f}; "
            f"{len(ratio)} checks)."
        )
    return text
