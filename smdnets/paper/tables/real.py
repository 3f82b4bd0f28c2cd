"""Tables 5-7 on real data: KITTI 2015 fine-tuning (Table 5), the KITTI submission folder
(Table 6) and generalization to Middlebury v3 (Table 7).

Rows are :class:`smdnets.paper.tables.synthetic.Row` with the paper's keys, so
:func:`reproduce_real` returns the long frame of :func:`smdnets.paper.tables.synthetic.reproduce`
(ready for :func:`smdnets.paper.tables.reported.side_by_side` and
:func:`smdnets.paper.tables.claims.claims_real`).

Data (:func:`~smdnets.paper.tables.real_data.resolve_data_root`): ``data_root`` (a folder holding
``kitti2015/`` and ``middlebury2014/`` in their official layouts, or the dataset folder itself),
else ``$SMDNETS_DATA_ROOT``, else the real samples shipped in the repository under
``data_scripts/samples`` (:func:`smdnets.paper.book.repository.samples_root`). The samples hold 2
KITTI 2015 frames (000000 and 000046, both in the shipped 160-frame train list) and 8 MiddEval3
trainingQ scenes.

- **Table 5** (:func:`table5_plan`): the ``*-kitti-ft`` presets fine-tune the synthetic runs
  (``optim.init_from``) on the KITTI train frames and are evaluated on the validation frames.
  With the full dataset these are the shipped 160/40 lists. When no validation frame is present
  (the 2 samples), the last available frame is held out
  (:func:`~smdnets.paper.tables.real_data.kitti_split`): fine-tuning on 000000, validation on
  000046, through explicit frame lists (``frames=`` of the KITTI loader for the evaluation; for
  training, a prepared root that holds only the training frames, see below). SEE is computed on
  instance boundaries when ``training/instance/<frame>_10.png`` maps exist, else on disparity
  jumps of the sparse LiDAR GT (:func:`~smdnets.paper.tables.real_data.jump_edges`: > 1 input px
  within a 7x7 window; the 4-neighbour rule of the synthetic benchmark finds none on LiDAR GT);
  :func:`~smdnets.paper.tables.real_data.kitti_edge_source` says which.
- The tiny/cpu models have max_disp 64 and were trained on 64x128 inputs: KITTI and Middlebury
  are read with ``DataConfig.input_scale`` (0.25: KITTI 1242x375 -> 310x94 input, disparities
  below ~20 px) while the GT stays at full resolution, so the evaluation is x4 super-resolution.
  Training crops need GT = input x an integer factor, which KITTI's 1242x375 at x0.25 is not,
  and a small crop in the sky has no GT point to sample:
  :func:`~smdnets.paper.tables.real_data.prepare_kitti_root` writes the training frames cropped to a
  multiple of 4 without the top rows that have no LiDAR GT (rectified pairs keep their
  disparities). Validation reads the original, uncropped frames.
- **Table 6** (:func:`~smdnets.paper.tables.kitti_submission.write_kitti_submission`): the KITTI
  online benchmark's folder layout ``disp_0/<frame>_10.png`` (uint16, disparity x 256,
  full-resolution px). The test score can only be computed by the online server; offline we check
  the files (and, on frames with GT, their D1 with
  :func:`~smdnets.paper.tables.kitti_submission.submission_d1`).
- **Table 7** (:func:`table7_plan`): the synthetic-benchmark runs of ``psm-original``,
  ``psm-ce-sm`` and ``psm-bimodal-dda10`` (no fine-tuning), evaluated on the MiddEval3 training
  scenes with :meth:`smdnets.engine.experiments.Run.evaluate` ``(dataset="middlebury")``.

The data helpers live in :mod:`smdnets.paper.tables.real_data` and Table 6's submission folder in
:mod:`smdnets.paper.tables.kitti_submission`; this module holds the table plans and their
evaluation.

Evaluations on another dataset are cached by the run store under a key that hashes the dataset
options (:meth:`smdnets.engine.experiments.Run.evaluation_key`: ``<dataset>:<split>:<hash>``);
:func:`evaluate_real_row` also keeps their signature (the resolved root, ``eval.max_images``)
in ``<run>/real_evals.json`` and recomputes when it changes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from smdnets.engine import experiments

# notebooks/table5_6_kitti.ipynb reaches Table 6 as ``real_tables.<name>``: the one re-export
# left (defined and documented in smdnets.paper.tables.kitti_submission)
from smdnets.paper.tables.kitti_submission import SUBMISSION_FOLDERS as SUBMISSION_FOLDERS
from smdnets.paper.tables.kitti_submission import paper_table6 as paper_table6
from smdnets.paper.tables.kitti_submission import submission_d1 as submission_d1
from smdnets.paper.tables.kitti_submission import write_kitti_submission as write_kitti_submission
from smdnets.paper.tables.real_data import (
    SparseJumpEdges,
    dataset_root,
    kitti_edge_source,
    kitti_split,
    middlebury_setup,
    prepare_kitti_root,
    resolve_data_root,
)
from smdnets.paper.tables.reported import TABLES
from smdnets.paper.tables.synthetic import (
    EVAL_KEY,
    METRICS,
    PER_IMAGE,
    PROFILE_NOTES,
    SEED,
    Row,
    seed_records,
)

__all__ = [
    "KITTI_SPLIT_LABEL",
    "MIDDLEBURY_SPLIT_LABEL",
    "TABLE5_PRESETS",
    "TABLE7_PRESETS",
    "RealPlan",
    "evaluate_real_row",
    "plan_runs",
    "plan_store",
    "profile_note",
    "provenance_real",
    "reproduce_real",
    "table5_plan",
    "table7_plan",
]


#: variant (the paper's row name) -> preset.
TABLE5_PRESETS = {
    "original": "psm-original-kitti-ft",
    "+CE+SM": "psm-ce-sm-kitti-ft",
    "+Ours": "psm-bimodal-dda10-kitti-ft",
}
TABLE7_PRESETS = {
    "original": "psm-original",
    "+CE+SM": "psm-ce-sm",
    "+Ours": "psm-bimodal-dda10",
}
KITTI_SPLIT_LABEL = "validation (40 of 200 training pairs)"
MIDDLEBURY_SPLIT_LABEL = "training set (generalization)"


@dataclass
class RealPlan:
    """Everything a real-data table needs: rows, training overrides, store, data description."""

    table: str
    rows: list[Row]
    overrides: dict = field(default_factory=dict)  # applied to every row's training
    store: Path | None = None  # run store of the rows (None: the main store)
    data: dict = field(default_factory=dict)  # what the notebook states about the data


def _input_scale(preset: str, profile: str) -> float:
    from smdnets.engine.config import get_preset

    return float(get_preset(preset, profile).data.input_scale)


def _psm_rows(label: str, presets: dict, *, eval_split: str, dataset: str, kw: dict) -> list[Row]:
    """The binocular PSM rows of a real-data table: one per ``{variant: preset}``."""
    kwargs = dict(eval_split=eval_split, dataset=dataset)
    return [
        Row(label, "binocular", "psm", variant, preset, **kwargs, dataset_kw=dict(kw))
        for variant, preset in presets.items()
    ]


def table5_plan(*, profile: str, data_root=None, runs_dir=None, seed: int = 0) -> RealPlan:
    """Table 5: fine-tune the three PSM variants on KITTI 2015, evaluate on validation frames.

    With the shipped split and ``input_scale`` 1 (paper profile on the full dataset) the
    presets run unchanged in the main store. Otherwise (a hold-out of the samples, or the
    x0.25 input of tiny/cpu) the training frames are prepared
    (:func:`~smdnets.paper.tables.real_data.prepare_kitti_root`),
    ``data.train_split`` is ``all`` (every frame of the prepared root) and the runs go to a
    sub-store ``<runs>/kitti2015-<data tag>/`` initialised from the parent runs' checkpoints in
    the main store (``data.root`` does not enter the run hash, so runs fine-tuned on other
    frames must not share a store).
    """
    from smdnets.engine.config import get_preset

    root_all, source = resolve_data_root(data_root)
    root = dataset_root(root_all, "kitti2015")
    split = kitti_split(root)
    scale = _input_scale(TABLE5_PRESETS["original"], profile)
    multiple = 1 if scale == 1.0 else round(1 / scale)
    if abs(multiple * scale - 1) > 1e-6:
        raise ValueError(f"KITTI input_scale {scale} is not 1/integer; cannot crop exactly")
    kw = {"root": str(root), "input_scale": scale, "transform": SparseJumpEdges()}
    if not split.shipped:
        kw["frames"] = list(split.val)
    rows = _psm_rows(
        KITTI_SPLIT_LABEL, TABLE5_PRESETS, eval_split="val", dataset="kitti2015", kw=kw
    )
    data = {
        "source": source,
        "root": str(root),
        "split": split.how,
        "train_frames": split.train,
        "val_frames": split.val,
        "input_scale": scale,
        "edges": kitti_edge_source(root, split.val),
        "gt": f"full resolution (x{1 / scale:g} the input: super-resolution evaluation)",
    }
    if split.shipped and multiple == 1:
        return RealPlan("table5", rows, {"data.root": str(root)}, None, data)
    crop_h = get_preset(TABLE5_PRESETS["original"], profile).data.crop[0]
    prepared = prepare_kitti_root(
        root, split.train, multiple=multiple, min_height=crop_h * multiple
    )
    tag = prepared.name.replace("kitti2015-prep-", "")
    store = experiments.runs_root(runs_dir) / f"kitti2015-{tag}"
    data["train_root"] = str(prepared)
    data["train_note"] = (
        f"fine-tuning reads {len(split.train)} frame(s) from {prepared} (cropped to a multiple of "
        f"{multiple} px); runs in {store}"
    )
    return RealPlan(
        "table5",
        rows,
        {"data.root": str(prepared), "data.train_split": "all"},
        store,
        data,
    )


def table7_plan(*, profile: str, data_root=None, runs_dir=None, seed: int = 0) -> RealPlan:
    """Table 7: the synthetic-benchmark PSM runs evaluated on the MiddEval3 training scenes."""
    from smdnets.data import create_dataset

    root_all, source = resolve_data_root(data_root)
    root = dataset_root(root_all, "middlebury")
    split, scale = middlebury_setup(root, profile)
    kw = {"root": str(root), "input_scale": scale}
    scenes = create_dataset("middlebury", split=split, **kw).scenes
    rows = _psm_rows(
        MIDDLEBURY_SPLIT_LABEL, TABLE7_PRESETS, eval_split=split, dataset="middlebury", kw=kw
    )
    data = {
        "source": source,
        "root": str(root),
        "split": f"MiddEval3 {split}: {len(scenes)} scenes ({', '.join(scenes)})",
        "scenes": list(scenes),
        "input_scale": scale,
        "edges": "disparity jumps (> 1 input px) of the dense GT",
        "gt": f"full {split} resolution (x{1 / scale:g} the input: super-resolution evaluation)",
        "train": "synthetic benchmark runs of the profile (no fine-tuning)",
    }
    return RealPlan("table7", rows, {}, None, data)


# ---------------------------------------------------------------------------------------------
# Evaluation


def _signature(row: Row, run: experiments.Run) -> str:
    kw = dict(row.dataset_kw)
    if "root" in kw:
        kw["root"] = str(Path(kw["root"]).resolve())
    kw["_max_images"] = run.config.eval.max_images
    return json.dumps({"dataset": row.dataset, **kw}, sort_keys=True, default=str)


def evaluate_real_row(
    row: Row,
    *,
    profile: str,
    seed: int = 0,
    runs_dir=None,
    overrides=None,
    progress=False,
    init_runs_dir=None,
    reference: bool = True,
) -> dict:
    """Train (if needed) and evaluate one row on its dataset; aggregated metrics.

    Like :func:`smdnets.paper.tables.synthetic.evaluate_row`, but the evaluation is recomputed when
    the dataset options (root, frames, input scale) differ from those of the cached one.
    ``init_runs_dir``: where the synthetic parent run of a fine-tuning row (``optim.init_from``)
    lives (default: the main store), see :func:`smdnets.engine.experiments.run`.
    ``reference``: as for :func:`~smdnets.paper.tables.synthetic.evaluate_row` (a committed shard
    first).
    """
    from smdnets.files import atomic_write_json

    if reference:
        from smdnets.paper.reference.committed import reference_evaluation

        found = reference_evaluation(row, profile=profile, seed=seed, overrides=overrides)
        if found is not None:
            return {
                **found["metrics"],
                PER_IMAGE: found["per_image"],
                EVAL_KEY: found["key"],
                SEED: seed,
            }

    run = experiments.run(
        row.preset,
        profile,
        overrides={"optim.seed": seed, **(overrides or {})},
        runs_dir=runs_dir,
        evaluate=False,
        progress=progress,
        init_runs_dir=init_runs_dir,
    )
    post = row.postprocess or run.config.eval.postprocess
    key = experiments.eval_key(f"{row.dataset}:{row.eval_split}", post, row.resolution)
    path = run.dir / "real_evals.json"
    sigs = json.loads(path.read_text()) if path.is_file() else {}
    sig = _signature(row, run)
    force = sigs.get(key) != sig
    where = dict(
        split=row.eval_split,
        postprocess=row.postprocess,
        resolution=row.resolution,
        dataset=row.dataset,
        dataset_kw=row.dataset_kw,
    )
    metrics = run.evaluate(**where, force=force, progress=progress)
    if force:
        sigs = json.loads(path.read_text()) if path.is_file() else {}
        sigs[key] = sig
        atomic_write_json(path, sigs, remove_stale=True)
    key = run.evaluation_key(**where)
    return {**metrics, PER_IMAGE: run.per_image_rows(key), EVAL_KEY: key, SEED: seed}


def plan_store(plan: RealPlan, runs_dir):
    """The store of the plan's runs (its own, e.g. the KITTI store, else ``runs_dir``)."""
    return plan.store if plan.store is not None else runs_dir


def reproduce_real(
    plan: RealPlan, *, profile: str, seeds=(0,), runs_dir=None, progress: bool = False
) -> pd.DataFrame:
    """The reproduced numbers of a real-data table (long frame, mean/std over seeds).

    Columns as :func:`smdnets.paper.tables.synthetic.reproduce`, plus ``n_images`` (evaluated
    pairs).
    """
    records = []
    store = plan_store(plan, runs_dir)
    for row in plan.rows:
        per_seed = [
            evaluate_real_row(
                row,
                profile=profile,
                seed=s,
                runs_dir=store,
                overrides=plan.overrides,
                progress=progress,
                init_runs_dir=runs_dir,  # the parents live in the main store
            )
            for s in seeds
        ]
        records += seed_records(TABLES[plan.table], row, per_seed, metrics=METRICS, profile=profile)
    return pd.DataFrame(records)


def plan_runs(plan: RealPlan, *, profile: str, seed: int = 0, runs_dir=None) -> dict:
    """{variant: Run} of a plan (trained if needed), e.g. for the submission writer."""
    store = plan_store(plan, runs_dir)
    return {
        row.variant: experiments.run(
            row.preset,
            profile,
            overrides={"optim.seed": seed, **plan.overrides},
            runs_dir=store,
            evaluate=False,
            progress=False,
            init_runs_dir=runs_dir,  # the parents live in the main store
        )
        for row in plan.rows
    }


def provenance_real(plan: RealPlan, runs: dict) -> pd.DataFrame:
    """The runs behind a real-data table: variant, preset, run dir, steps, init, evaluations."""
    records = []
    for row in plan.rows:
        run = runs[row.variant]
        log = run.train_log
        path = run.dir / "per_image.csv"
        per = pd.read_csv(path, dtype={"name": str}) if path.is_file() else pd.DataFrame()
        key_prefix = f"{row.dataset}:{row.eval_split}:"  # + the dataset options hash
        names = per[per["eval"].str.startswith(key_prefix)]["name"].tolist() if len(per) else []
        records.append(
            {
                "variant": row.variant,
                "preset": row.preset,
                "run": str(run.dir),
                "steps": int(log["step"].max()) if len(log) else 0,
                "train data": f"{run.config.data.dataset} ({run.config.data.root or 'default'})",
                "init_from": run.config.optim.init_from or "-",
                "evaluated pairs": ", ".join(map(str, names)),
            }
        )
    return pd.DataFrame(records)


def profile_note(profile: str) -> str:
    """What the profile's numbers stand for
    (:data:`smdnets.paper.tables.synthetic.PROFILE_NOTES`)."""
    return PROFILE_NOTES[profile]
