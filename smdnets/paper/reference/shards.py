"""Result shards: what one training of the reference plan leaves for the book, as one file.

The ``cpu`` reference is the plan of ``book/results/cpu/plan.json`` (seeds, test pairs, the
trainings and their evaluations), frozen before its trainings ran. Each training of it is a
**shard**, committed as ``book/results/<profile>/shards/<preset>/seed<k>.json.gz``: the config
and run key, the training curve, the environment it ran in (commit, CPU model and capability,
threads, torch, wall times), the hash of the training path's code
(:func:`~smdnets.paper.reference.shard_format.training_path_hash`), every evaluation the book's
tables, verdicts and real-data pages read (aggregated metrics and every per-image row) and the
per-pair values of the figure claims (Figs. 1, 3). ``shards/manifest.json`` holds the sha256 and
size of every shard file; a shard is checked against it whenever it is read (:class:`ShardError`
names the file and the fix).

A shard is :func:`make_shard` (train, evaluate, collect) in a run store; which shards a plan
has is :func:`plan_specs`. The book reads committed shards through
:func:`smdnets.paper.reference.committed.reference_evaluation` and the figure helpers
(:mod:`smdnets.paper.figures.claims`) instead of training: ``SMDNETS_SHARDS=off`` turns that
off (a from-scratch build, or the rebuild of a shard). Training them is
:mod:`smdnets.paper.reference.reproduce`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from smdnets.engine import experiments
from smdnets.engine.config import config_hash, to_dict
from smdnets.paper.reference.shard_format import (
    SHARD_VERSION,
    ShardError,
    portable_key,
    shards_enabled,
    training_path_hash,
)
from smdnets.paper.tables.synthetic import EVAL_KEY, PER_IMAGE, TABLE_ROWS, Row, evaluate_row, rows

__all__ = [
    "ShardSpec",
    "check_plan",
    "figure_values",
    "figure_weight_presets",
    "hydrate",
    "jobs_of",
    "make_shard",
    "plan_specs",
]

# ---------------------------------------------------------------------------------------------
# Which shards a plan has


@dataclass(frozen=True)
class ShardSpec:
    """One training of the plan and what is read from it.

    Args:
        preset: the preset that trains the run (the first row of the tables that uses it).
        seed: training seed.
        evaluations: ``(table, Row)`` pairs evaluated on the run (rows sharing the run).
        figures: names of the figure values kept (``fig1``, ``fig3``).
        real: the Table 5 fine-tuning plan's overrides and store apply (``*-kitti-ft``).
    """

    preset: str
    seed: int
    evaluations: tuple = ()
    figures: tuple = ()
    real: bool = False
    overrides: dict = field(default_factory=dict, hash=False, compare=False)
    store: str | None = field(default=None, hash=False, compare=False)

    @property
    def name(self) -> str:
        """``<preset>/seed<k>``: the shard's file name without suffix."""
        return f"{self.preset}/seed{self.seed}"

    def describe(self, profile: str) -> dict:
        """The portable description written into ``plan.json``."""
        changes = {"optim.seed": self.seed, **(self.overrides if self.real else {})}
        config = experiments.resolve(self.preset, profile, changes)
        return {
            "name": self.name,
            "preset": self.preset,
            "seed": self.seed,
            "train_hash": config_hash(config, scope="train"),
            "real": self.real,
            "figures": list(self.figures),
            "evaluations": sorted(
                {f"{t}:{_row_key(r, profile, self)}" for t, r in self.evaluations}
            ),
        }


def _row_config(row: Row, profile: str, seed: int, overrides=None):
    return experiments.resolve(row.preset, profile, {"optim.seed": seed, **(overrides or {})})


def _row_key(row: Row, profile: str, spec: ShardSpec) -> str:
    """The portable evaluation key of ``row`` on the run of ``spec``."""
    config = _row_config(row, profile, spec.seed, spec.overrides if spec.real else None)
    run = experiments.Run(dir=Path("."), config=config)
    where = dict(
        split=row.eval_split,
        postprocess=row.postprocess,
        resolution=row.resolution,
        dataset=row.dataset,
        dataset_kw=row.dataset_kw or None,
    )
    return portable_key(run.evaluation_key(**where))


def _figure_presets() -> dict[str, list[str]]:
    from smdnets.paper.figures.fig1_point_clouds import CLOUD_PRESETS
    from smdnets.paper.figures.fig3_maps import FIG3_PRESET

    fig1 = [p for presets in CLOUD_PRESETS.values() for p in presets.values()]
    return {"fig1": fig1, "fig3": [FIG3_PRESET]}


def figure_weight_presets() -> set[str]:
    """The presets whose seed-0 weights are kept beside their shards: the runs the book's
    figures predict with (Figs. 1, 3, 5, 6, 7 and the real scenes of Tables 5 and 7), so that
    a build draws them without training."""
    from smdnets.paper.figures.fig5_resolution import FIG5_PRESETS
    from smdnets.paper.tables.real import TABLE5_PRESETS, TABLE7_PRESETS

    table4_psm = {r.preset for r in rows("table4") if r.backbone == "psm"}
    found = {p for presets in _figure_presets().values() for p in presets}
    return (
        found
        | set(FIG5_PRESETS.values())
        | set(TABLE5_PRESETS.values())
        | set(TABLE7_PRESETS.values())
        | table4_psm
    )


def plan_specs(*, profile: str, seeds, runs_dir=None, data_root=None) -> list[ShardSpec]:
    """Every shard of a plan: one per training of Tables 1-4, 5 (the KITTI fine-tunings) and
    7, per seed, in seed order (each seed's trainings in table order).

    Rows that share a run (same ``config_hash(scope="train")``) are evaluations of one shard,
    owned by the first preset that trains it; Table 7's rows evaluate Table 4's runs on
    Middlebury. The real-data plans (:func:`smdnets.paper.tables.real.table5_plan`,
    ``table7_plan``) come from ``data_root`` (default: the shipped samples).
    """
    from smdnets.paper.tables import real as real_tables

    table_rows = [(t, r) for t in TABLE_ROWS for r in rows(t)]
    table_rows += [
        ("table7", r)
        for r in real_tables.table7_plan(
            profile=profile, data_root=data_root, runs_dir=runs_dir
        ).rows
    ]
    kitti = real_tables.table5_plan(profile=profile, data_root=data_root, runs_dir=runs_dir)
    figures = _figure_presets()
    out = []
    for seed in seeds:
        owners: dict[str, str] = {}  # train hash -> owner preset
        groups: dict[str, list] = {}
        for table, row in table_rows:
            h = config_hash(_row_config(row, profile, seed), scope="train")
            owner = owners.setdefault(h, row.preset)
            groups.setdefault(owner, []).append((table, row))
        for preset, evaluations in groups.items():
            figs = tuple(f for f, presets in figures.items() if preset in presets)
            out.append(ShardSpec(preset, seed, tuple(evaluations), figs))
        store = str(kitti.store) if kitti.store is not None else None
        for row in kitti.rows:
            out.append(
                ShardSpec(
                    row.preset, seed, (("table5", row),), (), True, dict(kitti.overrides), store
                )
            )
    return out


def check_plan(profile: str, specs: list[ShardSpec], *, check_hash: bool = True) -> dict:
    """The frozen plan, after checking that ``specs`` (made now) are its shards; ShardError
    naming what differs otherwise (the code no longer makes the frozen plan). ``check_hash``:
    also require this checkout's training path to be the freeze's or certified."""
    from smdnets.paper.reference import committed
    from smdnets.paper.reference.acceptance import certified_hashes, current_path_hash

    frozen = committed.plan(profile)
    if frozen is None:
        raise ShardError(
            f"book/results/{profile}/plan.json does not exist: the plan must be "
            "frozen before its shards are trained"
        )
    now = {s.name: s.describe(profile) for s in specs}
    was = {s["name"]: s for s in frozen["shards"]}
    for name in sorted(set(now) | set(was)):
        a, b = now.get(name), was.get(name)
        if a is None or b is None or any(a[k] != b.get(k) for k in a):
            raise ShardError(
                f"shard {name}: this code plans {a}, the frozen plan has {b}; "
                "the plan cannot change after its freeze"
            )
    path_hash = current_path_hash()
    if check_hash and path_hash not in {frozen["path_hash"], *certified_hashes(profile)}:
        raise ShardError(
            f"this checkout's training path (hash {path_hash}) is not the one the "
            f"plan was frozen with ({frozen['path_hash']}) nor certified: its "
            "shards would not be accepted. Certify it first (python -m "
            "smdnets.paper.reference.reproduce --certify NAME retrains a committed "
            "shard and compares it bit for bit)"
        )
    return frozen


def jobs_of(specs: list[ShardSpec], *, seeds=None, presets=None, have=()) -> list[ShardSpec]:
    """The shards still to train: of ``seeds`` / ``presets`` (None: all), not in ``have``."""
    return [
        s
        for s in specs
        if (seeds is None or s.seed in seeds)
        and (presets is None or s.preset in presets)
        and f"{s.name}.json.gz" not in have
    ]


# ---------------------------------------------------------------------------------------------
# Making a shard


def _columns(frame: pd.DataFrame) -> dict:
    """A frame as ``{column: list}`` of plain Python values (floats round-trip in JSON)."""
    return {c: frame[c].tolist() for c in frame.columns}


def _spec_run(spec: ShardSpec, profile: str, runs_dir):
    overrides = {"optim.seed": spec.seed, **(spec.overrides if spec.real else {})}
    store = spec.store if spec.real else runs_dir
    return experiments.run(
        spec.preset,
        profile,
        overrides=overrides,
        runs_dir=store,
        evaluate=False,
        progress=False,
        init_runs_dir=runs_dir,
    )


def figure_values(spec: ShardSpec, run, *, profile: str) -> dict:
    """The per-pair values of the figure claims that ``spec``'s run feeds (its own model)."""
    from smdnets.paper.figures import claims as figure_claims

    out = {}
    if not spec.figures:
        return out
    model = run.load_model()
    if "fig1" in spec.figures:
        params = dict(figure_claims.FIG1_PARAMS)
        out["fig1"] = {
            "params": params,
            "flying": figure_claims.flying_counts(run, model, **params),
        }
    if "fig3" in spec.figures:
        params = dict(figure_claims.FIG3_PARAMS)
        values = figure_claims.map_values(run, model, **params)
        out["fig3"] = {"params": params, "values": values}
    return out


def make_shard(spec: ShardSpec, *, profile: str, runs_dir=None, weights: bool = False) -> dict:
    """Train (if the store lacks it) and evaluate the run of ``spec``; its shard as a dict.

    Args:
        spec: the shard (:func:`plan_specs`).
        profile: the profile of the plan.
        runs_dir: the run store (the Table 5 fine-tunings use their plan's own store, with
            their parents here).
        weights: also return the trained model's weights (``state_dict``) under ``_weights``.
    """
    from smdnets.paper.tables.real import evaluate_real_row

    started = time.time()
    run = _spec_run(spec, profile, runs_dir)
    trained = time.time()
    evaluations = {}
    for table, row in spec.evaluations:
        kw = dict(profile=profile, seed=spec.seed)
        if row.dataset is None:
            result = evaluate_row(row, runs_dir=runs_dir, reference=False, **kw)
        else:
            store = spec.store if spec.real else runs_dir
            result = evaluate_real_row(
                row,
                runs_dir=store,
                init_runs_dir=runs_dir,
                overrides=spec.overrides if spec.real else None,
                reference=False,
                **kw,
            )
        key = portable_key(result[EVAL_KEY])
        entry = evaluations.setdefault(key, {"tables": [], "metrics": None, "per_image": None})
        entry["tables"] = sorted({*entry["tables"], table})
        entry["metrics"] = {k: v for k, v in result.items() if not k.startswith("_")}
        frame = result[PER_IMAGE].drop(columns=["eval"], errors="ignore")
        entry["per_image"] = _columns(frame)
    figures = figure_values(spec, run, profile=profile)
    log = run.train_log
    env = json.loads((run.dir / "env.json").read_text())
    timings = json.loads(p.read_text()) if (p := run.dir / "timings.json").is_file() else {}
    shard = {
        "version": SHARD_VERSION,
        "name": spec.name,
        "preset": spec.preset,
        "profile": profile,
        "seed": spec.seed,
        "real": spec.real,
        "run": run.dir.name,
        "train_hash": config_hash(run.config, scope="train"),
        "config": to_dict(run.config),
        "train_log": _columns(log),
        "evaluations": evaluations,
        "figures": figures,
        "environment": env,
        "path_hash": training_path_hash(),
        "seconds": {
            "train": float(log["time"].max()) if "time" in log and len(log) else None,
            "job": round(time.time() - started, 1),
            "evaluations": {portable_key(k): v for k, v in timings.items()},
            "train_call": round(trained - started, 1),
        },
        "made": {
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "commit": experiments.environment().get("git_sha"),
        },
    }
    if weights:
        shard["_weights"] = run.load_model().state_dict()
    return shard


def hydrate(profile: str, *, runs_dir=None, data_root=None, log=print) -> list[Path]:
    """Write the runs of the committed shards with weights into the run store, finished, so
    that the figure notebooks find them trained: config, weights (as a checkpoint), training
    curve, environment and summary of the shard; the weights are checked against the
    manifest. A run already in the store is left as it is. Returns the run folders written.
    """
    import hashlib

    from smdnets.engine import store
    from smdnets.engine.checkpoint import save_checkpoint
    from smdnets.engine.config import from_dict
    from smdnets.files import atomic_write_json, atomic_write_text
    from smdnets.paper.reference import committed

    if not shards_enabled():
        return []
    written = []
    have = committed.manifest(profile)
    for spec in committed.weighted(profile):
        shard = committed.load(profile, spec["name"])
        entry = have[f"{spec['name']}.json.gz"]["weights"]
        path = committed.shards_dir(profile) / entry["file"]
        data = path.read_bytes() if path.is_file() else b""
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise ShardError(
                f"weights {path} are missing or fail their sha256 check in "
                "the manifest; restore them from git "
                f"(git checkout -- {path})"
            )
        config = from_dict(shard["config"])
        overrides = {}
        if shard.get("real"):
            from smdnets.paper.tables.real import table5_plan

            kitti = table5_plan(profile=profile, data_root=data_root, runs_dir=runs_dir)
            overrides, store_dir = kitti.overrides, kitti.store
            config = experiments.resolve(
                shard["preset"], profile, {"optim.seed": shard["seed"], **overrides}
            )
        else:
            store_dir = runs_dir
        run_dir = experiments.run_dir_for(config, store_dir, tag="")  # reference numerics
        if (run_dir / "checkpoint.pt").is_file():
            continue
        import io

        import torch

        weights = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        run_dir.mkdir(parents=True, exist_ok=True)
        steps = int(config.optim.steps)
        atomic_write_json(run_dir / "config.json", to_dict(config))
        save_checkpoint(
            run_dir / "checkpoint.pt", {"model": weights, "config": to_dict(config), "step": steps}
        )
        atomic_write_text(
            run_dir / "train_log.csv", pd.DataFrame(shard["train_log"]).to_csv(index=False)
        )
        atomic_write_json(run_dir / "env.json", shard["environment"])
        atomic_write_json(
            run_dir / "summary.json",
            {
                "preset": config.preset,
                "profile": profile,
                "step": steps,
                "steps": steps,
                "finished": True,
                "train_hash": config_hash(config, scope="train"),
                "from_shard": spec["name"],
            },
        )
        store.write_manifest(run_dir, store.TRAINING_FILES)
        written.append(run_dir)
        log(
            f"[book] run {run_dir.name} from the committed shard {spec['name']} (weights, "
            "no training)"
        )
    return written
