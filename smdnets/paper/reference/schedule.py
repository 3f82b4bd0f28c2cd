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
from smdnets.paper.reference.committed import reference_evaluation
from smdnets.paper.tables.seeds import default_seeds
from smdnets.paper.tables.synthetic import TABLE_ROWS, evaluate_row, rows

__all__ = [
    "PrefetchJob",
    "STEP_COST",
    "job_label",
    "plan_commands",
    "prefetch",
    "prefetch_jobs",
    "run_jobs",
    "train_cost",
]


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

    from smdnets.paper.tables.real import evaluate_real_row

    row, profile, seed, store, overrides, init_runs_dir, threads = args
    torch.set_num_threads(threads)
    start = time.perf_counter()
    evaluate_real_row(
        row,
        profile=profile,
        seed=seed,
        runs_dir=store,
        overrides=overrides,
        init_runs_dir=init_runs_dir,
    )
    return row.preset, seed, time.perf_counter() - start


#: Relative cost of one training step by (backbone, method), from the cpu-profile step times of
#: ``smdnets.bench.train_profile`` (one thread; psm SMD = 1): orders the prefetch queue so that
#: the long trainings start first. Unknown pairs count 1.
STEP_COST = {
    ("psm", "smd"): 1.0,
    ("psm", "original"): 0.8,
    ("psm", "ce"): 0.9,
    ("hsm", "smd"): 0.4,
    ("hsm", "original"): 0.25,
    ("hsm", "ce"): 0.9,
    ("unet", "smd"): 0.4,
}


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
    """The jobs of :func:`prefetch` (unordered; :func:`run_jobs` orders them); an evaluation
    that a committed shard holds is no job
    (:func:`smdnets.paper.reference.committed.reference_evaluation`)."""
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
                if reference_evaluation(row, profile=profile, seed=seed) is not None:
                    continue  # read from its committed shard
                config = experiments.resolve(row.preset, profile, {"optim.seed": seed})
                h = config_hash(config, scope="train")
                args = (row, profile, seed, runs_dir, 1)
                if h in owner:  # another evaluation of a run a job trains: after it, cheap
                    jobs.append(PrefetchJob(key, _prefetch_one, args, 0.0, owner[h]))
                else:
                    owner[h] = key
                    jobs.append(PrefetchJob(key, _prefetch_one, args, train_cost(config)))
    if real:
        from smdnets.paper.tables.real import plan_store, table5_plan

        try:
            plan = table5_plan(profile=profile, runs_dir=runs_dir)
        except (OSError, ValueError) as err:  # no KITTI 2015 copy found
            log(f"[prefetch] table5 fine-tunings skipped: {err}")
            plan = None
        real_rows = plan.rows if plan else ()
        if real_rows:
            store, parents = plan_store(plan, runs_dir), runs_dir  # parents: the main store
        for row in real_rows:
            for seed in seeds:
                found = reference_evaluation(
                    row, profile=profile, seed=seed, overrides=plan.overrides
                )
                if found is not None:
                    continue
                config = experiments.resolve(
                    row.preset, profile, {"optim.seed": seed, **plan.overrides}
                )
                parent = experiments.resolve(config.optim.init_from, profile, {"optim.seed": seed})
                args = (row, profile, seed, store, plan.overrides, parents, 1)
                jobs.append(
                    PrefetchJob(
                        ("table5", row, seed),
                        _prefetch_real,
                        args,
                        train_cost(config),
                        owner.get(config_hash(parent, scope="train")),
                    )
                )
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
    (``*-kitti-ft``, :func:`smdnets.paper.tables.real.table5_plan`; skipped when no KITTI data
    is found), each queued after the run of its parent. The longest ready training goes first
    (:data:`STEP_COST`); rows that share a run are evaluated after the job that trains it.

    Returns:
        (job key, (preset, seed, seconds)) in the order the jobs finished.
    """
    seeds = default_seeds(profile) if seeds is None else seeds
    jobs = prefetch_jobs(tables_, profile=profile, seeds=seeds, runs_dir=runs_dir, log=log)
    # generate each synthetic benchmark once, here, rather than racing in several workers
    from smdnets.engine.training_data import build_dataset, data_root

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


# ---------------------------------------------------------------------------------------------
# The same schedule as command lines (smdnets plan)


def job_label(job: PrefetchJob) -> str:
    """A unique, readable name of a prefetch job: ``<split/mode/backbone or table5>/<variant>/
    <preset>/seed<seed>``."""
    row, seed = job.key[-2], job.key[-1]
    where = "table5" if job.fn is _prefetch_real else f"{row.split}/{row.mode}/{row.backbone}"
    return f"{where}/{row.variant}/{row.preset}/seed{seed}"


def _dependency_order(jobs: list[PrefetchJob]) -> list[PrefetchJob]:
    """``jobs`` with every job after the one it waits for (otherwise in their own order)."""
    keys, done, out = {j.key for j in jobs}, set(), []
    while len(out) < len(jobs):
        ready = [j for j in jobs if j.key not in done and (j.after in done or j.after not in keys)]
        if not ready:
            raise ValueError("the prefetch jobs wait for each other in a cycle")
        out += ready
        done |= {j.key for j in ready}
    return out


def _command(*parts) -> str:
    import shlex

    return " ".join(shlex.quote(str(p)) for p in parts)


def _stores(data_dir) -> list:
    from pathlib import Path

    return [] if data_dir is None else ["--data-dir", Path(data_dir).resolve()]


def _train_command(preset, profile, sets, *, runs_dir, data_dir, parents=None, evaluate=True):
    """``smdnets train --preset NAME --profile P --set KEY=VALUE ... --runs-dir DIR ...``."""
    args = ["smdnets", "train", "--preset", preset, "--profile", profile]
    for key, value in sets.items():
        value = ",".join(map(str, value)) if isinstance(value, list | tuple) else value
        args += ["--set", f"{key}={value}"]
    args += ["--runs-dir", experiments.runs_root(runs_dir)]
    if parents is not None:
        args += ["--parent-runs-dir", experiments.runs_root(parents)]
    args += _stores(data_dir)
    return _command(*args, *([] if evaluate else ["--no-eval"]), "--quiet")


def _evaluate_command(row, run_dir, config, owner_config, data_dir) -> tuple[str, str]:
    """(the ``smdnets evaluate RUN_DIR ...`` line of ``row``, its evaluation key).

    ``smdnets evaluate`` reads the run's ``config.json`` (that of the preset that trained it,
    ``owner_config``): every option is given, and the key it makes is checked to be the row's.
    """
    split, post = experiments.Run(dir=run_dir, config=config).eval_defaults(
        row.eval_split, row.postprocess
    )
    key = experiments.Run(dir=run_dir, config=config).evaluation_key(split, post, row.resolution)
    made = experiments.Run(dir=run_dir, config=owner_config)
    if made.evaluation_key(split, post, row.resolution) != key:
        raise ValueError(
            f"{row.preset}: its evaluation {key} is not what smdnets evaluate makes on the run "
            f"of {owner_config.preset}; the two presets' eval.max_images differ"
        )
    return _command(
        "smdnets",
        "evaluate",
        run_dir,
        "--split",
        split,
        "--postprocess",
        post,
        "--resolution",
        row.resolution,
        *_stores(data_dir),
        "--quiet",
    ), key


def plan_commands(
    *, profile: str, seeds=None, runs_dir=None, data_dir=None, log=print
) -> list[dict]:
    """Every training and evaluation of the book build (:func:`prefetch`) as ``smdnets``
    command lines, in dependency order, to run elsewhere (a SLURM array, GNU parallel) into one
    run store that the book build then reads without retraining.

    A row's run is trained by ``smdnets train --preset NAME --profile P --set optim.seed=S``
    (with the preset's own evaluation); a row evaluated otherwise (another split,
    post-processing or output grid) gets an ``smdnets evaluate RUN_DIR ...`` line after it,
    and a row whose evaluation another line makes gets none (its job is listed with that
    line). The KITTI fine-tunings of Table 5 come after the training of their parents, in
    their own store (``--runs-dir``) with their parents in the main one
    (``--parent-runs-dir``); their KITTI evaluation (dataset options that ``smdnets evaluate``
    does not take) is left to the book build. Like :func:`prefetch_jobs`, this prepares the
    KITTI training frames.

    Args:
        profile: ``tiny`` | ``cpu`` | ``paper``.
        seeds: training seeds (default :func:`smdnets.paper.tables.seeds.default_seeds`).
        runs_dir: the main run store (default ``$SMDNETS_RUNS`` or ``./runs``), written into
            every line as an absolute path.
        data_dir: the generated data store, given to every line as ``--data-dir`` (default:
            none given, each line uses ``$SMDNETS_DATA`` or ``./data`` where it runs).
        log: where :func:`prefetch_jobs` reports a skipped table.
    Returns:
        one dict per line: ``command``, ``preset``, ``seed``, ``depends_on`` (indices of the
        lines that must finish first), ``run_dir`` and ``jobs`` (:func:`job_label` of the
        prefetch jobs whose result the line completes: each job on exactly one line; a
        ``--no-eval`` training followed by its evaluation line has none).
    """
    root = experiments.runs_root(runs_dir)
    jobs = prefetch_jobs(profile=profile, seeds=seeds, runs_dir=root, log=log)
    by_key = {j.key: j for j in jobs}
    lines: list[dict] = []
    trains: dict[tuple, int] = {}  # key of a job that trains a run -> index of its train line
    makes: dict[tuple, int] = {}  # (run dir, evaluation key) -> index of the line that makes it

    def add(command, job, run_dir, after) -> int:
        row, _, seed = job.args[:3]
        depends = [trains[after]] if after in trains else []
        lines.append(
            {
                "command": command,
                "preset": row.preset,
                "seed": seed,
                "depends_on": depends,
                "run_dir": str(run_dir),
                "jobs": [],
            }
        )
        return len(lines) - 1

    for job in _dependency_order(jobs):
        row, _, seed = job.args[:3]
        if job.fn is _prefetch_real:
            _, _, _, store, overrides, parents, _ = job.args
            sets = {"optim.seed": seed, **overrides}
            run_dir = experiments.run_dir_for(experiments.resolve(row.preset, profile, sets), store)
            command = _train_command(
                row.preset,
                profile,
                sets,
                runs_dir=store,
                parents=parents,
                data_dir=data_dir,
                evaluate=False,
            )
            trains[job.key] = add(command, job, run_dir, job.after)
            lines[trains[job.key]]["jobs"].append(job_label(job))
            continue
        config = experiments.resolve(row.preset, profile, {"optim.seed": seed})
        owner = job if job.after is None else by_key[job.after]
        owner_config = experiments.resolve(owner.args[0].preset, profile, {"optim.seed": seed})
        run_dir = experiments.run_dir_for(owner_config, root)
        command, key = _evaluate_command(row, run_dir, config, owner_config, data_dir)
        if job.after is None:  # the job that trains the run, with the preset's evaluation
            default = experiments.Run(dir=run_dir, config=config).evaluation_key()
            train = _train_command(
                row.preset,
                profile,
                {"optim.seed": seed},
                runs_dir=root,
                data_dir=data_dir,
                evaluate=key == default,
            )
            trains[job.key] = add(train, job, run_dir, None)
            if key == default:
                makes[(run_dir, key)] = trains[job.key]
        if (run_dir, key) not in makes:  # an evaluation no line makes yet
            makes[(run_dir, key)] = add(command, job, run_dir, owner.key)
        lines[makes[(run_dir, key)]]["jobs"].append(job_label(job))
    return lines
