"""Which cpu recipe lets every seed leave the regression plateau? A search on training loss only.

Recipe 1 (1000 steps) and recipe 2 (1500 steps, see :data:`smdnets.engine.presets.PROFILES`)
share one failure, read in their training logs: PSMNet rows trained by regression (the original
backbone's smooth-L1, the L1 head) sit on a loss plateau, and whether a seed leaves it decides
its final numbers (``psm-disparity-random`` seed 1 under recipe 2: loss 2.6-2.9 for all 1500
steps, while seed 0 left it at ~400). This module tests, before any new table result, recipe
changes that might remove it. The protocol (fixed here before the search ran):

- **Cases** (:data:`CASES`): the rows and seeds that stayed on the plateau under recipe 1 or 2.
- **Candidates** (:data:`CANDIDATES`): recipe 2 itself (the baseline), a linear lr warm-up over
  the first 10 % of steps, and lr 3e-4 instead of 1e-3; one knob each, the same for every row.
- Each case trains :data:`SEARCH_STEPS` steps of the 1500-step schedule (the full-lr phase:
  the first drop is at step 900), logging the training loss.
- **Escaped** (:func:`escaped`): the mean loss over the last :data:`WINDOW` steps is at least
  :data:`DROP` (15 %) below its mean over steps 150-300, i.e. the loss left its early level.
- **Adopted**: the first candidate in :data:`CANDIDATES` order (the smallest change first)
  whose every case escaped; none when no candidate does.

Only training losses are read: no test split, no comparison of two rows.
``python -m smdnets.paper.recipe_search --out DIR`` reruns it (about 30 min on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = [
    "CANDIDATES",
    "CASES",
    "DROP",
    "SEARCH_STEPS",
    "WINDOW",
    "adopted",
    "escaped",
    "load",
    "main",
    "plot_search",
]

#: (preset, seed) of the rows and seeds that stayed on the plateau in recipe 1 or 2.
CASES = (("psm-disparity-random", 1), ("psm-disparity-random", 2), ("psm-original", 1))
#: name -> config keys changed from recipe 2, in order of preference (smallest change first).
CANDIDATES = {
    "recipe 2": {},
    "warm-up 10 %": {"optim.warmup": 0.1},
    "lr 3e-4": {"optim.lr": 3e-4},
}
SEARCH_STEPS = 900
WINDOW = 150
DROP = 0.15
EARLY = (150, 300)


def escaped(log: pd.DataFrame, *, steps: int = SEARCH_STEPS) -> tuple[bool, float]:
    """(escaped, relative change): the mean loss of the last :data:`WINDOW` steps vs steps
    150-300 (negative = lower); escaped when it fell by at least :data:`DROP`."""
    early = log[(log["step"] > EARLY[0]) & (log["step"] <= EARLY[1])]["loss"].mean()
    late = log[log["step"] > steps - WINDOW]["loss"].mean()
    change = float(late / early - 1.0)
    return bool(np.isfinite(change) and change <= -DROP), change


def adopted(verdicts: pd.DataFrame) -> str | None:
    """The first candidate (in :data:`CANDIDATES` order) other than the baseline whose every
    case escaped; None when none did."""
    for name in list(CANDIDATES)[1:]:
        sel = verdicts[verdicts["candidate"] == name]
        if len(sel) == len(CASES) and sel["escaped"].all():
            return name
    return None


def _train(args) -> dict:
    import torch

    from smdnets.engine import experiments
    from smdnets.engine.train import fit

    name, preset, seed, runs_dir = args
    torch.set_num_threads(1)
    config = experiments.resolve(preset, "cpu", {"optim.seed": seed, **CANDIDATES[name]})
    run_dir = experiments.run_dir_for(config, runs_dir)
    start = time.perf_counter()
    fit(config, run_dir, max_steps=SEARCH_STEPS, progress=False)
    log = pd.read_csv(run_dir / "train_log.csv")
    return {"candidate": name, "preset": preset, "seed": seed, "run": run_dir.name,
            "seconds": round(time.perf_counter() - start, 1), "log": log}  # fmt: skip


def main(argv=None) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from smdnets.files import atomic_write_json, atomic_write_text

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for the CSV and JSON")
    parser.add_argument("--runs", type=Path, required=True, help="run store for the trainings")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    jobs = [(name, p, s, args.runs) for name in CANDIDATES for p, s in CASES]
    started = time.time()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        done = list(pool.map(_train, jobs))
    curves, verdicts = [], []
    for d in done:
        ok, change = escaped(d["log"])
        verdicts.append({k: d[k] for k in ("candidate", "preset", "seed", "run", "seconds")}
                        | {"escaped": ok, "change": change})  # fmt: skip
        curves.append(d["log"][["step", "loss", "lr"]].assign(
            candidate=d["candidate"], preset=d["preset"], seed=d["seed"]))  # fmt: skip
    verdicts = pd.DataFrame(verdicts)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "curves.csv", pd.concat(curves).to_csv(index=False))
    atomic_write_text(args.out / "verdicts.csv", verdicts.to_csv(index=False))
    from smdnets.engine.experiments import environment

    atomic_write_json(args.out / "search.json", {
        "adopted": adopted(verdicts), "cases": CASES, "candidates": CANDIDATES,
        "search_steps": SEARCH_STEPS, "window": WINDOW, "drop": DROP, "early": EARLY,
        "start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "wall_s": round(time.time() - started, 1), "workers": args.workers,
        "environment": environment(),
    })  # fmt: skip
    print(verdicts.to_string(index=False))
    print("adopted:", adopted(verdicts))
    return 0


def load(folder: Path) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """(curves, verdicts, search.json) of a committed search folder."""
    folder = Path(folder)
    return (pd.read_csv(folder / "curves.csv"), pd.read_csv(folder / "verdicts.csv"),
            json.loads((folder / "search.json").read_text()))  # fmt: skip


def plot_search(curves: pd.DataFrame, verdicts: pd.DataFrame):
    """One panel per case (row, seed), every candidate's training loss overlaid (log scale), the
    two windows of :func:`escaped` shaded; the legend says which candidates escaped."""
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(zip(curves["preset"], curves["seed"])))
    fig, axes = plt.subplots(1, len(cases), figsize=(4.0 * len(cases), 2.8), squeeze=False)
    ok = verdicts.set_index(["candidate", "preset", "seed"])["escaped"]
    for ax, (preset, seed) in zip(axes.flat, cases):
        sel = curves[(curves["preset"] == preset) & (curves["seed"] == seed)]
        for name, log in sel.groupby("candidate", sort=False):
            # a rolling mean of 5 logged losses (50 steps) so the plateau is visible
            smooth = log["loss"].rolling(5, min_periods=1).mean()
            mark = "escaped" if ok.get((name, preset, seed), False) else "stayed"
            ax.plot(log["step"], smooth, lw=1.0, label=f"{name} ({mark})")
        ax.axvspan(*EARLY, color="0.92", zorder=0)
        ax.axvspan(SEARCH_STEPS - WINDOW, SEARCH_STEPS, color="0.85", zorder=0)
        ax.set_yscale("log")
        ax.set_title(f"{preset}, seed {seed}", fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.legend(fontsize=7)
        ax.tick_params(labelsize=7)
    axes.flat[0].set_ylabel("training loss (50-step mean)", fontsize=8)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    raise SystemExit(main())
