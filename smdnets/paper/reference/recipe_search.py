"""Which cpu recipe lets every seed leave the regression plateau? A search on training loss only.

Recipe 1 (1000 steps, the ``cpu`` profile of :data:`smdnets.engine.presets.PROFILES`) and recipe 2
(1500 steps, lr x0.1 at 0.6 and 0.8) share one failure, read in their training logs: PSMNet rows
trained by regression (the original backbone's smooth-L1, the L1 head) sit on a loss plateau, and
whether a seed leaves it decides its final numbers (``psm-disparity-random`` seed 1 under recipe 2:
loss 2.6-2.9 for all 1500 steps, while seed 0 left it at ~400). On the plateau the network ignores
the images: ``psm-original`` seed 1 after 150 steps predicts 2.8-5.3 input px on test pairs whose
GT spans 1.7-23.5 px (about the median disparity; correlation with the GT -0.03 to 0.06). This
module tests, before any new table result, recipe changes that might remove it. The protocol of
each round (:data:`ROUNDS`, fixed in code before that round ran):

- **Cases**: the rows and seeds that stayed on the plateau.
- **Candidates**: config keys changed from the round's base recipe, one knob each (or one
  budget-neutral pair), the same for every row; the first is the baseline unless it is omitted
  because its logs are already known.
- Each case trains the round's ``steps`` steps, logging the training loss.
- **Escaped** (:func:`escaped`): the mean loss over the last sixth of the steps is at least
  ``drop`` (15 %) below its mean over the second sixth (steps 150-300 of 900), i.e. the loss
  left its early level.
- **Adopted** (:func:`adopted`): the first candidate in order, other than a baseline, whose every
  case escaped; none when no candidate does.

Round 1 (``plateau-1``, in ``book/results/cpu/recipe_search/plateau-1/``): recipe 2 as the base,
900 steps (its full-lr phase), a 10 % warm-up and lr 3e-4; none escaped. Round 2 (``plateau-2``, in
``recipe_search/plateau-2/``): recipe 1 as the base and the full 1000-step schedule, the four
recipe-1 seeds of the regression rows that ended on the plateau at 946a9ab; no baseline run (its
logs are those of the 946a9ab build: final losses 5.44 / 5.25 and 2.96 / 2.85), candidates at
recipe 1's cost: lr 3e-3 (larger steps out of the flat region), no gradient clipping (clipping at
norm 1 was active on most plateau steps: logged norms 1-13), and batch 8 for 500 steps (the same
images and compute in half the updates, less gradient noise). A round-2 candidate that is adopted
becomes the ``cpu`` recipe, to be judged by :mod:`smdnets.paper.stats.convergence` on a full build.
Outcome of round 2: none adopted; 2 of its 12 runs left the plateau, each under another candidate.

Round 3 (``plateau-3``, fixed in code before it ran): no optimiser knob moved every seed, so the
candidate is in the network. On the plateau the tiny PSMNet's 3D convolutions have not yet
learned to compare the two views: a concatenation volume (PSMNet) holds left(x) and right(x - d)
side by side and leaves the product that measures a match to be learned, by 8 volume channels.
The candidate appends 4 group-wise correlation channels (GwcNet, Guo et al. CVPR 2019, the mean
of left * right over each group of 4 of the 16 feature channels), a matching signal from the first
step; +864 parameters in the first 3D convolution, the rest of the network unchanged. Same four
cases and 1000 steps as round 2, with the recipe-1 baseline run again (its runs reproduce the
946a9ab logs) because the rule compares with it (``against="baseline"``): a candidate escapes a
case when its last-sixth mean loss is at least 15 % below the baseline's on that case (a run that
never sits on the plateau need not fall 15 % after its second sixth). A candidate adopted here
changes the PSMNet rows of every table (all of them use the backbone); it is disclosed with the
tables, and the full-width ``paper`` network stays PSMNet (``correlation_groups`` 0).
Outcome of round 3: none adopted. ``psm-original`` seed 1 stayed on the plateau with the
correlation channels too (last-sixth loss 4.964 vs 4.966 without). The round ran on an AVX-512
machine before the CPU kernels were pinned (:func:`smdnets.engine.runtime.pin_cpu_isa`), so
its recipe-1 runs are not those of the AVX2 machine that chose the cases: two of the four
(``psm-original`` seed 2, ``psm-disparity-random`` seed 1) left the plateau here under recipe 1
itself, from float rounding alone (the first logged loss differs in the 5th digit).

Only training losses are read: no test split, no comparison of two rows.
``python -m smdnets.paper.reference.recipe_search --round plateau-2 --out DIR --runs STORE`` reruns
a round (30-45 min on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = [
    "DROP",
    "ROUNDS",
    "Round",
    "adopted",
    "below_baseline",
    "committed",
    "escaped",
    "judge",
    "late_mean",
    "load",
    "main",
    "plot_search",
]

DROP = 0.15


@dataclass(frozen=True)
class Round:
    """One search round: the base recipe (keys changed from the ``cpu`` profile), the plateau
    cases (preset, seed), the candidates (name -> keys changed from the base) and the steps."""

    base: dict
    cases: tuple
    candidates: dict
    steps: int
    baseline: str | None = None
    drop: float = DROP
    #: what a candidate's late loss is compared with: ``"early"``, its own second sixth
    #: (:func:`escaped`), or ``"baseline"``, the baseline's last sixth on the same case
    #: (:func:`below_baseline`); the baseline itself is always judged against its early level
    against: str = "early"


#: Recipe 2, the base of round 1, as keys changed from the cpu profile (recipe 1).
RECIPE_2 = {"optim.steps": 1500, "optim.milestones": (0.6, 0.8)}

#: The four recipe-1 runs of the PSMNet regression rows that ended on the plateau in the
#: 946a9ab build (AVX2 kernels): the cases of rounds 2 and 3.
PLATEAU_CASES = (
    ("psm-original", 1),
    ("psm-original", 2),
    ("psm-disparity-random", 1),
    ("psm-disparity-random", 2),
)

ROUNDS = {
    "plateau-1": Round(
        base=RECIPE_2,
        cases=(("psm-disparity-random", 1), ("psm-disparity-random", 2), ("psm-original", 1)),
        candidates={
            "recipe 2": {},
            "warm-up 10 %": {"optim.warmup": 0.1},
            "lr 3e-4": {"optim.lr": 3e-4},
        },
        steps=900,
        baseline="recipe 2",
    ),
    "plateau-2": Round(
        base={},
        cases=PLATEAU_CASES,
        candidates={
            "lr 3e-3": {"optim.lr": 3e-3},
            "no clipping": {"optim.grad_clip": 0.0},
            "batch 8, 500 steps": {"optim.batch_size": 8, "optim.steps": 500},
        },
        steps=1000,
    ),
    "plateau-3": Round(
        base={},
        cases=PLATEAU_CASES,
        candidates={
            "recipe 1": {},
            "gwc 4 groups": {"model.correlation_groups": 4},
        },
        steps=1000,
        baseline="recipe 1",
        against="baseline",
    ),
}


def windows(steps: int) -> tuple[int, int, int]:
    """(early start, early end, late start) in steps: the second sixth and the last sixth."""
    return steps // 6, steps // 3, steps - steps // 6


def escaped(log: pd.DataFrame, *, steps: int, drop: float = DROP):
    """(escaped, relative change): the mean loss of the last sixth of ``steps`` vs the second
    sixth (negative = lower); escaped when it fell by at least ``drop``."""
    lo, hi, late_start = windows(steps)
    early = log[(log["step"] > lo) & (log["step"] <= hi)]["loss"].mean()
    late = log[log["step"] > late_start]["loss"].mean()
    change = float(late / early - 1.0)
    return bool(np.isfinite(change) and change <= -drop), change


def late_mean(log: pd.DataFrame, *, steps: int) -> float:
    """The mean logged loss over the last sixth of ``steps``."""
    return float(log[log["step"] > windows(steps)[2]]["loss"].mean())


def below_baseline(log: pd.DataFrame, base: pd.DataFrame, *, steps: int, drop: float = DROP):
    """(escaped, relative change): the last sixth's mean loss of ``log`` vs that of the
    baseline's ``base`` on the same case; escaped when at least ``drop`` lower. For a candidate
    that leaves the plateau early (or never sits on it) its own early-vs-late drop can be small;
    ending well below where the plateau run ends is what counts."""
    change = late_mean(log, steps=steps) / late_mean(base, steps=steps) - 1.0
    return bool(np.isfinite(change) and change <= -drop), float(change)


def judge(curves: pd.DataFrame, search: Round) -> pd.DataFrame:
    """One line per candidate and case of ``search`` (candidate, preset, seed, escaped,
    change) from its logged ``curves`` (columns candidate, preset, seed, step, loss), by the
    round's rule (``search.against``)."""
    logs = dict(list(curves.groupby(["candidate", "preset", "seed"], sort=False)))
    rows = []
    for name in search.candidates:
        steps = run_steps(search, name)
        for preset, seed in search.cases:
            log = logs[(name, preset, seed)]
            if search.against == "baseline" and name != search.baseline:
                base = logs[(search.baseline, preset, seed)]
                ok, change = below_baseline(log, base, steps=steps, drop=search.drop)
            else:
                ok, change = escaped(log, steps=steps, drop=search.drop)
            rows.append(
                {"candidate": name, "preset": preset, "seed": seed, "escaped": ok, "change": change}
            )
    return pd.DataFrame(rows)


def adopted(verdicts: pd.DataFrame, search: Round) -> str | None:
    """The first candidate of ``search``, other than its baseline, whose every case escaped;
    None when none did."""
    for name in search.candidates:
        if name == search.baseline:
            continue
        sel = verdicts[verdicts["candidate"] == name]
        if len(sel) == len(search.cases) and sel["escaped"].all():
            return name
    return None


def run_steps(search: Round, name: str) -> int:
    """Steps trained by candidate ``name``: the round's, or the candidate's own shorter run."""
    return min(search.steps, int(search.candidates[name].get("optim.steps", search.steps)))


def _train(args) -> dict:
    import torch

    from smdnets.engine import experiments
    from smdnets.engine.train import fit

    round_name, name, preset, seed, runs_dir = args
    search = ROUNDS[round_name]
    torch.set_num_threads(1)
    keys = {**search.base, "optim.seed": seed, **search.candidates[name]}
    config = experiments.resolve(preset, "cpu", keys)
    run_dir = experiments.run_dir_for(config, runs_dir)
    start = time.perf_counter()
    fit(config, run_dir, max_steps=run_steps(search, name), progress=False)
    log = pd.read_csv(run_dir / "train_log.csv")
    return {
        "candidate": name,
        "preset": preset,
        "seed": seed,
        "run": run_dir.name,
        "seconds": round(time.perf_counter() - start, 1),
        "log": log,
    }


def main(argv=None) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from smdnets.engine.experiments import environment
    from smdnets.files import atomic_write_json, atomic_write_text

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--round", choices=list(ROUNDS), default="plateau-3")
    parser.add_argument("--out", type=Path, required=True, help="folder for the CSV and JSON")
    parser.add_argument("--runs", type=Path, required=True, help="run store for the trainings")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    from smdnets.engine.runtime import pin_cpu_isa

    pin_cpu_isa()  # the workers inherit it
    search = ROUNDS[args.round]
    jobs = [
        (args.round, name, p, s, args.runs) for name in search.candidates for p, s in search.cases
    ]
    started = time.time()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        done = list(pool.map(_train, jobs))
    curves = pd.concat(
        [
            d["log"][["step", "loss", "lr"]].assign(
                candidate=d["candidate"], preset=d["preset"], seed=d["seed"]
            )
            for d in done
        ]
    )
    runs = pd.DataFrame(
        [{k: d[k] for k in ("candidate", "preset", "seed", "run", "seconds")} for d in done]
    )
    key = ["candidate", "preset", "seed"]
    verdicts = runs.merge(judge(curves, search), on=key, how="left", validate="one_to_one")
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "curves.csv", curves.to_csv(index=False))
    atomic_write_text(args.out / "verdicts.csv", verdicts.to_csv(index=False))
    lo, hi, late = windows(search.steps)
    atomic_write_json(
        args.out / "search.json",
        {
            "round": args.round,
            "adopted": adopted(verdicts, search),
            "base": search.base,
            "cases": search.cases,
            "candidates": search.candidates,
            "baseline": search.baseline,
            "search_steps": search.steps,
            "window": search.steps - late,
            "drop": search.drop,
            "early": (lo, hi),
            "against": search.against,
            "start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
            "wall_s": round(time.time() - started, 1),
            "workers": args.workers,
            "environment": environment(),
        },
    )
    print(verdicts.to_string(index=False))
    print("adopted:", adopted(verdicts, search))
    return 0


def committed(root: Path) -> list[tuple[str, Path]]:
    """(round, folder) of every round of :data:`ROUNDS` whose output is in ``root/<round>/``."""
    return [
        (name, Path(root) / name)
        for name in ROUNDS
        if (Path(root) / name / "search.json").is_file()
    ]


def load(folder: Path) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """(curves, verdicts, search.json) of a committed search folder."""
    folder = Path(folder)
    return (
        pd.read_csv(folder / "curves.csv"),
        pd.read_csv(folder / "verdicts.csv"),
        json.loads((folder / "search.json").read_text()),
    )


def plot_search(curves: pd.DataFrame, verdicts: pd.DataFrame):
    """One panel per case (row, seed), every candidate's training loss overlaid (log scale)
    against the fraction of its run, the two windows of :func:`escaped` shaded; the legend says
    which candidates escaped. Two panels a row, 7 in wide (every text at least 9 pt shown)."""
    import matplotlib.pyplot as plt

    from smdnets.figure_style import legible, plain_log_ticks

    cases = list(dict.fromkeys(zip(curves["preset"], curves["seed"])))
    ncols = min(2, max(1, len(cases)))
    nrows = -(-len(cases) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(7.0, 3.0 * nrows), squeeze=False)
    ok = verdicts.set_index(["candidate", "preset", "seed"])["escaped"]
    for ax, (preset, seed) in zip(axes.flat, cases):
        sel = curves[(curves["preset"] == preset) & (curves["seed"] == seed)]
        for name, log in sel.groupby("candidate", sort=False):
            # a rolling mean of 5 logged losses so the plateau is visible; x is the fraction
            # of the candidate's own run (a shorter candidate run is drawn on the same axis)
            smooth = log["loss"].rolling(5, min_periods=1).mean()
            mark = "escaped" if ok.get((name, preset, seed), False) else "stayed"
            ax.plot(log["step"] / log["step"].max(), smooth, lw=1.0, label=f"{name} ({mark})")
        ax.axvspan(1 / 6, 1 / 3, color="0.92", zorder=0)
        ax.axvspan(5 / 6, 1.0, color="0.85", zorder=0)
        ax.set_yscale("log")
        plain_log_ticks(ax, "y")
        ax.set_title(f"{preset}, seed {seed}", fontsize=9)
        ax.set_xlabel("fraction of the run", fontsize=9)
        ax.legend(fontsize=9)
        ax.tick_params(labelsize=9)
    for ax in list(axes.flat)[len(cases) :]:
        fig.delaxes(ax)
    for row in axes:
        row[0].set_ylabel("training loss (50-step mean)", fontsize=9)
    return legible(fig)


if __name__ == "__main__":
    raise SystemExit(main())
