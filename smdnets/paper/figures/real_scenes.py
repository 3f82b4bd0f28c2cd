"""Real scenes on the real-data pages (Tables 5/6 on KITTI, Table 7 on Middlebury).

:func:`scene_maps` predicts one shipped (or downloaded) real scene of a real-data table's plan
with the original PSMNet and with SMD, on the GT grid and with the evaluation protocol
(:func:`smdnets.paper.figures.runs.predict_gt`: SMD queried at the GT pixel centres, the original
nearest-upsampled). The zoom is centred on a depth boundary chosen from the GT alone
(:func:`smdnets.paper.figures.fig6_qualitative.discontinuity_center`), never from a prediction.
:func:`plot_scene` draws it with :func:`smdnets.plotting.compare_scene` (one colour scale for the
GT and both predictions, one for both error maps; KITTI's sparse GT drawn dilated).
:func:`scene_clouds` turns the GT and both predictions into point clouds with the scene's own
calibration (Middlebury's ``calib.txt``), flying pixels flagged as in Figs. 1 and 7
(:func:`smdnets.paper.figures.fig1_point_clouds.clouds_of`), for
:func:`smdnets.paper.figures.fig1_point_clouds.plot_point_clouds`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

__all__ = [
    "SCENE_METHODS",
    "RealScene",
    "plot_scene",
    "scene_clouds",
    "scene_maps",
    "scene_sample",
]

#: The two methods shown: the original backbone and SMD (variant names of the plans' rows).
SCENE_METHODS = ("original", "+Ours")
_TITLES = {"original": "original PSMNet", "+Ours": "SMD (+Ours)"}


@dataclass
class RealScene:
    """One real scene on the GT grid (H, W), disparities in input px.

    Attributes:
        name, dataset: the scene and its dataset (``kitti2015``, ``middlebury``).
        image: (H, W, 3) left image in [0, 1], nearest-upsampled from the input.
        gt: (H, W) GT, NaN where invalid; sparse: whether the GT is sparse (KITTI's LiDAR).
        disparity, error: method title -> (H, W) prediction and ``|pred - gt|`` (NaN where the
            GT is invalid).
        metrics: per-method metrics of this scene (SEE3_avg, EPE_avg, ...).
        center, patch: the zoom: (x, y) in GT px and its side.
        runs: method title -> run directory name.
        sample: the StereoSample the maps were made from (calibration, colours, valid mask).
    """

    name: str
    dataset: str
    image: np.ndarray
    gt: np.ndarray
    sparse: bool
    disparity: dict[str, np.ndarray]
    error: dict[str, np.ndarray]
    metrics: pd.DataFrame
    center: tuple[int, int]
    patch: int
    runs: dict[str, str] = field(default_factory=dict)
    sample: object = None


def scene_sample(plan, index: int = 0):
    """Scene ``index`` of the evaluation split of a real-data plan (a StereoSample)."""
    from smdnets.data import create_dataset

    row = plan.rows[0]
    data = create_dataset(row.dataset, split=row.eval_split, **dict(row.dataset_kw))
    if not 0 <= index < len(data):
        raise ValueError(f"scene index {index} out of range: the split has {len(data)} scenes")
    return data[index]


def scene_maps(plan, runs: dict, *, index: int = 0, patch: int | None = None) -> RealScene:
    """Predict scene ``index`` of ``plan`` with the original backbone and SMD.

    Args:
        plan: a :class:`smdnets.paper.tables.real.RealPlan` (``table5_plan`` / ``table7_plan``).
        runs: ``{variant: Run}`` of the plan (:func:`smdnets.paper.tables.real.plan_runs`); the
            variants :data:`SCENE_METHODS` are used.
        index: the scene of the evaluation split.
        patch: zoom side in GT px (default: a third of the smaller GT side).
    """
    import torch

    from smdnets import metrics
    from smdnets.engine.evaluate import resize_nearest
    from smdnets.paper.figures.fig6_qualitative import discontinuity_center
    from smdnets.paper.figures.runs import predict_gt

    missing = [m for m in SCENE_METHODS if m not in runs]
    if missing:
        raise ValueError(f"the runs lack {missing}; got {sorted(runs)}")
    sample = scene_sample(plan, index)
    gt_t, valid_t = sample.disp.float(), sample.valid.bool()
    disparity, error, rows, names = {}, {}, [], {}
    for variant in SCENE_METHODS:
        run = runs[variant]
        title = _TITLES.get(variant, variant)
        pred = np.asarray(predict_gt(run.load_model(), run, sample), dtype=np.float32)
        pred_t = torch.from_numpy(pred)
        stats = metrics.paper_metrics(pred_t, gt_t, valid_t, sample.edges)
        rows.append({"method": title, **stats})
        disparity[title] = pred
        err = np.abs(pred - gt_t.numpy())
        error[title] = np.where(valid_t.numpy(), err, np.nan)
        names[title] = run.dir.name
    H, W = gt_t.shape[-2:]
    image = resize_nearest(sample.left, (H, W))
    image = image.repeat(3, 1, 1) if image.shape[0] == 1 else image[:3]
    side = int(patch) if patch is not None else max(16, min(H, W) // 3)
    center = discontinuity_center(gt_t, valid_t, patch=side)
    return RealScene(
        name=str(sample.name),
        dataset=plan.rows[0].dataset,
        image=image.permute(1, 2, 0).numpy(),
        gt=np.where(valid_t.numpy(), gt_t.numpy(), np.nan),
        sparse=float(valid_t.float().mean()) < 0.5,
        disparity=disparity,
        error=error,
        metrics=pd.DataFrame(rows).set_index("method"),
        center=(int(center[0]), int(center[1])),
        patch=side,
        runs=names,
        sample=sample,
    )


def plot_scene(scene: RealScene, *, title: str = "", max_error: float | None = None):
    """The figure of :func:`smdnets.plotting.compare_scene` for one real scene (its metrics are
    ``scene.metrics``)."""
    from smdnets.plotting import compare_scene

    return compare_scene(
        scene.image,
        scene.gt,
        scene.disparity,
        scene.error,
        center=scene.center,
        patch=scene.patch,
        vmax_error=max_error,
        sparse=5 if scene.sparse else 0,
        title=title or f"{scene.dataset} {scene.name}",
    )


def scene_clouds(scene: RealScene) -> dict:
    """Point clouds of the GT and of both predictions of ``scene`` (from :func:`scene_maps`),
    with the scene's calibration when it has one.

    Returns:
        ``{"GT": cloud, method title: cloud, ...}`` as
        :func:`smdnets.paper.figures.fig1_point_clouds.clouds_of` (points where the GT is valid).
    """
    from smdnets.paper.figures.fig1_point_clouds import clouds_of

    sample = scene.sample
    return clouds_of({"GT": sample.disp.numpy(), **scene.disparity}, sample)
