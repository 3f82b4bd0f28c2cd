"""Train the shards of the frozen reference plan: ``smdnets reproduce`` / ``make reproduce``.

Every shard of ``book/results/<profile>/plan.json`` not yet committed is trained, evaluated
and written in the committed layout (:func:`smdnets.paper.reference.acceptance.add_shard`), on
``workers`` one-thread processes, the lowest seed first (so that whole seeds complete early)
and within a seed the longest training first; a Table 5 fine-tuning waits for the shard of
its parent. Each finished shard is written at once, so a run that is stopped loses only the
shards in flight, and a rerun continues with the missing ones. The same jobs as command lines
for a cluster: ``smdnets reproduce --print`` (each line one shard).

The plan is checked before anything trains: the shards
:func:`smdnets.paper.reference.shards.plan_specs` makes now must be the frozen ones, and this
checkout's training path must be the freeze's
(:func:`smdnets.paper.reference.shard_format.training_path_hash`) or certified by a bit-identical
retrain.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from smdnets.paper.reference import committed
from smdnets.paper.reference.acceptance import add_shard
from smdnets.paper.reference.shard_format import ShardError
from smdnets.paper.reference.shards import ShardSpec, check_plan, jobs_of, make_shard, plan_specs
from smdnets.paper.reference.spot_check import certify, spot_check

__all__ = [
    "cluster_lines",
    "gather",
    "main",
    "reproduce",
    "status_lines",
]


def _cost(spec: ShardSpec, profile: str) -> float:
    from smdnets.engine import experiments
    from smdnets.paper.reference.schedule import train_cost

    return train_cost(experiments.resolve(spec.preset, profile))


def _job(args):
    import torch

    spec, profile, runs_dir, weights = args
    torch.set_num_threads(1)
    return make_shard(spec, profile=profile, runs_dir=runs_dir, weights=weights)


def _prepare_data(specs: list[ShardSpec], profile: str, log) -> None:
    """Generate each synthetic benchmark once, here, before the workers race for it."""
    from smdnets.engine import experiments
    from smdnets.engine.training_data import build_dataset, data_root

    roots = {}
    for spec in specs:
        if not spec.real:
            config = experiments.resolve(spec.preset, profile, {"optim.seed": spec.seed})
            roots.setdefault(data_root(config), config)
    for root, config in roots.items():
        sizes = {s: len(build_dataset(config, s)) for s in ("train", "test", "ood")}
        log(f"[reproduce] data {root}: {sizes}")


def reproduce(
    *,
    profile: str = "cpu",
    seeds=None,
    presets=None,
    workers: int = 2,
    runs_dir=None,
    weights_seeds=(0,),
    log=print,
) -> list[str]:
    """Train and commit (write) the missing shards of the plan; returns the names written.

    Args:
        profile: the plan's profile.
        seeds, presets: only these (None: every missing shard of the plan).
        workers: one-thread worker processes.
        runs_dir: the run store the trainings are cached in (a stopped run resumes there).
        weights_seeds: seeds whose trained weights are written beside their shards (the
            figures of the book read them instead of training).
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from smdnets.engine import experiments
    from smdnets.paper.reference.shards import figure_weight_presets

    runs_dir = experiments.runs_root(runs_dir)
    frozen = committed.plan(profile)
    if frozen is None:
        check_plan(profile, [])
    specs = plan_specs(profile=profile, seeds=frozen["seeds"], runs_dir=runs_dir)
    check_plan(profile, specs)
    todo = jobs_of(specs, seeds=seeds, presets=presets, have=committed.manifest(profile))
    total = len(specs)
    log(
        f"[reproduce] {committed.progress(profile)[0]} of {total} shards committed; "
        f"{len(todo)} to train on {workers} workers"
    )
    if not todo:
        return []
    _prepare_data(todo, profile, log)
    names = {s.name for s in todo}
    from smdnets.engine.config import get_preset

    parent = {}
    for s in todo:
        init = get_preset(s.preset, profile).optim.init_from if s.real else None
        parent[s.name] = f"{init}/seed{s.seed}" if init else None
    costs = {s.name: _cost(s, profile) for s in todo}
    keep_presets = figure_weight_presets()
    pending, running, done, written = list(todo), {}, set(), []
    started = time.time()

    def take():
        ready = [
            s
            for s in pending
            if parent[s.name] is None or parent[s.name] not in names or parent[s.name] in done
        ]
        if not ready:
            return None
        low = min(s.seed for s in ready)
        job = max((s for s in ready if s.seed == low), key=lambda s: costs[s.name])
        pending.remove(job)
        return job

    def finish(spec, shard):
        weights = shard.pop("_weights", None)
        add_shard(profile, shard, weights=weights)
        done.add(spec.name)
        written.append(spec.name)
        k, n = committed.progress(profile)
        left = sum(costs[s.name] for s in pending) + sum(costs[s.name] for s in running.values())
        rate = (time.time() - started) / max(sum(costs[x] for x in done), 1e-9)
        log(
            f"[reproduce] {spec.name} done in {shard['seconds']['job']:.0f} s "
            f"(train {shard['seconds']['train_call']:.0f} s): {k} of {n} shards committed; "
            f"this batch {len(written)} of {len(todo)}, "
            f"about {left * rate / 60:.0f} min left"
        )

    with ProcessPoolExecutor(max_workers=workers) as pool:
        while pending or running:
            while len(running) < workers and (job := take()) is not None:
                keep = job.seed in tuple(weights_seeds) and job.preset in keep_presets
                args = (job, profile, runs_dir, keep)
                running[pool.submit(_job, args)] = job
                log(f"[reproduce] {job.name} started")
            if not running:
                raise ShardError("the remaining shards wait for parents that are not planned")
            ended, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in ended:
                spec = running.pop(future)
                finish(spec, future.result())
    return written


def status_lines(profile: str = "cpu") -> list[str]:
    """What is committed and what remains, one line per seed."""
    frozen = committed.plan(profile)
    if frozen is None:
        return [f"no plan for {profile}"]
    have = committed.manifest(profile)
    k, n = committed.progress(profile)
    lines = [f"{k} of {n} shards of the {profile} plan committed"]
    for seed in frozen["seeds"]:
        names = [s["name"] for s in frozen["shards"] if int(s["seed"]) == int(seed)]
        got = [x for x in names if f"{x}.json.gz" in have]
        missing = [x.split("/")[0] for x in names if f"{x}.json.gz" not in have]
        tail = f"; missing: {', '.join(missing)}" if 0 < len(missing) < len(names) else ""
        lines.append(f"seed {seed}: {len(got)} of {len(names)}{tail}")
    return lines


def cluster_lines(profile: str, *, seeds=None, presets=None, runs_dir=None) -> list[str]:
    """One command line per missing shard (lowest seed first; a fine-tuning after its parent's
    line), for a cluster or GNU parallel: ``smdnets reproduce --presets P --seeds K``. Each line
    writes its shard into ``book/results/<profile>/shards/`` of the checkout it runs in; gather
    them with ``python -m smdnets.paper.reference.reproduce gather OTHER_CHECKOUT``."""
    import shlex

    from smdnets.engine import experiments

    frozen = committed.plan(profile) or check_plan(profile, [])
    specs = plan_specs(profile=profile, seeds=frozen["seeds"], runs_dir=runs_dir)
    check_plan(profile, specs)
    todo = jobs_of(specs, seeds=seeds, presets=presets, have=committed.manifest(profile))
    root = experiments.runs_root(runs_dir)
    order = sorted(todo, key=lambda s: (s.seed, s.real))
    return [
        " ".join(
            shlex.quote(str(p))
            for p in (
                "smdnets",
                "reproduce",
                "--profile",
                profile,
                "--presets",
                s.preset,
                "--seeds",
                s.seed,
                "--workers",
                1,
                "--runs-dir",
                root,
            )
        )
        for s in order
    ]


def gather(profile: str, other: Path, *, log=print) -> list[str]:
    """Copy the shards another checkout trained (its ``book/results/<profile>/shards/``) into
    this one, each checked (its sha256 in that checkout's manifest,
    :func:`smdnets.paper.reference.acceptance.acceptance` here) and compared with a committed shard
    of the same name, if any; returns the names."""
    from smdnets.paper.reference.shard_format import read_shard

    folder = Path(other) / "book" / "results" / profile / committed.SHARDS
    path = folder / committed.MANIFEST
    if not path.is_file():
        raise ShardError(f"{path} does not exist: {other} has no shards of {profile}")
    import json

    theirs = json.loads(path.read_text())["shards"]
    have = committed.manifest(profile)
    added = []
    for rel, entry in sorted(theirs.items()):
        shard = read_shard(folder / rel, sha256=entry["sha256"])
        weights = None
        if "weights" in entry:
            import io

            import torch

            data = (folder / entry["weights"]["file"]).read_bytes()
            weights = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        if rel in have:
            from smdnets.paper.reference.shard_format import shard_numbers

            ours = shard_numbers(committed.load(profile, rel.removesuffix(".json.gz")))
            new = shard_numbers(shard)
            same = sum(new.get(k) == v for k, v in ours.items())
            log(f"[gather] {rel}: committed already; {same} of {len(ours)} numbers identical")
            continue
        add_shard(profile, shard, weights=weights)
        added.append(shard["name"])
        log(f"[gather] {rel} added")
    return added


def _main(argv=None) -> int:
    from smdnets.engine.runtime import pin_cpu_isa

    parser = argparse.ArgumentParser(prog="smdnets reproduce", description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="cpu")
    parser.add_argument("--seeds", default=None, help="comma-separated seeds (default: all)")
    parser.add_argument("--presets", default=None, help="comma-separated presets (default: all)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--runs-dir", default=None, help="run store (default $SMDNETS_RUNS)")
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--status", action="store_true", help="print the progress and exit")
    what.add_argument(
        "--print",
        action="store_true",
        dest="print_lines",
        help="print one command line per missing shard (a cluster)",
    )
    what.add_argument(
        "--spot-check",
        metavar="NAME",
        default=None,
        help="retrain committed shard NAME (preset/seedK) and compare",
    )
    what.add_argument(
        "--certify",
        metavar="NAME",
        default=None,
        help="as --spot-check; on identity certify this training path",
    )
    what.add_argument(
        "--gather", metavar="CHECKOUT", default=None, help="add the shards another checkout trained"
    )
    parser.add_argument("--record", default=None, help="--spot-check: write the result here")
    parser.add_argument(
        "--engine",
        choices=("pool", "dask"),
        default="pool",
        help="pool: this machine's worker processes (default); dask: the shards "
        "as a Dask task graph on the local processes scheduler "
        "(smdnets.paper.reference.cluster; pip install dask)",
    )
    args = parser.parse_args(argv)
    pin_cpu_isa()
    from smdnets.paper.tables.seeds import parse_seeds

    seeds = parse_seeds(args.seeds, source="--seeds") if args.seeds else None
    presets = [p for p in args.presets.split(",") if p] if args.presets else None
    if args.status:
        print("\n".join(status_lines(args.profile)))
        return 0
    if args.print_lines:
        print(
            "\n".join(
                cluster_lines(args.profile, seeds=seeds, presets=presets, runs_dir=args.runs_dir)
            )
        )
        return 0
    if args.gather:
        gather(args.profile, Path(args.gather))
        return 0
    if args.spot_check or args.certify:
        import torch

        from smdnets.engine import experiments

        torch.set_num_threads(1)
        runs = experiments.runs_root(args.runs_dir)
        if args.certify:
            certify(args.profile, args.certify, runs_dir=runs)
            return 0
        result = spot_check(args.profile, args.spot_check, runs_dir=runs)
        if args.record:
            from smdnets.files import atomic_write_json

            atomic_write_json(Path(args.record), result, indent=1)
        return 0 if result["identical"] == result["total"] else 1
    if args.engine == "dask":
        from smdnets.paper.reference.cluster import run_graph, shard_graph

        tasks = shard_graph(
            profile=args.profile, seeds=seeds, presets=presets, runs_dir=args.runs_dir
        )
        print(f"[reproduce] dask graph: {len(tasks)} shards on {args.workers} processes")
        for name in run_graph(tasks, workers=args.workers):
            print(f"[reproduce] {name} written")
        return 0
    reproduce(
        profile=args.profile,
        seeds=seeds,
        presets=presets,
        workers=args.workers,
        runs_dir=args.runs_dir,
    )
    return 0


def main(argv=None) -> int:
    """``smdnets reproduce`` / ``python -m smdnets.paper.reference.reproduce``: the command line,
    with a one-line error (exit 1) for a plan or shard problem."""
    import sys

    try:
        return _main(argv)
    except (ShardError, FileNotFoundError) as err:
        print(f"smdnets reproduce: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
