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
    "convergence_report",
    "epe_cv",
    "plot_training_curves",
    "row_convergence",
    "summary",
    "tail_change",
    "training_curves",
    "training_presets",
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
        raise ValueError(
            f"steps and losses must be 1-D of one length, got {steps.shape}, {losses.shape}"
        )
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


def training_presets(profile: str) -> list[str]:
    """One preset per distinct training of Tables 1-4, in table order (rows that differ only in
    evaluation, e.g. ``psm-original-bf``, share the training of the first)."""
    from smdnets.engine import experiments
    from smdnets.engine.config import config_hash
    from smdnets.paper.tables.synthetic import TABLE_ROWS, presets

    seen, out = set(), []
    for table in TABLE_ROWS:
        for preset in presets(table):
            key = config_hash(experiments.resolve(preset, profile), scope="train")
            if key not in seen:
                seen.add(key)
                out.append(preset)
    return out


def training_curves(presets, *, profile: str, seeds, runs_dir=None) -> pd.DataFrame:
    """The training logs of ``presets`` x ``seeds`` as one long frame.

    Returns:
        columns preset, seed, step, loss, lr_steps (the run's length); runs not trained yet
        are left out.
    """
    from smdnets.engine import experiments
    from smdnets.paper.reference.committed import train_log

    frames = []
    for preset in dict.fromkeys(presets):
        for seed in seeds:
            config = experiments.resolve(preset, profile, {"optim.seed": seed})
            log = train_log(preset, seed, profile=profile)  # a committed shard's curve first
            if log is None:
                run_dir = experiments.run_dir_for(config, runs_dir)
                log = experiments.Run(dir=run_dir, config=config).train_log
            if not len(log):
                continue
            frames.append(
                log[["step", "loss"]].assign(
                    preset=preset, seed=seed, total_steps=config.optim.steps
                )
            )
    if not frames:
        return pd.DataFrame(columns=["preset", "seed", "step", "loss", "total_steps"])
    return pd.concat(frames, ignore_index=True)[["preset", "seed", "step", "loss", "total_steps"]]


def convergence_report(curves: pd.DataFrame, rows: pd.DataFrame, *, metric="EPE_avg"):
    """The criterion for every trained row: one line per row, and one per row and seed.

    Args:
        curves: :func:`training_curves`.
        rows: the reference rows (:func:`smdnets.paper.reference.result_files.rows_records`): the
            row's own test EPE per seed is read from its in-domain evaluation (``evaluation_key``
            starting with ``test/``) of ``metric``.

    Returns:
        (per_row, per_seed) frames: per_row has the columns of :func:`row_convergence` and
        ``preset``; per_seed has preset, seed, tail_change, EPE.
    """
    own = rows[(rows["metric"] == metric) & rows["evaluation_key"].astype(str).str.match("test/")]
    epe = own.drop_duplicates(["preset", "seed"]).set_index(["preset", "seed"])["value"]
    per_seed = []
    for (preset, seed), log in curves.groupby(["preset", "seed"], sort=False):
        change = tail_change(log["step"], log["loss"], total_steps=int(log["total_steps"].iloc[0]))
        per_seed.append(
            {
                "preset": preset,
                "seed": int(seed),
                "tail_change": change,
                "final_loss": float(log["loss"].iloc[-1]),
                "EPE": float(epe.get((preset, seed), np.nan)),
            }
        )
    per_seed = pd.DataFrame(
        per_seed, columns=["preset", "seed", "tail_change", "final_loss", "EPE"]
    )
    per_row = [
        {"preset": preset, **row_convergence(group)}
        for preset, group in per_seed.groupby("preset", sort=False)
    ]
    return pd.DataFrame(per_row), per_seed


def plot_training_curves(curves: pd.DataFrame, per_row: pd.DataFrame | None = None, *, ncols=3):
    """Small multiples: one panel per row, every seed's training loss overlaid (log scale,
    plain tick labels), the tail window shaded and the criterion's values in the panel title,
    red only for a row the criterion judged and failed. Returns the figure (7 in wide: the
    page's width, every text at least 9 pt as shown)."""
    import matplotlib.pyplot as plt

    from smdnets.figure_style import legible, plain_log_ticks

    presets = list(dict.fromkeys(curves["preset"]))
    nrows = max(1, -(-len(presets) // ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(7.0, 2.2 * nrows), squeeze=False)
    verdicts = {} if per_row is None else per_row.set_index("preset").to_dict("index")
    for ax, preset in zip(axes.flat, presets):
        sel = curves[curves["preset"] == preset]
        for seed, log in sel.groupby("seed"):
            ax.plot(log["step"], log["loss"], lw=0.8, label=f"seed {seed}")
        total = int(sel["total_steps"].max())
        ax.axvspan(total * (1 - TAIL), total, color="0.9", zorder=0)
        ax.set_yscale("log")
        plain_log_ticks(ax, "y")
        v = verdicts.get(preset, {})
        cv = v.get("epe_cv")
        title = (
            preset
            if not v
            else (
                f"{preset}\ntail {100 * v['tail_change_min']:+.1f} %, EPE CV "
                f"{'-' if cv is None or cv != cv else f'{100 * cv:.0f} %'}"
            )
        )
        failed = v.get("converged") is False  # None: not judged (one seed)
        ax.set_title(title, fontsize=9, color="firebrick" if failed else "black")
        ax.tick_params(labelsize=9)
    for ax in list(axes.flat)[len(presets) :]:
        fig.delaxes(ax)
    if presets:
        axes.flat[0].legend(fontsize=9)
    fig.supxlabel("step", fontsize=9)
    fig.supylabel("training loss (log)", fontsize=9)
    return legible(fig)


def summary(per_row: pd.DataFrame) -> str:
    """Markdown: how many rows meet the criterion, and which do not (and why)."""
    if not len(per_row):
        return "No trained row found in the run store."
    judged = per_row[per_row["converged"].notna()]
    failed = judged[~judged["converged"].astype(bool)]
    text = f"**{len(judged) - len(failed)} of {len(judged)} rows converged** (criterion: tail "
    text += f"change >= -{100 * LOSS_TOL:.0f} % for every seed, EPE CV < {100 * EPE_CV_TOL:.0f} %)"
    if len(per_row) > len(judged):
        text += f"; {len(per_row) - len(judged)} rows with one seed are not judged on the seeds"
    if len(failed):
        reasons = []
        for r in failed.itertuples():
            why = [] if r.loss_settled else [f"loss {100 * r.tail_change_min:+.1f} %"]
            if r.seeds_agree is False:
                why.append(f"EPE CV {100 * r.epe_cv:.0f} %")
            reasons.append(f"`{r.preset}` ({', '.join(why)})")
        text += ". Not converged: " + "; ".join(reasons)
    return text + "."
