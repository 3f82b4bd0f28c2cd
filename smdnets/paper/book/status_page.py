"""The status page as a reader sees it: a forest plot of every check, one line per claim.

:func:`plot_forest` draws every check of :func:`smdnets.paper.book.status_data.status_claims` as its
reproduced relative effect with the 90 % interval, grouped by claim, with the paper's effect as
a marker, the zero line and (for "on par" checks) the tolerance; the colour is the verdict.
:func:`claim_lines` is the compact table under it (one row per claim, the strongest evidence in
at most :data:`EVIDENCE_CHARS` characters) and :func:`check_lines` the per-check details with
short cells. The rule itself is :mod:`smdnets.paper.stats.verdicts`; nothing here judges.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

__all__ = ["EVIDENCE_CHARS", "VERDICT_COLORS", "check_lines", "claim_lines", "plot_forest"]

#: Longest "strongest evidence" cell of :func:`claim_lines`.
EVIDENCE_CHARS = 120
#: Colour of each verdict in the forest plot (colour-blind safe: Okabe-Ito).
VERDICT_COLORS = {
    "held": "#009E73",
    "not held": "#D55E00",
    "inconclusive": "#7F7F7F",
    "missing": "#CCCCCC",
}
_MARKERS = {"held": "o", "not held": "X", "inconclusive": "s", "missing": "."}


def _interval(lo: float, hi: float, effect: float) -> str:
    if not all(math.isfinite(v) for v in (lo, hi, effect)):
        return "-"
    if lo == hi:
        return f"{100 * effect:+.1f} %"
    return f"{100 * effect:+.1f} % [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def _strength(check) -> float:
    """How far the interval keeps from its margin, in half-widths (decided checks first)."""
    if check.verdict not in ("held", "not held"):
        return -math.inf
    margin = check.tolerance if check.kind == "par" else 0.0
    half = (check.hi - check.lo) / 2
    gap = min(abs(check.lo - margin), abs(check.hi - margin))
    return gap / half if half > 0 else math.inf


def _short(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 1].rstrip() + "…"


def claim_lines(claims, *, profile: str | None = None) -> pd.DataFrame:
    """One row per claim of :data:`smdnets.paper.book.status_data.CLAIMS`: verdict, check counts and
    the strongest evidence (the decided check whose interval is farthest from its margin, else the
    first check) in at most :data:`EVIDENCE_CHARS` characters. ``profile``: verdicts say
    "interim (k of N shards)" while its reference plan is incomplete."""
    from smdnets.paper.book.status_data import CLAIM_NUMBER, CLAIMS
    from smdnets.paper.reference.committed import label
    from smdnets.paper.stats.verdicts import combine

    by_number: dict[int, list] = {}
    for claim in claims:
        by_number.setdefault(CLAIM_NUMBER.get(claim.id, 0), []).extend(claim.checks)
    records = []
    for number, text in CLAIMS.items():
        checks = by_number.get(number, [])
        counts = {k: sum(c.verdict == k for c in checks) for k in VERDICT_COLORS}
        best = max(checks, key=_strength) if checks else None
        evidence = "-"
        if best is not None:
            evidence = f"{best.label}: {_interval(best.lo, best.hi, best.effect)} {best.verdict}"
        verdict = combine(checks) if checks else "missing"
        records.append(
            {
                "claim": f"{number}. {text}",
                "verdict": verdict if profile is None else label(verdict, profile),
                **counts,
                "strongest evidence": _short(evidence, EVIDENCE_CHARS),
            }
        )
    return pd.DataFrame(records)


def check_lines(
    checks: pd.DataFrame, *, limit: int = 90, profile: str | None = None
) -> pd.DataFrame:
    """The per-check details as short cells: claim, check, reproduced [lo, hi], paper, verdict,
    magnitude, seeds, pairs.

    Args:
        checks: :func:`smdnets.paper.reference.result_files.checks_records`.
        limit: longest check label (longer labels are shortened with an ellipsis).
        profile: verdicts say "interim (k of N shards)" while its reference plan is incomplete.
    """
    from smdnets.paper.reference.committed import label

    verdict = [v if profile is None else label(v, profile) for v in checks["verdict"]]
    return pd.DataFrame(
        {
            "#": np.arange(1, len(checks) + 1),  # the forest plot's row numbers
            "claim": checks["claim"].astype(int),
            "check": [_short(str(s), limit) for s in checks["label"]],
            "reproduced [90 % interval]": [
                _interval(lo, hi, e) for lo, hi, e in zip(checks.lo, checks.hi, checks.effect)
            ],
            "paper": [
                f"{100 * p:+.1f} %" if math.isfinite(p) else "-" for p in checks["paper_effect"]
            ],
            "verdict": verdict,
            "vs the paper's effect": checks["magnitude"],
            "seeds": checks["n_seeds"],
            "pairs": checks["n_images"],
        }
    )


def plot_forest(checks: pd.DataFrame, *, clip: float = 1.0):
    """Forest plot: one line per check, grouped by claim (a band per claim).

    Args:
        checks: :func:`smdnets.paper.reference.result_files.checks_records` (effects relative: -0.2
            = A 20 % lower than B).
        clip: effects and interval ends beyond +-``clip`` are drawn at the edge (an arrow-like
            marker), so one extreme check does not squeeze the others.

    Returns:
        the matplotlib figure.
    """
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from smdnets.figure_style import abbreviate, legible, short_label

    frame = checks.reset_index(drop=True)
    n = len(frame)
    fig, ax = plt.subplots(figsize=(7.0, max(2.5, 0.24 * n + 1.4)))
    y = np.arange(n)[::-1]
    claims = frame["claim"].to_numpy()
    for i, number in enumerate(dict.fromkeys(claims)):
        rows = y[claims == number]
        if i % 2 == 0:
            ax.axhspan(rows.min() - 0.5, rows.max() + 0.5, color="0.95", zorder=0)
        ax.text(
            1.01,
            rows.mean(),
            f"claim {number}",
            transform=ax.get_yaxis_transform(),
            va="center",
            fontsize=9,
        )

    def c(v):
        return float(np.clip(100 * v, -100 * clip, 100 * clip)) if math.isfinite(v) else np.nan

    for yi, r in zip(y, frame.itertuples()):
        color = VERDICT_COLORS.get(r.verdict, "black")
        if math.isfinite(r.lo) and math.isfinite(r.hi):
            ax.plot([c(r.lo), c(r.hi)], [yi, yi], color=color, lw=1.4, zorder=2)
        ax.plot(c(r.effect), yi, marker=_MARKERS.get(r.verdict, "o"), color=color, ms=4, zorder=3)
        if math.isfinite(r.paper_effect):
            ax.plot(c(r.paper_effect), yi, marker="|", color="black", ms=7, mew=1.2, zorder=4)
        if r.kind == "par" and math.isfinite(r.tolerance):
            ax.plot([c(r.tolerance)] * 2, [yi - 0.45, yi + 0.45], color="#0072B2", lw=1.0)
    ax.axvline(0, color="black", lw=0.8)
    ax.set_yticks(y)
    # short labels numbered as in the table of every check below (check_lines: its "#")
    labels = [
        f"{i + 1}. {short_label(abbreviate(str(s)), 40)}" for i, s in enumerate(frame["label"])
    ]
    ax.set_yticklabels(labels, fontsize=9)
    ax.set_ylim(-0.7, n - 0.3)
    ax.set_xlim(-100 * clip * 1.05, 100 * clip * 1.05)
    ax.set_xlabel("relative effect mean(A) / mean(B) - 1 (%), 90 % interval", fontsize=9)
    handles = [
        Line2D([], [], color=col, marker=_MARKERS[k], lw=1.4, label=k)
        for k, col in VERDICT_COLORS.items()
        if k in set(frame["verdict"])
    ]
    handles.append(Line2D([], [], color="black", marker="|", lw=0, ms=7, label="paper's effect"))
    if (frame["kind"] == "par").any():
        handles.append(Line2D([], [], color="#0072B2", lw=1.0, label="on-par tolerance"))
    ax.legend(
        handles=handles,
        fontsize=9,
        loc="lower left",
        bbox_to_anchor=(0, 1.0),
        ncol=2,
        frameon=False,
    )
    return legible(fig)
