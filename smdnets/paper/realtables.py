"""Tables 5-7 on real data: KITTI 2015 fine-tuning (Table 5), the KITTI submission folder
(Table 6) and generalization to Middlebury v3 (Table 7).

Rows are :class:`smdnets.paper.tables.Row` with the paper's keys, so :func:`reproduce_real` returns
the long frame of :func:`smdnets.paper.tables.reproduce` (ready for
:func:`smdnets.paper.report.side_by_side` and :func:`smdnets.paper.report.claims_real`).

Data (:func:`resolve_data_root`): ``data_root`` (a folder holding ``kitti2015/`` and
``middlebury2014/`` in their official layouts, or the dataset folder itself), else
``$SMDNETS_DATA_ROOT``, else the real samples shipped in the repository under
``data_scripts/samples`` (:func:`smdnets.paper.repository.samples_root`). The samples hold 2 KITTI
2015 frames (000000 and 000046, both in the shipped 160-frame train list) and 8 MiddEval3
trainingQ scenes.

- **Table 5** (:func:`table5_plan`): the ``*-kitti-ft`` presets fine-tune the synthetic runs
  (``optim.init_from``) on the KITTI train frames and are evaluated on the validation frames.
  With the full dataset these are the shipped 160/40 lists. When no validation frame is
  present (the 2 samples), the last available frame is held out (:func:`kitti_split`): fine-
  tuning on 000000, validation on 000046, through explicit frame lists (``frames=`` of the KITTI
  loader for the evaluation; for training, a prepared root that holds only the training
  frames, see below). SEE is computed on instance boundaries when
  ``training/instance/<frame>_10.png`` maps exist, else on disparity jumps of the sparse LiDAR
  GT (:func:`jump_edges`: > 1 input px within a 7x7 window; the 4-neighbour rule of the
  synthetic benchmark finds none on LiDAR GT); :func:`kitti_edge_source` says which.
- The tiny/cpu models have max_disp 64 and were trained on 64x128 inputs: KITTI and Middlebury
  are read with ``DataConfig.input_scale`` (0.25: KITTI 1242x375 -> 310x94 input, disparities
  below ~20 px) while the GT stays at full resolution, so the evaluation is x4 super-resolution.
  Training crops need GT = input x an integer factor, which KITTI's 1242x375 at x0.25 is not,
  and a small crop in the sky has no GT point to sample: :func:`prepare_kitti_root` writes the
  training frames cropped to a multiple of 4 without the top rows that have no LiDAR GT
  (rectified pairs keep their disparities). Validation reads the original, uncropped frames.
- **Table 6** (:func:`write_kitti_submission`): the KITTI online benchmark's folder layout
  ``disp_0/<frame>_10.png`` (uint16, disparity x 256, full-resolution px). The test score can
  only be computed by the online server; offline we check the files (and, on frames with GT,
  their D1 with :func:`submission_d1`).
- **Table 7** (:func:`table7_plan`): the synthetic-benchmark runs of ``psm-original``,
  ``psm-ce-sm`` and ``psm-bimodal-dda10`` (no fine-tuning), evaluated on the MiddEval3
  training scenes with :meth:`smdnets.engine.experiments.Run.evaluate` ``(dataset="middlebury")``.

Evaluations on another dataset are cached by the run store under ``<dataset>:<split>``; that key
does not hold the dataset options (root, frames, input scale), so :func:`evaluate_real_row`
keeps their signature in ``<run>/real_evals.json`` and recomputes when they change.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from smdnets.engine import experiments
from smdnets.paper.report import TABLES
from smdnets.paper.tables import METRICS, PER_IMAGE, PROFILE_NOTES, Row, seed_records

__all__ = [
    "KITTI_SPLIT_LABEL",
    "MIDDLEBURY_SPLIT_LABEL",
    "SUBMISSION_FOLDERS",
    "RealPlan",
    "TABLE5_PRESETS",
    "TABLE7_PRESETS",
    "dataset_root",
    "evaluate_real_row",
    "plan_runs",
    "SparseJumpEdges",
    "jump_edges",
    "kitti_crop_box",
    "kitti_edge_source",
    "kitti_frames",
    "kitti_split",
    "middlebury_setup",
    "paper_table6",
    "prepare_kitti_root",
    "provenance_real",
    "reproduce_real",
    "resolve_data_root",
    "submission_d1",
    "table5_plan",
    "table7_plan",
    "write_kitti_submission",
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
#: Table 6 submission folder of each variant (``<out>/<folder>/disp_0/<frame>_10.png``).
SUBMISSION_FOLDERS = {"original": "psm_original", "+CE+SM": "psm_ce_sm", "+Ours": "psm_smd"}
KITTI_SPLIT_LABEL = "validation (40 of 200 training pairs)"
MIDDLEBURY_SPLIT_LABEL = "training set (generalization)"

#: Middlebury input size per profile, as a factor of the quarter-resolution (Q) images: the
#: tiny/cpu models (max_disp 64, 64x128 training inputs) read Q/4 (~180x120, disparities
#: < 20 px); the paper profile reads Q-size inputs (F GT at x0.25, like 960x540 for 4K GT).
MIDDLEBURY_INPUT_OF_Q = {"tiny": 0.25, "cpu": 0.25, "paper": 1.0}
#: Middlebury resolution preferred per profile (first present is used).
MIDDLEBURY_SPLITS = {
    "tiny": ("trainingQ", "trainingH", "trainingF"),
    "cpu": ("trainingQ", "trainingH", "trainingF"),
    "paper": ("trainingF", "trainingH", "trainingQ"),
}
_OF_Q = {"trainingQ": 1.0, "trainingH": 0.5, "trainingF": 0.25}


# ---------------------------------------------------------------------------------------------
# Data roots


def resolve_data_root(data_root=None) -> tuple[Path, str]:
    """The real-data folder and a sentence saying where it came from.

    ``data_root``, else ``$SMDNETS_DATA_ROOT`` (ignored when empty), else the real samples
    shipped in the source repository (``data_scripts/samples``, see ``SOURCES.md`` there).
    """
    from smdnets.paper.repository import SAMPLES, samples_root

    if data_root:
        source = "data_root parameter"
        root = Path(data_root)
    elif os.environ.get("SMDNETS_DATA_ROOT"):
        source = "$SMDNETS_DATA_ROOT"
        root = Path(os.environ["SMDNETS_DATA_ROOT"])
    elif (samples := samples_root()) is not None:
        return samples, f"the real samples shipped in the repository ({SAMPLES})"
    else:
        raise FileNotFoundError(
            "no real data: neither data_root nor $SMDNETS_DATA_ROOT is set, and this smdnets "
            f"has no source repository with its samples ({SAMPLES}); pass data_root=<folder "
            "with kitti2015/ and middlebury2014/ in their official layouts> "
            "(data_scripts/download_kitti.py, download_middlebury.py)"
        )
    if not root.is_dir():
        raise FileNotFoundError(f"{source} {root} is not a directory")
    return root.resolve(), f"{source} {root.resolve()}"


_LOOKS_LIKE = {
    "kitti2015": lambda p: (p / "training" / "image_2").is_dir(),
    "middlebury": lambda p: p.name == "MiddEval3" or (p / "MiddEval3").is_dir(),
}
_SUBDIRS = {"kitti2015": ("kitti2015", "KITTI2015", "kitti"), "middlebury": ("middlebury2014",
            "middlebury", "MiddEval3")}  # fmt: skip


def dataset_root(data_root, name: str) -> Path:
    """The folder of dataset ``name`` (``kitti2015`` | ``middlebury``) inside ``data_root``.

    ``data_root/<name folder>`` (``kitti2015``; ``middlebury2014``, ``middlebury`` or
    ``MiddEval3``) when it exists, else ``data_root`` itself if it has the dataset's layout.
    """
    if name not in _LOOKS_LIKE:
        raise ValueError(f"unknown dataset {name!r}; valid: {sorted(_LOOKS_LIKE)}")
    root = Path(data_root)
    candidates = [root / sub for sub in _SUBDIRS[name]] + [root]
    for c in candidates:
        if c.is_dir() and _LOOKS_LIKE[name](c):
            return c
    raise FileNotFoundError(
        f"no {name} data under {root}: looked for {', '.join(str(c) for c in candidates)} "
        f"({'training/image_2' if name == 'kitti2015' else 'MiddEval3/training{Q,H,F}'})"
    )


# ---------------------------------------------------------------------------------------------
# KITTI 2015


def kitti_frames(root) -> list[str]:
    """Frames of ``root/training`` with left, right and ``disp_occ_0`` files, sorted."""
    t = Path(root) / "training"
    return sorted(
        p.name[: -len("_10.png")]
        for p in (t / "disp_occ_0").glob("*_10.png")
        if (t / "image_2" / p.name).is_file() and (t / "image_3" / p.name).is_file()
    )


@dataclass(frozen=True)
class KittiSplit:
    """Training and validation frames of a KITTI root and how they were chosen."""

    train: list[str]
    val: list[str]
    how: str
    shipped: bool  # the shipped 160/40 lists (else a hold-out of the available frames)


def kitti_split(root) -> KittiSplit:
    """The shipped 160/40 split restricted to the frames present; if that leaves no training
    or no validation frame (e.g. the 2 samples, both in the train list), the last available
    frame is held out for validation and the others fine-tune."""
    from smdnets.data.kitti import shipped_split

    frames = kitti_frames(root)
    if len(frames) < 2:
        raise ValueError(f"KITTI 2015 at {root}: need >= 2 frames (train + val), got {frames}")
    train_list, val_list = (
        set(shipped_split("kitti2015_train")),
        set(shipped_split("kitti2015_val")),
    )
    train = [f for f in frames if f in train_list]
    val = [f for f in frames if f in val_list]
    if train and val:
        return KittiSplit(
            train, val, f"shipped 160/40 split: {len(train)} train / {len(val)} val frames", True
        )
    train, val = frames[:-1], frames[-1:]
    how = (
        f"{len(frames)} frames, none (or not both parts) of the shipped 160/40 lists: "
        f"fine-tuned on {', '.join(train)}, validated on the held-out {', '.join(val)}"
    )
    return KittiSplit(train, val, how, False)


def kitti_edge_source(root, frames) -> str:
    """Which boundaries SEE uses on ``frames``: instance maps or GT disparity jumps."""
    inst = Path(root) / "training" / "instance"
    have = [f for f in frames if (inst / f"{f}_10.png").is_file()]
    if len(have) == len(frames):
        return f"instance boundaries ({inst}, all {len(frames)} frames)"
    if have:
        return (
            f"instance boundaries on {len(have)} of {len(frames)} frames, disparity jumps "
            "of the sparse GT (jump_edges) on the others"
        )
    return (
        f"disparity jumps of the sparse LiDAR GT (> 1 input px within a 7x7 full-resolution "
        f"window, realtables.jump_edges): no instance maps under {inst} (the KITTI semantics "
        "release provides them)"
    )


def jump_edges(disp, valid, *, threshold: float = 1.0, window: int = 7):
    """Depth-discontinuity pixels of a SPARSE GT map, bool (H, W).

    A valid pixel is an edge if some valid pixel of its ``window`` x ``window`` neighbourhood
    differs by more than ``threshold`` (both sides are marked). The 4-neighbour rule of
    :func:`smdnets.sampling.boundary_mask` finds nothing on KITTI's LiDAR GT, whose valid
    pixels do not touch across a discontinuity (the occluded gap lies between them); a 7 x 7
    window at full resolution bridges the gap.

    Args:
        disp: (H, W) disparity (input px, the package unit); valid: (H, W) bool.
        threshold: jump that makes an edge, in the units of ``disp``.
        window: odd neighbourhood size in pixels of ``disp``'s grid.
    """
    import torch
    import torch.nn.functional as F

    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd number of pixels, got {window}")
    d = torch.as_tensor(disp, dtype=torch.float32)
    v = torch.as_tensor(valid, dtype=torch.bool)
    big = torch.tensor(torch.finfo(torch.float32).max / 4)
    hi = F.max_pool2d(torch.where(v, d, -big)[None, None], window, 1, window // 2)[0, 0]
    lo = -F.max_pool2d(torch.where(v, -d, -big)[None, None], window, 1, window // 2)[0, 0]
    return v & (((hi - d) > threshold) | ((d - lo) > threshold))


class SparseJumpEdges:
    """Dataset transform: ``edges`` = :func:`jump_edges` of the GT where no instance edges
    exist (KITTI without the semantics release's instance maps); instance edges are kept."""

    def __init__(self, threshold: float = 1.0, window: int = 7) -> None:
        self.threshold = float(threshold)
        self.window = int(window)

    def __call__(self, sample):
        import dataclasses

        if sample.edges is not None:
            return sample
        edges = jump_edges(sample.disp, sample.valid, threshold=self.threshold,
                           window=self.window)  # fmt: skip
        return dataclasses.replace(sample, edges=edges)

    def __repr__(self) -> str:
        return f"SparseJumpEdges(threshold={self.threshold:g}, window={self.window})"


def kitti_crop_box(valid: np.ndarray, *, multiple: int, min_height: int) -> tuple[int, int]:
    """(top, width) of the prepared crop of one KITTI frame (rows top.., columns ..width).

    The sparse LiDAR GT leaves the top ~35 % of a KITTI frame (sky) without GT; a small random
    training crop there has no point to sample. Rows above the first one with >= 5 % valid GT
    are dropped, keeping at least ``min_height`` rows (the training crop at GT resolution);
    the kept height and the width are multiples of ``multiple``.
    """
    H, W = valid.shape
    rows = np.flatnonzero(valid.mean(axis=1) >= 0.05)
    first = int(rows[0]) if rows.size else 0
    top = min(first, max(0, H - min_height))
    keep = min(-(-(H - top) // multiple) * multiple, (H // multiple) * multiple)
    top = H - keep  # the kept height rounded up to a multiple (a few more sky rows)
    return top, W - W % multiple


def prepare_kitti_root(src, frames, dst=None, *, multiple: int = 4, min_height: int = 0) -> Path:
    """A KITTI 2015 root holding only ``frames``, cropped for the training pipeline.

    Training crops need GT = input x an integer factor; 1242x375 at ``input_scale`` 0.25 is not
    (310x94, factor 4.006). Each image, GT (and instance map) is cropped to the box of
    :func:`kitti_crop_box`: the sky rows without LiDAR GT on top (keeping >= ``min_height``
    rows) and the ``W % multiple`` right columns are dropped, so the size is a multiple of
    ``multiple`` (rectified pairs: a crop keeps the disparities).

    Args:
        src: a KITTI 2015 root (with ``training/``).
        frames: frame ids to include.
        dst: destination (default ``$SMDNETS_DATA/kitti2015-prep-<hash>``); reused if complete.
        multiple: the factor (``round(1 / input_scale)``).
        min_height: rows to keep at least (the training crop height at GT resolution).

    Returns:
        The prepared root (written atomically: a temporary folder renamed at the end).
    """
    import cv2

    from smdnets.data.io import read_disparity

    src = Path(src).resolve()
    frames = sorted(frames)
    spec = {"src": str(src), "frames": frames, "multiple": multiple, "min_height": min_height}
    if dst is None:
        tag = hashlib.sha256(json.dumps(spec).encode()).hexdigest()[:10]
        store = Path(os.environ.get("SMDNETS_DATA") or "data")
        dst = store / f"kitti2015-prep-{len(frames)}f-m{multiple}-{tag}"
    dst = Path(dst)
    if (dst / ".complete").is_file():
        return dst
    tmp = dst.with_name(dst.name + f".tmp{os.getpid()}")
    boxes = {}
    for frame in frames:
        name = f"{frame}_10.png"
        for sub in ("image_2", "image_3", "disp_occ_0"):
            if not (src / "training" / sub / name).is_file():
                raise FileNotFoundError(f"KITTI frame {frame}: {src / 'training' / sub / name}")
        _, valid = read_disparity(src / "training" / "disp_occ_0" / name)
        top, width = kitti_crop_box(valid, multiple=multiple, min_height=min_height)
        boxes[frame] = [top, width]
        for sub in ("image_2", "image_3", "disp_occ_0", "disp_noc_0", "instance"):
            path = src / "training" / sub / name
            if not path.is_file():
                continue
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # uint16 GT stays uint16
            if img is None:
                raise ValueError(f"{path}: cannot decode")
            out = tmp / "training" / sub / name
            out.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(out), np.ascontiguousarray(img[top:, :width])):
                raise OSError(f"could not write {out}")
    (tmp / ".complete").write_text(json.dumps({**spec, "boxes": boxes}, indent=1) + "\n")
    if dst.exists():  # a concurrent process finished first
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        return dst
    os.replace(tmp, dst)
    return dst


# ---------------------------------------------------------------------------------------------
# Plans: the rows, the training overrides and the data of one table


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


def table5_plan(*, profile: str, data_root=None, runs_dir=None, seed: int = 0) -> RealPlan:
    """Table 5: fine-tune the three PSM variants on KITTI 2015, evaluate on validation frames.

    With the shipped split and ``input_scale`` 1 (paper profile on the full dataset) the
    presets run unchanged in the main store. Otherwise (a hold-out of the samples, or the
    x0.25 input of tiny/cpu) the training frames are prepared (:func:`prepare_kitti_root`),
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
    rows = [
        Row(
            KITTI_SPLIT_LABEL,
            "binocular",
            "psm",
            variant,
            preset,
            eval_split="val",
            dataset="kitti2015",
            dataset_kw=dict(kw),
        )  # fmt: skip
        for variant, preset in TABLE5_PRESETS.items()
    ]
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


def middlebury_setup(root, profile: str) -> tuple[str, float]:
    """(split, input_scale) of Middlebury for ``profile``: the first resolution present of
    :data:`MIDDLEBURY_SPLITS` and the input factor giving :data:`MIDDLEBURY_INPUT_OF_Q`."""
    base = Path(root) if Path(root).name == "MiddEval3" else Path(root) / "MiddEval3"
    for split in MIDDLEBURY_SPLITS[profile]:
        if any((base / split).glob("*/im0.png")):
            return split, min(1.0, MIDDLEBURY_INPUT_OF_Q[profile] / _OF_Q[split])
    raise FileNotFoundError(f"no MiddEval3 training{{Q,H,F}}/<scene>/im0.png under {base}")


def table7_plan(*, profile: str, data_root=None, runs_dir=None, seed: int = 0) -> RealPlan:
    """Table 7: the synthetic-benchmark PSM runs evaluated on the MiddEval3 training scenes."""
    from smdnets.data import create_dataset

    root_all, source = resolve_data_root(data_root)
    root = dataset_root(root_all, "middlebury")
    split, scale = middlebury_setup(root, profile)
    kw = {"root": str(root), "input_scale": scale}
    scenes = create_dataset("middlebury", split=split, **kw).scenes
    rows = [
        Row(
            MIDDLEBURY_SPLIT_LABEL,
            "binocular",
            "psm",
            variant,
            preset,
            eval_split=split,
            dataset="middlebury",
            dataset_kw=dict(kw),
        )  # fmt: skip
        for variant, preset in TABLE7_PRESETS.items()
    ]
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
) -> dict:
    """Train (if needed) and evaluate one row on its dataset; aggregated metrics.

    Like :func:`smdnets.paper.tables.evaluate_row`, but the evaluation is recomputed when the
    dataset options (root, frames, input scale) differ from those of the cached one.
    ``init_runs_dir``: where the synthetic parent run of a fine-tuning row (``optim.init_from``)
    lives, see :func:`smdnets.engine.experiments.run`.
    """
    from smdnets.engine.checkpoint import atomic_write_json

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
        atomic_write_json(path, sigs)
    return {**metrics, PER_IMAGE: run.per_image_rows(run.evaluation_key(**where))}


def _store(plan: RealPlan, runs_dir):
    return plan.store if plan.store is not None else runs_dir


def reproduce_real(
    plan: RealPlan, *, profile: str, seeds=(0,), runs_dir=None, progress: bool = False
) -> pd.DataFrame:
    """The reproduced numbers of a real-data table (long frame, mean/std over seeds).

    Columns as :func:`smdnets.paper.tables.reproduce`, plus ``n_images`` (evaluated pairs).
    """
    records = []
    for row in plan.rows:
        per_seed = [
            evaluate_real_row(
                row,
                profile=profile,
                seed=s,
                runs_dir=_store(plan, runs_dir),
                overrides=plan.overrides,
                progress=progress,
                init_runs_dir=runs_dir,
            )
            for s in seeds
        ]
        records += seed_records(TABLES[plan.table], row, per_seed, metrics=METRICS, profile=profile)
    return pd.DataFrame(records)


def plan_runs(plan: RealPlan, *, profile: str, seed: int = 0, runs_dir=None) -> dict:
    """{variant: Run} of a plan (trained if needed), e.g. for the submission writer."""
    return {
        row.variant: experiments.run(
            row.preset,
            profile,
            overrides={"optim.seed": seed, **plan.overrides},
            runs_dir=_store(plan, runs_dir),
            evaluate=False,
            progress=False,
            init_runs_dir=runs_dir,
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


# ---------------------------------------------------------------------------------------------
# Table 6: the KITTI submission folder


def write_kitti_submission(
    run: experiments.Run, root, out_dir, *, part: str = "testing", frames=None,
    input_scale: float | None = None, device: str = "cpu",
) -> pd.DataFrame:  # fmt: skip
    """Write the KITTI 2015 online-benchmark folder ``<out_dir>/disp_0/<frame>_10.png``.

    Disparities are predicted on the full-resolution grid of each image (SMD queried there,
    the original methods nearest-upsampled), converted from input px to full-resolution px and
    stored as uint16 x 256 (:func:`smdnets.data.io.write_kitti_png`, clipped to its 256 px
    range). The score itself is
    computed only by the KITTI server.

    Args:
        run: a trained (fine-tuned) run.
        root: KITTI 2015 root holding ``<part>/image_2`` and ``image_3``.
        out_dir: the submission folder (``disp_0/`` is created inside).
        part: ``testing`` (the submission) or ``training`` (a check on frames with GT).
        frames: frame ids (default: every ``*_10.png`` of ``<part>/image_2``).
        input_scale: input resize factor (default: the run's ``data.input_scale``).
        device: where to run.

    Returns:
        DataFrame: frame, path, height, width, min and max disparity (full-resolution px).
    """
    from smdnets.data.io import KITTI_MAX_DISP, read_image, write_kitti_png
    from smdnets.data.sample import image_to_tensor, resize_image, scaled_size
    from smdnets.engine.evaluate import predict_sample

    folder = Path(root) / part
    if not (folder / "image_2").is_dir():
        raise FileNotFoundError(
            f"no {folder / 'image_2'}: the KITTI 2015 {part} images are needed "
            "(data_scripts/download_kitti.py)"
        )
    if frames is None:
        frames = sorted(p.name[: -len("_10.png")] for p in (folder / "image_2").glob("*_10.png"))
    if not frames:
        raise FileNotFoundError(f"no *_10.png frames under {folder / 'image_2'}")
    scale = float(run.config.data.input_scale if input_scale is None else input_scale)
    model = run.load_model(device)
    method = "smd" if run.config.model.method == "smd" else "original"
    post = run.config.eval.postprocess if method == "original" else "none"
    out = Path(out_dir) / "disp_0"
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for frame in frames:
        name = f"{frame}_10.png"
        left, right = read_image(folder / "image_2" / name), read_image(folder / "image_3" / name)
        H, W = left.shape[:2]
        size = scaled_size((H, W), scale)
        lt = image_to_tensor(resize_image(left, size))[None].to(device)
        rt = image_to_tensor(resize_image(right, size))[None].to(device)
        pred = predict_sample(model, lt, rt, out_size=(H, W), method=method, postprocess_name=post,
                              chunk=run.config.eval.chunk)["disparity"]  # fmt: skip
        # full-resolution px, clipped to what uint16 / 256 stores (KITTI GT stays below 230)
        disp = np.clip(pred[0].float().cpu().numpy() * (W / size[1]), 0, KITTI_MAX_DISP)
        write_kitti_png(out / name, disp)
        rows.append({"frame": frame, "path": str(out / name), "height": H, "width": W,
                     "min_disp": float(disp.min()), "max_disp": float(disp.max())})  # fmt: skip
    return pd.DataFrame(rows)


def submission_d1(out_dir, gt_root, frames=None) -> pd.DataFrame:
    """Offline D1 (KITTI outliers, percent) of a submission folder on frames that have GT.

    Reads ``<out_dir>/disp_0/<frame>_10.png`` back and compares with
    ``<gt_root>/training/disp_occ_0`` (a round-trip check of the files, not Table 6).
    """
    import torch

    from smdnets.data.io import read_disparity
    from smdnets.metrics import d1_kitti, epe

    sub = Path(out_dir) / "disp_0"
    if frames is None:
        frames = sorted(p.name[: -len("_10.png")] for p in sub.glob("*_10.png"))
    rows = []
    for frame in frames:
        name = f"{frame}_10.png"
        gt_path = Path(gt_root) / "training" / "disp_occ_0" / name
        if not gt_path.is_file():
            continue
        pred, ok = read_disparity(sub / name)
        gt, valid = read_disparity(gt_path)
        if pred.shape != gt.shape:
            raise ValueError(f"{sub / name}: shape {pred.shape} != GT {gt.shape}")
        p, g, v = torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(valid)
        rows.append({"frame": frame, "D1_all": float(d1_kitti(p, g, v)),
                     "EPE": float(epe(p, g, v)), "valid_px": int(v.sum()),
                     "predicted_px": int(ok.sum())})  # fmt: skip
    return pd.DataFrame(rows)


def paper_table6() -> pd.DataFrame:
    """The paper's Table 6 (KITTI 2015 online test set, D1 in percent), one row per method."""
    from smdnets.paper.report import paper_rows

    df = paper_rows("table6")
    wide = df.pivot_table(index=["backbone", "variant"], columns="metric", values="value",
                          sort=False)  # fmt: skip
    order = [f"D1_{a}_{b}" for a in ("all", "noc") for b in ("bg", "fg", "all")]
    return wide[[c for c in order if c in wide.columns]]


def profile_note(profile: str) -> str:
    """What the profile's numbers stand for (:data:`smdnets.paper.tables.PROFILE_NOTES`)."""
    return PROFILE_NOTES[profile]
