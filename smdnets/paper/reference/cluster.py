"""The reference plan's shards as a Dask task graph: one machine's processes, or a cluster.

The project's own pool (:func:`smdnets.paper.reference.reproduce.reproduce`) stays the default on
one machine. For more machines the missing shards are a graph of independent tasks (a KITTI
fine-tuning waits for its parent's task), and Dask runs such a graph unchanged on the local
``processes`` scheduler or on a ``dask.distributed`` cluster, including a SLURM allocation
through ``dask-jobqueue``. Dask is chosen over Snakemake or submitit because it is a small pure
Python dependency whose graph of Python calls maps one to one onto shards (no workflow file,
no per-job interpreter start) and whose one API covers the local test and a cluster.

Each task trains and evaluates one shard (:func:`smdnets.paper.reference.shards.make_shard`) in the
worker that runs it and writes it where the plan's shards live
(:func:`smdnets.paper.reference.acceptance.add_shard`, which serializes the manifest with a file
lock), so a graph that is stopped keeps every shard that finished. The run store must be one folder
that every worker sees (a fine-tuning starts from its parent's checkpoint there).
"""

from __future__ import annotations

__all__ = ["shard_graph", "run_graph"]


def _task(spec, profile: str, runs_dir: str, keep_weights: bool, *parents) -> str:
    """One shard: train, evaluate, write (``parents``: only there to order the graph)."""
    import torch

    from smdnets.engine.runtime import pin_cpu_isa
    from smdnets.paper.reference.acceptance import add_shard
    from smdnets.paper.reference.shards import make_shard

    pin_cpu_isa()  # a fresh worker process: the reference kernels before any tensor op
    torch.set_num_threads(1)
    shard = make_shard(spec, profile=profile, runs_dir=runs_dir, weights=keep_weights)
    weights = shard.pop("_weights", None)
    add_shard(profile, shard, weights=weights)
    return spec.name


def shard_graph(
    *, profile: str = "cpu", seeds=None, presets=None, runs_dir=None, weights_seeds=(0,)
) -> dict:
    """``{shard name: dask.delayed task}`` of the plan's missing shards (filtered by
    ``seeds`` / ``presets``); a fine-tuning's task takes its parent's task as an argument
    when the parent is in the graph. The plan is checked first
    (:func:`smdnets.paper.reference.shards.check_plan`)."""
    import dask

    from smdnets.engine import experiments
    from smdnets.engine.config import get_preset
    from smdnets.paper.reference import committed
    from smdnets.paper.reference.shards import (
        check_plan,
        figure_weight_presets,
        jobs_of,
        plan_specs,
    )

    runs_dir = str(experiments.runs_root(runs_dir))
    frozen = committed.plan(profile) or check_plan(profile, [])
    specs = plan_specs(profile=profile, seeds=frozen["seeds"], runs_dir=runs_dir)
    check_plan(profile, specs)
    todo = jobs_of(specs, seeds=seeds, presets=presets, have=committed.manifest(profile))
    keep = figure_weight_presets()
    tasks: dict = {}
    for spec in sorted(todo, key=lambda s: (s.seed, s.real)):  # parents first
        init = get_preset(spec.preset, profile).optim.init_from if spec.real else None
        parent = tasks.get(f"{init}/seed{spec.seed}") if init else None
        args = (spec, profile, runs_dir, spec.seed in tuple(weights_seeds) and spec.preset in keep)
        task = dask.delayed(_task, pure=False, name=f"shard-{spec.name.replace('/', '-')}")
        tasks[spec.name] = task(*args, *([parent] if parent is not None else []))
    return tasks


def run_graph(tasks: dict, *, scheduler: str = "processes", workers: int = 2) -> list[str]:
    """Run the graph of :func:`shard_graph` (``scheduler``: a Dask scheduler name, e.g.
    ``processes`` or ``synchronous``, or a ``dask.distributed.Client``'s ``get``); returns the
    names of the shards written."""
    import dask

    if not tasks:
        return []
    kwargs = {"num_workers": workers} if isinstance(scheduler, str) else {}
    (names,) = dask.compute(list(tasks.values()), scheduler=scheduler, **kwargs)
    return list(names)
