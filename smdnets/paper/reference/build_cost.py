"""What a book build cost, phase by phase, and what it would take with more workers.

A full build (``make book``) has four phases: the install of the environment, the trainings and
evaluations (:func:`smdnets.paper.reference.schedule.prefetch`, one single-threaded job per worker),
the notebooks (executed one after another) and the HTML. The build record of the run store
(``book_build-<profile>.json``, copied into ``book/results/<profile>/provenance.json`` under
``builds``) holds each phase's seconds and each job's.

:func:`expected_wall` replays the recorded job times on ``N`` workers with the scheduler's rule
(the longest job first, to the first free worker: :func:`lpt_makespan`) and adds the phases that
do not parallelise. The job times were measured with the record's own number of workers busy;
on ``N`` dedicated cores a job runs at least as fast (two workers on two hyperthreads slow each
other), so the figures are an upper estimate for the trainings, and no build can be faster than
its longest job.

:func:`plan_cost` asks the same of a build at other sample sizes (the seeds and test pairs of a
sample-size plan, :mod:`smdnets.paper.stats.sizing`): each recorded training is repeated for the new
seeds and each evaluation's time is scaled by the ratio of test pairs.
"""

from __future__ import annotations

import heapq

import pandas as pd

__all__ = [
    "PHASES",
    "WORKERS",
    "cost_table",
    "expected_wall",
    "lpt_makespan",
    "phase_table",
    "plan_cost",
    "scaled_jobs",
]

#: Worker counts of :func:`cost_table`.
WORKERS = (1, 2, 4, 8, 16, 32)
_TRAIN = "trainings and evaluations"
#: The phases of :mod:`smdnets.paper.book.build`, in the order they run.
PHASES = (_TRAIN, "notebooks", "html")


def lpt_makespan(seconds, workers: int) -> float:
    """Wall time of independent jobs on ``workers`` workers, the longest job first.

    Args:
        seconds: each job's duration (s).
        workers: parallel workers (>= 1).

    Returns:
        The time the last job ends (s): list scheduling in decreasing order (Graham's LPT rule,
        within 4/3 of the best possible order).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    free = [0.0] * min(workers, max(len(seconds), 1))
    for s in sorted((float(s) for s in seconds), reverse=True):
        if s < 0:
            raise ValueError(f"a job cannot take {s} s")
        heapq.heapreplace(free, free[0] + s)
    return max(free)


def _first_build(provenance: dict) -> dict:
    """The build that trained the runs (the first of ``builds``): the from-scratch cost."""
    builds = provenance.get("builds") or []
    if not builds:
        raise ValueError(
            "provenance.json has no build record ('builds'): rebuild the results with make book"
        )
    return builds[0]


def phase_table(provenance: dict) -> pd.DataFrame:
    """Seconds and share of each phase of the from-scratch build (install = ``make`` wall time
    minus the build's own)."""
    build = _first_build(provenance)
    recorded = build.get("phases_s") or {}
    # the build's own order (the record's JSON keys are sorted)
    phases = {k: recorded[k] for k in PHASES if k in recorded}
    phases.update({k: v for k, v in recorded.items() if k not in phases})
    if build.get("make_wall_s") and build.get("wall_s"):
        phases = {"install": round(build["make_wall_s"] - build["wall_s"], 1), **phases}
    frame = pd.DataFrame({"phase": list(phases), "seconds": list(phases.values())})
    total = frame["seconds"].sum()
    return frame.assign(minutes=frame["seconds"] / 60, share=frame["seconds"] / total)


def expected_wall(provenance: dict, workers: int, jobs=None) -> dict:
    """Expected seconds of each phase with ``workers`` workers (see the module docstring);
    ``jobs``: job times to replay instead of the recorded ones (e.g. :func:`scaled_jobs`)."""
    build = _first_build(provenance)
    phases = build.get("phases_s") or {}
    if jobs is None:
        jobs = [j["s"] for j in build.get("jobs") or []]
    out = {
        "install": max(0.0, (build.get("make_wall_s") or 0.0) - (build.get("wall_s") or 0.0)),
        _TRAIN: lpt_makespan(jobs, workers) if jobs else float(phases.get(_TRAIN, 0.0)),
        "notebooks": float(phases.get("notebooks", 0.0)),
        "html": float(phases.get("html", 0.0)),
    }
    out["total"] = sum(out.values())
    return out


def cost_table(provenance: dict, workers=WORKERS, jobs=None) -> pd.DataFrame:
    """One row per worker count: the expected minutes of each phase and in total, and the
    longest single job (the floor of the trainings); ``jobs`` as in :func:`expected_wall`."""
    build = _first_build(provenance)
    if jobs is None:
        jobs = [j["s"] for j in build.get("jobs") or []]
    longest = max(jobs, default=float("nan"))
    records = []
    for n in workers:
        minutes = {k: v / 60 for k, v in expected_wall(provenance, n, jobs).items()}
        records.append({"workers": n, **minutes, "longest job": longest / 60})
    return pd.DataFrame(records).set_index("workers").round(1)


def scaled_jobs(provenance: dict, *, seeds: int, pairs: int) -> list[float]:
    """The recorded job times of the from-scratch build, resized to ``seeds`` seeds per row and
    ``pairs`` synthetic test pairs.

    A (preset, seed)'s first job in the record trains it, the later ones evaluate it (the
    scheduler runs a run's evaluations after its training). Seed ``k`` of a preset takes the
    recorded times of seed ``k mod n`` (``n`` the recorded seeds); evaluation times scale with
    ``pairs`` over the recorded test pairs (an upper estimate: the real-data evaluations keep
    their shipped pairs).

    Args:
        provenance: ``provenance.json`` of a build (``builds``, ``seeds``, ``test_pairs``).
        seeds: seeds per row (>= 1). pairs: synthetic test pairs (>= 1).

    Returns:
        The job times (s) of the resized build, unordered.
    """
    if seeds < 1 or pairs < 1:
        raise ValueError(f"seeds and pairs must be >= 1, got {seeds} and {pairs}")
    build = _first_build(provenance)
    recorded_seeds = sorted(provenance.get("seeds") or {j["seed"] for j in build["jobs"]})
    recorded_pairs = max((provenance.get("test_pairs") or {}).values(), default=pairs)
    trains, evals, seen = {}, {}, set()
    for job in build.get("jobs") or []:
        key = (job["preset"], job["seed"])
        (evals if key in seen else trains).setdefault(key, []).append(float(job["s"]))
        seen.add(key)
    out = []
    for preset in dict.fromkeys(p for p, _ in trains):
        for k in range(seeds):
            source = (preset, recorded_seeds[k % len(recorded_seeds)])
            out += trains.get(source, [])
            out += [s * pairs / recorded_pairs for s in evals.get(source, [])]
    return out


def plan_cost(provenance: dict, *, seeds: int, pairs: int, workers=WORKERS) -> pd.DataFrame:
    """:func:`cost_table` of the build resized by :func:`scaled_jobs` (the notebooks and the
    HTML as recorded, a lower estimate for them: the status page's bootstrap grows with the
    sizes)."""
    return cost_table(provenance, workers, jobs=scaled_jobs(provenance, seeds=seeds, pairs=pairs))
