"""Is a row's training done? A convergence criterion that reads each row alone, blind to the claims.

Fixed (issue 21) before any result of the recipe it judges, and computed from one row at a time:
its own training logs and its own test EPE, never a comparison of two rows. A row is
**converged** when both hold:

1. **Loss settled, for every seed.** Over the last :data:`TAIL` (20 %) of the steps, the
   least-squares line through the logged training losses falls by less than :data:`LOSS_TOL`
   (3 %) of the window's mean loss: ``tail_change = slope * window / mean`` (negative = still
   falling) must be ``>= -LOSS_TOL``. A line, not the first and last values, because each logged
   loss is the mean of ``log_every`` batches of different scenes and is noisy.
2. **Seeds agree.** The coefficient of variation over seeds of the row's test EPE (sample
   standard deviation / mean of the per-seed EPE) is below :data:`EPE_CV_TOL` (10 %). A run
   stuck on a loss plateau has a flat loss (criterion 1 passes) but ends far from the seeds that
   left it, which this catches; it needs two seeds or more (one seed: not judged, ``None``).

The thresholds sit between what recipe 1 (1000 steps) showed in its training logs and test EPE
(issue 21: the regression rows' EPE 1.72-2.58 over three seeds, CV ~20 %; the SMD and CE rows
4-6 %), so they separate "still descending / coin flip" from "done": they are not tuned on any
row comparison, and they do not change with the results they judge.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = [
    "EPE_CV_TOL",
    "LOSS_TOL",
    "TAIL",
    "epe_cv",
    "row_convergence",
    "tail_change",
]

#: Fraction of the steps at the end of a run whose loss trend is tested.
TAIL = 0.2
#: The fitted loss may fall by at most this fraction of its mean over the tail window.
LOSS_TOL = 0.03
#: Largest coefficient of variation of a row's test EPE over seeds.
EPE_CV_TOL = 0.10


def tail_change(steps, losses, *, total_steps: int | None = None, tail: float = TAIL) -> float:
    """Relative change of the fitted training loss over the last ``tail`` of the steps.

    Args:
        steps: (n,) logged steps (``train_log.csv``'s ``step``, the last step of each interval).
        losses: (n,) the logged mean training losses (the loss's own units).
        total_steps: the run's length (default: the last logged step).
        tail: fraction of the steps at the end that form the window.

    Returns:
        ``slope * window / mean`` of the least-squares line through the losses in the window
        (``window`` = ``tail * total_steps``): -0.05 means the line falls by 5 % of the
        window's mean loss across it. NaN when fewer than 3 losses lie in the window.
    """
    steps = np.asarray(steps, dtype=np.float64)
    losses = np.asarray(losses, dtype=np.float64)
    if steps.shape != losses.shape or steps.ndim != 1:
        raise ValueError(f"steps and losses must be 1-D of one length, got {steps.shape}, "
                         f"{losses.shape}")  # fmt: skip
    if not np.isfinite(losses).all():
        raise ValueError("the training log holds a NaN or inf loss: that run diverged")
    total = float(total_steps if total_steps is not None else (steps.max() if len(steps) else 0))
    window = tail * total
    inside = steps > total - window
    if inside.sum() < 3:
        return float("nan")
    x, y = steps[inside], losses[inside]
    slope = np.polyfit(x - x.mean(), y, 1)[0]
    mean = y.mean()
    return float(slope * window / mean) if mean != 0 else float("nan")


def epe_cv(epes) -> float | None:
    """Coefficient of variation (sample std / mean) of per-seed EPE; None for fewer than 2."""
    epes = np.asarray([e for e in epes if e is not None and np.isfinite(e)], dtype=np.float64)
    if len(epes) < 2:
        return None
    return float(epes.std(ddof=1) / epes.mean())


def row_convergence(runs: pd.DataFrame) -> dict:
    """The criterion for one row from its per-seed figures.

    Args:
        runs: one line per seed with columns ``seed``, ``tail_change`` (from :func:`tail_change`)
            and ``EPE`` (the row's test EPE, px of the network input).

    Returns:
        ``tail_change_min`` (the worst seed), ``loss_settled`` (every seed within
        :data:`LOSS_TOL`), ``epe_cv``, ``seeds_agree`` (None with one seed), ``converged``
        (both; None when the seeds cannot be judged) and ``n_seeds``.
    """
    changes = runs["tail_change"].to_numpy(dtype=np.float64)
    settled = bool(len(changes)) and bool(np.all(np.nan_to_num(changes, nan=-np.inf) >= -LOSS_TOL))
    cv = epe_cv(runs["EPE"].tolist())
    agree = None if cv is None else cv < EPE_CV_TOL
    converged = None if agree is None else (settled and agree)
    return {
        "n_seeds": len(runs),
        "tail_change_min": float(np.nanmin(changes)) if np.isfinite(changes).any() else np.nan,
        "loss_settled": settled,
        "epe_cv": cv,
        "seeds_agree": agree,
        "converged": converged,
    }
