"""The book build's training schedule: every run of the tables trained in parallel workers.

:func:`prefetch` trains and evaluates every row of Tables 1-4 (every seed) and the Table 5 KITTI
fine-tunings (after their parents) before the notebooks run, so the notebooks only read cached
runs. :func:`run_jobs` is the dependency-aware queue: only as many jobs as workers are submitted
at a time, the longest ready training first (:data:`STEP_COST`), rows that share a run are
evaluated after the job that trains it (no worker blocks on a run lock).
"""

from __future__ import annotations

from dataclasses import dataclass

from smdnets.engine import experiments
from smdnets.engine.config import config_hash
from smdnets.paper.tables import TABLE_ROWS, default_seeds, evaluate_row, rows


def _prefetch_one(args) -> tuple[str, int, float]:
    import time

    import torch

    row, profile, seed, runs_dir, threads = args
    torch.set_num_threads(threads)
    start = time.perf_counter()
    evaluate_row(row, profile=profile, seed=seed, runs_dir=runs_dir)
    return row.preset, seed, time.perf_counter() - start


def _prefetch_real(args) -> tuple[str, int, float]:
    """A fine-tuning row of a real-data plan (Table 5): train from its parent and evaluate."""
    import time

    import torch

    from smdnets.paper.realtables import evaluate_real_row

    row, profile, seed, store, overrides, init_runs_dir, threads = args
    torch.set_num_threads(threads)
    start = time.perf_counter()
    evaluate_real_row(row, profile=profile, seed=seed, runs_dir=store, overrides=overrides,
                      init_runs_dir=init_runs_dir)  # fmt: skip
    return row.preset, seed, time.perf_counter() - start


#: Relative cost of one training step by (backbone, method), from the cpu-profile step times of
#: ``smdnets.bench.train_profile`` (one thread; psm SMD = 1): orders the prefetch queue so that
#: the long trainings start first. Unknown pairs count 1.
STEP_COST = {
    ("psm", "smd"): 1.0, ("psm", "original"): 0.8, ("psm", "ce"): 0.9,
    ("hsm", "smd"): 0.4, ("hsm", "original"): 0.25, ("hsm", "ce"): 0.9,
    ("unet", "smd"): 0.4,
}  # fmt: skip


def train_cost(config) -> float:
    """Estimated cost of training ``config``: steps x :data:`STEP_COST` (arbitrary units)."""
    m = config.model
    return config.optim.steps * STEP_COST.get((m.backbone, m.method), 1.0)


@dataclass
class PrefetchJob:
    """One job of :func:`prefetch`: ``fn(args)`` once the job ``after`` (a key) is done."""

    key: tuple
    fn: object
    args: tuple
    cost: float
    after: tuple | None = None


def prefetch_jobs(tables_=None, *, profile: str, seeds=None, runs_dir=None, log=print):
    """The jobs of :func:`prefetch` (unordered; :func:`run_jobs` orders them)."""
    seeds = default_seeds(profile) if seeds is None else seeds
    names = list(TABLE_ROWS) if tables_ is None else list(tables_)
    real = tables_ is None or "table5" in names
    jobs, owner, seen = [], {}, set()  # owner: train hash -> key of the job that trains it
    for table in (t for t in names if t != "table5"):
        for row in rows(table):
            for seed in seeds:
                key = (row, seed)
                if key in seen:
                    continue
                seen.add(key)
                config = experiments.resolve(row.preset, profile, {"optim.seed": seed})
                h = config_hash(config, scope="train")
                args = (row, profile, seed, runs_dir, 1)
                if h in owner:  # another evaluation of a run a job trains: after it, cheap
                    jobs.append(PrefetchJob(key, _prefetch_one, args, 0.0, owner[h]))
                else:
                    owner[h] = key
                    jobs.append(PrefetchJob(key, _prefetch_one, args, train_cost(config)))
    if real:
        from smdnets.paper.realtables import _store, table5_plan

        try:
            plan = table5_plan(profile=profile, runs_dir=runs_dir)
        except (OSError, ValueError) as err:  # no KITTI 2015 copy found
            log(f"[prefetch] table5 fine-tunings skipped: {err}")
            plan = None
        real_rows = plan.rows if plan else ()
        if real_rows:
            store, parents = _store(plan, runs_dir), runs_dir  # parents: the main store
        for row in real_rows:
            for seed in seeds:
                config = experiments.resolve(
                    row.preset, profile, {"optim.seed": seed, **plan.overrides}
                )
                parent = experiments.resolve(config.optim.init_from, profile, {"optim.seed": seed})
                args = (row, profile, seed, store, plan.overrides, parents, 1)
                jobs.append(PrefetchJob(("table5", row, seed), _prefetch_real, args,
                                        train_cost(config),
                                        owner.get(config_hash(parent, scope="train"))))  # fmt: skip
    return jobs


def run_jobs(jobs: list[PrefetchJob], *, workers: int = 2, log=print) -> list[tuple]:
    """Run ``jobs`` on ``workers`` processes, longest ready job first; (key, result) in the
    order they finished.

    A job is ready once the job it waits for (``after``) is done. Only as many jobs as there
    are workers are submitted at a time, so a long job that becomes ready (a fine-tuning whose
    parent just finished) goes before the shorter ones still queued, and no worker blocks on a
    run lock held by another.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    keys = {j.key for j in jobs}
    pending = list(jobs)
    done, finished = set(), []

    def take() -> PrefetchJob | None:
        ready = [j for j in pending if j.after is None or j.after in done or j.after not in keys]
        if not ready:
            return None
        job = max(ready, key=lambda j: j.cost)  # the first of equal costs (table order)
        pending.remove(job)
        return job

    def finish(job, result):
        done.add(job.key)
        finished.append((job.key, result))
        log("[prefetch] {} seed {} done in {:.0f} s".format(*result))

    if workers <= 1:
        while (job := take()) is not None:
            finish(job, job.fn(job.args))
        return finished
    with ProcessPoolExecutor(max_workers=workers) as pool:
        running = {}
        while pending or running:
            while len(running) < workers and (job := take()) is not None:
                running[pool.submit(job.fn, job.args)] = job
            ended, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in ended:
                finish(running.pop(future), future.result())
    return finished


def prefetch(
    tables_: list[str] | None = None,
    *,
    profile: str,
    seeds=None,
    runs_dir=None,
    workers: int = 2,
    log=print,
) -> list[tuple]:
    """Train and evaluate every row of the given tables in parallel worker processes.

    The notebooks then only read cached runs. Each worker runs one training at a time with one
    thread: on a few cores, independent single-threaded runs use them better than one run with
    several threads. ``tables_`` None: Tables 1-4 and the KITTI fine-tunings of Table 5
    (``*-kitti-ft``, :func:`smdnets.paper.realtables.table5_plan`; skipped when no KITTI data
    is found), each queued after the run of its parent. The longest ready training goes first
    (:data:`STEP_COST`); rows that share a run are evaluated after the job that trains it.

    Returns:
        (job key, (preset, seed, seconds)) in the order the jobs finished.
    """
    seeds = default_seeds(profile) if seeds is None else seeds
    jobs = prefetch_jobs(tables_, profile=profile, seeds=seeds, runs_dir=runs_dir, log=log)
    # generate each synthetic benchmark once, here, rather than racing in several workers
    from smdnets.engine.builders import build_dataset, data_root

    roots = {}
    for job in jobs:
        if job.fn is _prefetch_one and job.after is None:
            row, _, seed = job.args[:3]
            config = experiments.resolve(row.preset, profile, {"optim.seed": seed})
            roots.setdefault(data_root(config), config)
    for root, config in roots.items():
        n_test = len(build_dataset(config, config.data.test_split))
        log(f"[prefetch] data {root}: {n_test} test pairs")
    trains = sum(j.after is None or j.fn is _prefetch_real for j in jobs)
    log(f"[prefetch] {trains} runs, {len(jobs)} evaluations, {workers} workers")
    return run_jobs(jobs, workers=workers, log=log)
