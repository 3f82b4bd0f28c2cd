"""Table 6: the KITTI 2015 online-benchmark submission folder, its offline check, the paper's
numbers.

:func:`write_kitti_submission` writes ``disp_0/<frame>_10.png`` (uint16, disparity x 256,
full-resolution px). The test score can only be computed by the online server; offline
:func:`submission_d1` checks the files on frames with GT.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from smdnets.arrays import to_numpy
from smdnets.engine import experiments
from smdnets.engine.config import predict_method

__all__ = ["SUBMISSION_FOLDERS", "paper_table6", "submission_d1", "write_kitti_submission"]

#: Table 6 submission folder of each variant (``<out>/<folder>/disp_0/<frame>_10.png``).
SUBMISSION_FOLDERS = {"original": "psm_original", "+CE+SM": "psm_ce_sm", "+Ours": "psm_smd"}


def write_kitti_submission(
    run: experiments.Run,
    root,
    out_dir,
    *,
    part: str = "testing",
    frames=None,
    input_scale: float | None = None,
    device: str = "cpu",
) -> pd.DataFrame:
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
    from smdnets.engine.predictors import build_predictor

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
    method = predict_method(run.config)
    post = run.config.eval.postprocess if method == "original" else "none"
    predictor = build_predictor(method=method, post_process=post, chunk=run.config.eval.chunk)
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
        pred = predictor(model, lt, rt, out_size=(H, W)).disparity
        # full-resolution px, clipped to what uint16 / 256 stores (KITTI GT stays below 230)
        disp = np.clip(to_numpy(pred[0], np.float32) * (W / size[1]), 0, KITTI_MAX_DISP)
        write_kitti_png(out / name, disp)
        rows.append(
            {
                "frame": frame,
                "path": str(out / name),
                "height": H,
                "width": W,
                "min_disp": float(disp.min()),
                "max_disp": float(disp.max()),
            }
        )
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
        rows.append(
            {
                "frame": frame,
                "D1_all": float(d1_kitti(p, g, v)),
                "EPE": float(epe(p, g, v)),
                "valid_px": int(v.sum()),
                "predicted_px": int(ok.sum()),
            }
        )
    return pd.DataFrame(rows)


def paper_table6() -> pd.DataFrame:
    """The paper's Table 6 (KITTI 2015 online test set, D1 in percent), one row per method."""
    from smdnets.paper.tables.reported import paper_rows

    df = paper_rows("table6")
    wide = df.pivot_table(
        index=["backbone", "variant"], columns="metric", values="value", sort=False
    )
    order = [f"D1_{a}_{b}" for a in ("all", "noc") for b in ("bg", "fg", "all")]
    return wide[[c for c in order if c in wide.columns]]
