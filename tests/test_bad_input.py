"""Bad input fails at once with the right exception type and a message naming problem and fix.

One test per case (issue 8, "Bad input"), across the public API (model, head, queries, sampling,
metrics, losses, post-processing), the datasets and file readers, configs, checkpoints and the
CLI. Each asserts the exception TYPE and, with ``match=``, that the message names the problem.
NaN/inf ground truth is not an error: it is invalid GT, never sampled and never propagated into
metrics or losses (tested here as well). An all-invalid GT map gives NaN metrics by the
documented rule of :mod:`smdnets.metrics` and reports the counts; sampling from it raises.

CLI cases run in-process through ``smdnets.cli.main(argv)`` (it returns the exit status); one
subprocess case (``@pytest.mark.slow``) checks the real ``python -m smdnets`` entry point.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from smdnets import boundaries, losses, metrics, postprocess, query, sampling
from smdnets.backbones import create_backbone, list_backbones
from smdnets.cli import main as cli_main
from smdnets.data import check_pair, create_dataset, read_disparity, read_image, write_pfm
from smdnets.data.kitti import KITTI
from smdnets.data.middlebury import Middlebury
from smdnets.engine import config as C
from smdnets.engine.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_model_state,
    save_checkpoint,
)
from smdnets.head import SMDHead
from smdnets.model import SMDNet

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# Fixtures


@pytest.fixture(scope="module")
def model() -> SMDNet:
    """A small binocular SMDNet (tiny U-Net, stride 32): inputs are 64x64 below."""
    torch.manual_seed(0)
    backbone = create_backbone("unet", max_disp=64, width="tiny")
    return SMDNet(backbone, SMDHead(backbone.feature_dim, hidden=(16,), max_disp=64.0)).eval()


def pair(h=64, w=64, c=3, b=1):
    g = torch.Generator().manual_seed(1)
    return torch.rand(b, c, h, w, generator=g), torch.rand(b, c, h, w, generator=g)


def coords(n=4, h=64, w=64):
    return torch.rand(1, n, 2, generator=torch.Generator().manual_seed(2)) * torch.tensor([w, h])


@pytest.fixture(scope="module")
def gt():
    """A 16x16 GT with a vertical step (edges), rows 0 NaN, row 1 +inf, row 2 -inf."""
    d = torch.full((16, 16), 5.0)
    d[:, 8:] = 12.0
    d[0] = float("nan")
    d[1] = float("inf")
    d[2] = -float("inf")
    return d


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory):
    """A checkpoint of the tiny U-Net bimodal preset, and a left/right PNG pair of 64x64."""
    d = tmp_path_factory.mktemp("ckpt")
    cfg = C.get_preset("unet-bimodal-random", "tiny")
    from smdnets.engine.builders import build_model

    torch.manual_seed(0)
    save_checkpoint(d / "checkpoint.pt", {"model": build_model(cfg).state_dict(),
                                          "config": C.to_dict(cfg)})  # fmt: skip
    rng = np.random.default_rng(0)
    cv2.imwrite(str(d / "l.png"), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    cv2.imwrite(str(d / "r.png"), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    cv2.imwrite(str(d / "r_small.png"), rng.integers(0, 255, (64, 60, 3), dtype=np.uint8))
    return d


def cli(argv, capsys) -> tuple[int, str]:
    """Run the CLI in-process: (exit status, stderr)."""
    try:
        rc = cli_main([str(a) for a in argv])
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code
    return rc, capsys.readouterr().err


def assert_one_line_error(rc, err, *, pattern):
    assert rc != 0
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected a one-line error, got {len(lines)} lines: {err!r}"
    assert re.search(pattern, lines[0]), lines[0]


# ---------------------------------------------------------------------------------------------
# Left / right of different sizes


def test_forward_left_right_of_different_sizes(model):
    left, _ = pair()
    right = torch.rand(1, 3, 64, 60)
    with pytest.raises(ValueError, match=r"left and right must have the same shape.*64, 60"):
        model(left, right, coords())


def test_predict_left_right_of_different_sizes(model):
    left, _ = pair()
    with pytest.raises(ValueError, match=r"left and right must have the same shape"):
        model.predict(left, torch.rand(1, 3, 60, 64), scale=1.0)


def test_check_pair_left_right_of_different_sizes():
    with pytest.raises(ValueError, match=r"left and right must have the same size.*\(3, 8, 9\)"):
        check_pair(torch.rand(3, 8, 8), torch.rand(3, 8, 9))


def test_cli_predict_left_right_of_different_sizes(ckpt_dir, capsys):
    rc, err = cli(["predict", ckpt_dir / "l.png", ckpt_dir / "r_small.png", "--checkpoint",
                   ckpt_dir / "checkpoint.pt", "--out", ckpt_dir / "o1"], capsys)  # fmt: skip
    assert_one_line_error(rc, err, pattern=r"same size.*\(64, 64\).*\(64, 60\).*rectify")


# ---------------------------------------------------------------------------------------------
# Channels, dtypes, non-finite images


def test_forward_wrong_channel_count(model):
    left, right = pair(c=4)
    with pytest.raises(ValueError, match=r"expects 3 channel\(s\) per view, got left with 4"):
        model(left, right, coords())


def test_forward_unbatched_image(model):
    left, right = pair()
    with pytest.raises(ValueError, match=r"left must have shape \(B, C, H, W\), got \(3, 64, 64\)"):
        model(left[0], right[0], coords())


def test_forward_missing_right_view(model):
    with pytest.raises(ValueError, match=r"binocular model needs the right image"):
        model(pair()[0], None, coords())


def test_check_pair_wrong_channel_count():
    with pytest.raises(ValueError, match=r"left must have 1 or 3 channels, got 4"):
        check_pair(torch.rand(4, 8, 8), torch.rand(4, 8, 8))


def test_forward_integer_images(model):
    left, right = (torch.randint(0, 255, (1, 3, 64, 64), dtype=torch.uint8) for _ in range(2))
    with pytest.raises(TypeError, match=r"floating point in \[0, 1\], got dtype torch.uint8"):
        model(left, right, coords())


def test_check_pair_integer_image():
    with pytest.raises(TypeError, match=r"left must be floating point.*uint8"):
        check_pair(torch.zeros(3, 8, 8, dtype=torch.uint8), None)


def test_check_pair_numpy_image():
    with pytest.raises(TypeError, match=r"left must be a torch.Tensor.*ndarray"):
        check_pair(np.zeros((3, 8, 8), np.float32), None)


def test_forward_nan_image(model):
    left, right = pair()
    left[0, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match=r"left image contains NaN or inf"):
        model(left, right, coords())


def test_predict_inf_image(model):
    left, right = pair()
    right[0, 1, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"right image contains NaN or inf"):
        model.predict(left, right, scale=1.0)


def test_check_pair_nan_image():  # fixed in smdnets/data/sample.py
    right = torch.rand(3, 8, 8)
    right[1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match=r"right image contains NaN or inf"):
        check_pair(torch.rand(3, 8, 8), right)


def test_head_integer_features():
    with pytest.raises(TypeError, match=r"features must be a floating-point tensor"):
        SMDHead(8, hidden=(4,))(torch.zeros(1, 3, 8, dtype=torch.long))


def test_head_wrong_feature_dim():
    with pytest.raises(ValueError, match=r"features must have shape \(B, N, 8\).*got \(1, 3, 7\)"):
        SMDHead(8, hidden=(4,))(torch.zeros(1, 3, 7))


def test_soft_argmin_integer_logits():  # fixed in smdnets/postprocess.py (was NotImplementedError)
    with pytest.raises(TypeError, match=r"logits must be floating point.*\.float\(\)"):
        postprocess.soft_argmin(torch.zeros(1, 4, 3, 3, dtype=torch.long))


def test_single_modal_empty_bin_axis():
    with pytest.raises(ValueError, match=r"non-empty bin axis"):
        postprocess.single_modal(torch.zeros(1, 0, 3, 3))


def test_weighted_median_guide_of_another_size():
    with pytest.raises(ValueError, match=r"guide must be .* \(8, 8\) \(the disparity size\)"):
        postprocess.weighted_median(torch.rand(8, 8), torch.rand(3, 9, 9))


# ---------------------------------------------------------------------------------------------
# NaN / inf in GT: invalid, never sampled, never propagated


def test_random_points_never_sample_nonfinite_gt(gt):
    pts, values = sampling.random_points(gt, 5000, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(values).all()
    assert (pts[:, 1] >= 3).all()  # rows 0-2 hold NaN / +inf / -inf


def test_dda_points_never_sample_nonfinite_gt(gt):
    pts, values = sampling.dda_points(gt, 5000, rho=4, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(values).all() and (pts[:, 1] >= 3).all()


def test_boundary_mask_ignores_pairs_with_nonfinite_gt(gt):
    mask = boundaries.boundary_mask(gt)
    assert not mask[:3].any()  # NaN/inf rows are never edges...
    assert mask[3:, 7:9].all() and mask[3:].sum() == 2 * 13  # ...only the real step is


def test_metrics_treat_nonfinite_gt_as_invalid(gt):
    pred = torch.full_like(gt, 6.0)
    finite = torch.isfinite(gt)
    expected = (pred[finite] - gt[finite]).abs().mean()
    assert torch.allclose(metrics.epe(pred, gt), expected)
    assert torch.isfinite(metrics.bad(pred, gt, 1.0))
    assert torch.isfinite(metrics.d1_kitti(pred, gt))
    assert torch.isfinite(metrics.soft_edge_error(pred, gt, 3))
    row = metrics.paper_metrics(pred, gt)
    assert all(np.isfinite(v) for v in row.values()) and row["n_valid"] == int(finite.sum())


def test_losses_treat_nonfinite_gt_as_invalid(gt):
    from smdnets.mixture import MixtureParams

    target = gt.reshape(1, -1)
    pred = torch.full_like(target, 6.0, requires_grad=True)
    finite = torch.isfinite(target)
    loss = losses.l1(pred, target)
    assert torch.isfinite(loss)
    assert torch.allclose(loss, (pred[finite] - target[finite]).abs().mean())
    loss.backward()
    assert torch.isfinite(pred.grad).all()
    ones = torch.ones_like(target)
    params = MixtureParams(mu1=6 * ones, b1=ones, mu2=10 * ones, b2=ones, pi=0.5 * ones)
    assert torch.isfinite(losses.nll(params, target))


# ---------------------------------------------------------------------------------------------
# All-invalid GT: NaN metrics by the documented rule (with counts); sampling raises


def test_paper_metrics_all_invalid_gt_are_nan_with_counts():
    pred, gt = torch.rand(8, 8), torch.full((8, 8), float("nan"))
    row = metrics.paper_metrics(pred, gt)
    assert row["n_valid"] == 0 and row["n_edges"] == 0
    assert all(np.isnan(v) for k, v in row.items() if not k.startswith("n_"))
    assert torch.isnan(metrics.epe(pred, gt)) and torch.isnan(metrics.bad(pred, gt, 3.0))
    assert metrics.epe(pred, gt, reduction="sum") == 0


def test_aggregate_reports_images_without_valid_gt():
    good = metrics.paper_metrics(torch.zeros(8, 8), torch.ones(8, 8))
    empty = metrics.paper_metrics(torch.zeros(8, 8), torch.ones(8, 8), valid_mask=torch.zeros(
        8, 8, dtype=torch.bool))  # fmt: skip
    out = metrics.aggregate([good, empty])
    assert out["n_images"] == 2 and out["n_images_no_valid"] == 1
    assert out["EPE_avg"] == pytest.approx(1.0)  # the empty image does not make the mean NaN


def test_random_points_all_invalid_gt():
    with pytest.raises(ValueError, match=r"no valid pixel \(all masked, NaN or inf\)"):
        sampling.random_points(torch.full((8, 8), float("inf")), 10)


def test_dda_points_all_invalid_mask():
    with pytest.raises(ValueError, match=r"no valid pixel"):
        sampling.dda_points(torch.rand(8, 8), 10, valid=torch.zeros(8, 8, dtype=torch.bool))


def test_losses_all_invalid_gt():
    with pytest.raises(ValueError, match=r"(?i)valid"):
        losses.l1(torch.zeros(1, 4), torch.full((1, 4), float("nan")))


# ---------------------------------------------------------------------------------------------
# Coordinates outside the image


@pytest.mark.parametrize("point", [(70.0, 5.0), (-1.0, 5.0), (5.0, 33.0), (float("nan"), 1.0)])
def test_sample_features_coords_outside_the_image(point):
    with pytest.raises(ValueError, match=r"coords must lie inside the image \[0, 64\] x \[0, 32\]"):
        query.sample_features(torch.rand(1, 4, 8, 16), torch.tensor([[point]]), (32, 64))


def test_sample_features_coords_of_wrong_shape():
    with pytest.raises(ValueError, match=r"coords must be a \(B, N, 2\) tensor"):
        query.sample_features(torch.rand(1, 4, 8, 16), torch.rand(5, 2), (32, 64))


def test_forward_coords_outside_the_image(model):
    left, right = pair()
    with pytest.raises(ValueError, match=r"inside the image \[0, 64\] x \[0, 64\].*clamp or drop"):
        model(left, right, torch.tensor([[[10.0, 64.5]]]))


def test_lookup_nearest_coords_outside_the_map():
    with pytest.raises(ValueError, match=r"coords must lie inside the map \[0, 8\] x \[0, 4\]"):
        sampling.lookup_nearest(torch.rand(4, 8), torch.tensor([[9.0, 1.0]]))


# ---------------------------------------------------------------------------------------------
# max_disp, rho, n


@pytest.mark.parametrize("max_disp", [0, -5.0, float("nan")])
def test_head_non_positive_max_disp(max_disp):
    with pytest.raises(ValueError, match=r"max_disp must be a positive number of input px"):
        SMDHead(8, max_disp=max_disp)


@pytest.mark.parametrize("name", list_backbones())
@pytest.mark.parametrize("max_disp", [0, -64])
def test_backbone_non_positive_max_disp(name, max_disp):
    with pytest.raises(ValueError, match=r"max_disp must be a positive integer \(px\)"):
        create_backbone(name, max_disp=max_disp, width="tiny")


def test_backbone_unknown_name():
    with pytest.raises(ValueError, match=r"unknown backbone 'psmnet'; valid names are \["):
        create_backbone("psmnet")


def test_dda_points_negative_rho():
    with pytest.raises(ValueError, match=r"rho must be a non-negative integer .*got -1"):
        sampling.dda_points(torch.rand(8, 8), 10, rho=-1)


def test_dilate_negative_rho():
    with pytest.raises(ValueError, match=r"rho must be a non-negative integer"):
        boundaries.dilate(torch.zeros(8, 8, dtype=torch.bool), -3)


def test_random_points_n_larger_than_valid_pixels_without_replacement():
    valid = torch.zeros(8, 8, dtype=torch.bool)
    valid[:2] = True
    with pytest.raises(ValueError, match=r"n=100 .* from 16 valid pixels; lower n or use repl"):
        sampling.random_points(torch.rand(8, 8), 100, valid=valid, replacement=False)


def test_dda_points_n_larger_than_valid_pixels_without_replacement():
    with pytest.raises(ValueError, match=r"cannot draw n=\d+ points without replacement"):
        sampling.dda_points(torch.rand(8, 8), 1000, replacement=False)


@pytest.mark.parametrize("n", [0, -3, 2.5])
def test_sampling_non_positive_n(n):
    with pytest.raises(ValueError, match=r"n \(number of points\) must be a positive integer"):
        sampling.random_points(torch.rand(8, 8), n)


# ---------------------------------------------------------------------------------------------
# Datasets: missing root / split (the message lists what was expected where)

LOADER_KW = {"synthetic": {"ensure": False}}
EXPECTED = {  # a path fragment every "missing root" message must name
    "eth3d": "root folder",
    "kitti2012": "training/colored_0",
    "kitti2015": "training/image_2",
    "middlebury": "MiddEval3/trainingQ",
    "synthetic": "make_synthetic.py",
    "unrealstereo4k": "root folder",
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_dataset_missing_root(tmp_path, name):
    root = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError) as info:
        create_dataset(name, root, **LOADER_KW.get(name, {}))
    msg = str(info.value)
    assert str(root) in msg and EXPECTED[name] in msg, msg
    assert not root.exists()  # a failed open creates nothing


def test_unrealstereo4k_missing_split_file_lists_available_splits(tmp_path):
    (tmp_path / "splits").mkdir(parents=True)
    (tmp_path / "splits" / "val.txt").write_text("00000/00000\n")
    with pytest.raises(FileNotFoundError, match=r"split file not found: .*train\.txt.*\['val'\]"):
        create_dataset("unrealstereo4k", tmp_path, "train")


def test_unrealstereo4k_split_lists_missing_files(tmp_path):
    (tmp_path / "splits").mkdir(parents=True)
    (tmp_path / "splits" / "val.txt").write_text("00000/00007\n")
    with pytest.raises(FileNotFoundError, match=r"(?s)3 files .* missing.*00000/Disp0/00007\.npy"):
        create_dataset("unrealstereo4k", tmp_path, "val")


def test_unrealstereo4k_malformed_split_file(tmp_path):
    (tmp_path / "splits").mkdir(parents=True)
    (tmp_path / "splits" / "val.txt").write_text("justaframe\n")
    with pytest.raises(ValueError, match=r"val\.txt:1: expected '<scene>/<frame>'"):
        create_dataset("unrealstereo4k", tmp_path, "val")


def test_kitti_unknown_split(tmp_path):
    for sub in ("image_2", "image_3", "disp_occ_0"):
        (tmp_path / "training" / sub).mkdir(parents=True)
    with pytest.raises(
        ValueError, match=r"unknown KITTI split 'test': use 'train', 'val' or 'all'"
    ):
        create_dataset("kitti2015", tmp_path, "test")


def test_kitti_split_frames_absent(tmp_path):
    for sub in ("image_2", "image_3", "disp_occ_0"):
        (tmp_path / "training" / sub).mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"none of the 160 frames .*/image_2/\d{6}_10\.png"):
        create_dataset("kitti2015", tmp_path, "train")


def test_middlebury_missing_resolution_folder(tmp_path):
    (tmp_path / "MiddEval3" / "trainingQ").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"trainingH: .*MiddEval3/trainingH"):
        create_dataset("middlebury", tmp_path, "trainingH")


def test_middlebury_unknown_split(tmp_path):
    with pytest.raises(ValueError, match=r"unknown Middlebury split 'training'.*trainingQ"):
        create_dataset("middlebury", tmp_path, "training")


def test_eth3d_no_scene_with_gt(tmp_path):
    (tmp_path / "delivery_area_1l").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no scene with images and GT.*disp0GT\.pfm"):
        create_dataset("eth3d", tmp_path)


def test_synthetic_unknown_split(tmp_path):
    (tmp_path / "meta.json").write_text("{}")
    (tmp_path / "splits").mkdir()
    (tmp_path / "splits" / "train.txt").write_text("00000/00000\n")
    with pytest.raises(FileNotFoundError, match=r"split file not found.*\['train'\]"):
        create_dataset("synthetic", tmp_path, "tset", ensure=False)


def test_unknown_dataset_name(tmp_path):
    with pytest.raises(ValueError, match=r"unknown dataset 'kitti'; valid names: .*kitti2015"):
        create_dataset("kitti", tmp_path)


# ---------------------------------------------------------------------------------------------
# Files: truncated PFM, non-16-bit KITTI GT, undecodable images


@pytest.fixture
def pfm(tmp_path):
    path = tmp_path / "disp0GT.pfm"
    write_pfm(path, np.random.default_rng(0).random((20, 30), dtype=np.float32))
    return path


def test_truncated_pfm(tmp_path, pfm):
    raw = pfm.read_bytes()
    (tmp_path / "t.pfm").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"t\.pfm: truncated PFM data: header says 30x20x1"):
        read_disparity(tmp_path / "t.pfm")


def test_pfm_with_a_cut_header(tmp_path, pfm):
    (tmp_path / "h.pfm").write_bytes(pfm.read_bytes()[:6])
    with pytest.raises(ValueError, match=r"not a valid PFM file \(expected a header 'Pf\|PF"):
        read_disparity(tmp_path / "h.pfm")


def test_middlebury_loader_truncated_pfm(tmp_path, pfm):
    scene = tmp_path / "MiddEval3" / "trainingQ" / "Adirondack"
    scene.mkdir(parents=True)
    raw = pfm.read_bytes()
    (scene / "disp0GT.pfm").write_bytes(raw[:-100])
    img = np.zeros((20, 30, 3), np.uint8)
    cv2.imwrite(str(scene / "im0.png"), img)
    cv2.imwrite(str(scene / "im1.png"), img)
    ds = Middlebury(tmp_path, "trainingQ")
    with pytest.raises(ValueError, match=r"Adirondack/disp0GT\.pfm: truncated PFM"):
        ds[0]


def test_kitti_gt_png_that_is_not_16_bit(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.full((10, 12), 40, np.uint8))
    with pytest.raises(
        ValueError, match=r"KITTI GT must be 16-bit \(uint16, value/256\), got uint8"
    ):
        read_disparity(tmp_path / "d.png")


def test_kitti_loader_8_bit_gt(tmp_path):
    train = tmp_path / "training"
    img = np.zeros((10, 12, 3), np.uint8)
    for sub, data in (("image_2", img), ("image_3", img),
                      ("disp_occ_0", np.full((10, 12), 40, np.uint8))):  # fmt: skip
        (train / sub).mkdir(parents=True)
        cv2.imwrite(str(train / sub / "000000_10.png"), data)
    ds = KITTI(tmp_path, frames=["000000"])
    with pytest.raises(ValueError, match=r"disp_occ_0/000000_10\.png: KITTI GT must be 16-bit"):
        ds[0]


def test_multichannel_disparity_png(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.zeros((4, 4, 3), np.uint16))
    with pytest.raises(ValueError, match=r"disparity image must have one channel"):
        read_disparity(tmp_path / "d.png")


def test_undecodable_image(tmp_path):
    (tmp_path / "im0.png").write_bytes(b"\x89PNG\r\n\x1a\n but then nothing")
    with pytest.raises(ValueError, match=r"im0\.png: cannot decode image"):
        read_image(tmp_path / "im0.png")


def test_missing_disparity_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"file not found: .*disp0GT\.pfm"):
        read_disparity(tmp_path / "disp0GT.pfm")


def test_unsupported_disparity_format(tmp_path):
    (tmp_path / "d.exr").write_bytes(b"x")
    with pytest.raises(ValueError, match=r"unsupported disparity format '\.exr' \(pfm, png"):
        read_disparity(tmp_path / "d.exr")


# ---------------------------------------------------------------------------------------------
# Configs: unknown preset / profile / key (the message lists the valid ones)


def test_unknown_preset():
    with pytest.raises(
        ValueError, match=r"unknown preset 'psm-bimodal-dda11'.*'psm-bimodal-dda10'"
    ):
        C.get_preset("psm-bimodal-dda11", "tiny")


def test_unknown_profile():
    with pytest.raises(ValueError, match=r"unknown profile 'huge'; valid profiles are \['tiny'"):
        C.get_preset("psm-bimodal-dda10", "huge")


def test_override_unknown_key():
    cfg = C.get_preset("psm-bimodal-dda10", "tiny")
    with pytest.raises(ValueError, match=r"unknown config key 'sampling.rhoo' \(did you mean 'sam"):
        C.override(cfg, {"sampling.rhoo": 3})


def test_override_bad_value_type():
    cfg = C.get_preset("psm-bimodal-dda10", "tiny")
    with pytest.raises(ValueError, match=r"sampling.rho: expected int, got 'ten'"):
        C.override(cfg, {"sampling.rho": "ten"})


def test_from_dict_unknown_section_key():
    data = C.to_dict(C.get_preset("psm-bimodal-dda10", "tiny"))
    data["model"]["backbon"] = "psm"
    with pytest.raises(ValueError, match=r"unknown 'model' key 'backbon'.*valid keys are \["):
        C.from_dict(data)


def test_from_dict_unknown_top_level_key():
    with pytest.raises(ValueError, match=r"unknown top-level config key 'modell'.*'model'"):
        C.from_dict({"modell": {}})


# ---------------------------------------------------------------------------------------------
# Checkpoints: another architecture, corrupt or truncated files


def test_checkpoint_of_another_backbone(ckpt_dir):
    other = C.get_preset("psm-bimodal-random", "tiny")
    with pytest.raises(CheckpointError, match=r"model.backbone: stored 'unet' vs requested 'psm'"):
        load_checkpoint(ckpt_dir / "checkpoint.pt", config=other)


def test_checkpoint_of_another_output_type(ckpt_dir):
    other = C.get_preset("unet-unimodal-random", "tiny")
    with pytest.raises(CheckpointError, match=r"model.output: stored 'bimodal' vs requested 'un"):
        load_checkpoint(ckpt_dir / "checkpoint.pt", config=other)


def test_weights_into_a_model_of_another_output_type(ckpt_dir):
    from smdnets.engine.builders import build_model

    state = load_checkpoint(ckpt_dir / "checkpoint.pt")["model"]
    unimodal = build_model(C.get_preset("unet-unimodal-random", "tiny"))
    with pytest.raises(CheckpointError, match=r"do not fit this model.*head\.layers\.\d\.weight"):
        load_model_state(unimodal, state)


def test_weights_into_another_backbone(ckpt_dir):
    from smdnets.engine.builders import build_model

    state = load_checkpoint(ckpt_dir / "checkpoint.pt")["model"]
    psm = build_model(C.get_preset("psm-bimodal-random", "tiny"))
    with pytest.raises(CheckpointError, match=r"another backbone.*\d+ missing keys.*unexpected"):
        load_model_state(psm, state)


def test_truncated_checkpoint(tmp_path, ckpt_dir):
    raw = (ckpt_dir / "checkpoint.pt").read_bytes()
    (tmp_path / "c.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match=r"c\.pt \(\d+ bytes\) is truncated or corrupt.*del"):
        load_checkpoint(tmp_path / "c.pt")


def test_empty_checkpoint(tmp_path):
    (tmp_path / "c.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"\(0 bytes\) is truncated or corrupt"):
        load_checkpoint(tmp_path / "c.pt")


def test_bit_flipped_checkpoint(tmp_path, ckpt_dir):
    raw = bytearray((ckpt_dir / "checkpoint.pt").read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # inside a tensor blob: torch itself would load it silently
    (tmp_path / "c.pt").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"corrupt: .* does not match the stored sha256"):
        load_checkpoint(tmp_path / "c.pt")


def test_plain_state_dict_is_not_an_smdnets_checkpoint(tmp_path):
    torch.save({"w": torch.zeros(2)}, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match=r"not an smdnets checkpoint.*converter"):
        load_checkpoint(tmp_path / "c.pt")


def test_missing_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"checkpoint not found: .*none\.pt"):
        load_checkpoint(tmp_path / "none.pt")


# ---------------------------------------------------------------------------------------------
# predict: output size not positive


@pytest.mark.parametrize("out_size", [(0, 10), (10, -1), (2.5, 4), "10x10"])
def test_predict_out_size_not_positive(model, out_size):
    with pytest.raises(ValueError, match=r"out_size must be \(H, W\) with two positive ints"):
        model.predict(*pair(), out_size=out_size)


@pytest.mark.parametrize("scale", [-1, 0, float("inf"), float("nan")])
def test_predict_scale_not_positive(model, scale):
    with pytest.raises(ValueError, match=r"scale must be a positive finite number"):
        model.predict(*pair(), scale=scale)


def test_predict_scale_giving_an_empty_output(model):
    with pytest.raises(ValueError, match=r"scale 0.001 gives an empty output \(0, 0\)"):
        model.predict(*pair(), scale=0.001)


def test_predict_both_scale_and_out_size(model):
    with pytest.raises(ValueError, match=r"give exactly one of out_size=\(H, W\) or scale=s"):
        model.predict(*pair(), scale=2.0, out_size=(10, 10))


def test_predict_unknown_output_key(model):
    with pytest.raises(ValueError, match=r"outputs \['depth'\] are not available; this model gi"):
        model.predict(*pair(), scale=1.0, keys=["depth"])


def test_dense_coords_out_size_not_positive():
    with pytest.raises(ValueError, match=r"out_size must be \(H, W\) with two positive ints"):
        query.dense_coords((0, 10))


def test_predict_dense_non_positive_chunk():
    with pytest.raises(ValueError, match=r"chunk must be a positive int"):
        query.predict_dense(lambda c: {"d": c[..., 0]}, (4, 4), chunk=0)


# ---------------------------------------------------------------------------------------------
# CLI: one-line errors, non-zero exit, no traceback unless --debug


def test_cli_conflicting_scale_and_out_size(tmp_path, capsys):
    rc, err = cli(["predict", "l.png", "r.png", "--scale", "2", "--out-size", "10x10",
                   "--out", tmp_path / "o"], capsys)  # fmt: skip
    assert rc == 2
    assert_one_line_error(rc, err, pattern=r"^smdnets predict: error: --scale and --out-size con")
    assert not (tmp_path / "o").exists()


def test_cli_debug_shows_the_exception(tmp_path):
    from smdnets.cli import CLIError

    with pytest.raises(CLIError, match=r"--scale and --out-size conflict"):
        cli_main(["--debug", "predict", "l.png", "r.png", "--scale", "2", "--out-size",
                  "10x10", "--out", str(tmp_path / "o")])  # fmt: skip


@pytest.mark.parametrize(
    "option, pattern",
    [(["--out-size", "0x10"], r"--out-size must be positive, got '0x10'"),
     (["--out-size", "10by10"], r"--out-size must look like HxW"),
     (["--scale", "-1"], r"--scale must be positive, got -1"),
     (["--focal", "500"], r"--focal and --baseline go together")],
)  # fmt: skip
def test_cli_predict_bad_size_options(ckpt_dir, capsys, option, pattern):
    argv = ["predict", ckpt_dir / "l.png", ckpt_dir / "r.png", "--out", ckpt_dir / "o2"]
    rc, err = cli([*argv, "--checkpoint", ckpt_dir / "checkpoint.pt", *option], capsys)
    assert_one_line_error(rc, err, pattern=pattern)


def test_cli_predict_missing_image(ckpt_dir, capsys):
    rc, err = cli(["predict", ckpt_dir / "l.png", ckpt_dir / "nope.png", "--checkpoint",
                   ckpt_dir / "checkpoint.pt", "--out", ckpt_dir / "o3"], capsys)  # fmt: skip
    assert_one_line_error(rc, err, pattern=r"file not found: .*nope\.png")


def test_cli_predict_corrupt_checkpoint(ckpt_dir, tmp_path, capsys):
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint" * 10)
    rc, err = cli(["predict", ckpt_dir / "l.png", ckpt_dir / "r.png", "--checkpoint",
                   tmp_path / "bad.pt", "--out", tmp_path / "o"], capsys)  # fmt: skip
    assert_one_line_error(rc, err, pattern=r"bad\.pt \(160 bytes\) is truncated or corrupt")


def test_cli_train_unknown_preset(tmp_path, capsys):
    rc, err = cli(["train", "--preset", "psm-bimodal-dda11", "--profile", "tiny", "--runs-dir",
                   tmp_path / "runs", "--quiet"], capsys)  # fmt: skip
    assert_one_line_error(rc, err, pattern=r"unknown preset 'psm-bimodal-dda11'.*dda10")
    assert not (tmp_path / "runs").exists()


def test_cli_train_unknown_config_key(tmp_path, capsys):
    rc, err = cli(["train", "--preset", "psm-bimodal-dda10", "--profile", "tiny", "--runs-dir",
                   tmp_path / "runs", "--quiet", "--set", "sampling.rhoo=3"], capsys)  # fmt: skip
    assert_one_line_error(rc, err, pattern=r"unknown config key 'sampling.rhoo'.*sampling.rho")


def test_cli_evaluate_not_a_run_directory(tmp_path, capsys):
    rc, err = cli(["evaluate", tmp_path], capsys)
    assert_one_line_error(rc, err, pattern=r"is not a run directory \(no config.json\)")


def test_cli_usage_error_exits_2_without_traceback(capsys):
    rc, err = cli(["predict", "l.png"], capsys)
    assert rc == 2 and "Traceback" not in err
    assert "the following arguments are required: right, --out" in err


def test_cli_multiline_error_is_printed_on_one_line(ckpt_dir, tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    changes = {"data.dataset": "kitti2015", "data.root": str(tmp_path / "no-kitti")}
    cfg = C.override(C.get_preset("unet-bimodal-random", "tiny"), changes)
    (run_dir / "config.json").write_text(json.dumps(C.to_dict(cfg)))
    os.link(ckpt_dir / "checkpoint.pt", run_dir / "checkpoint.pt")
    rc, err = cli(["evaluate", run_dir, "--quiet"], capsys)
    assert_one_line_error(rc, err, pattern=r"KITTI 2015: dataset not found.*image_2")


def test_cli_debug_after_the_subcommand(tmp_path):
    from smdnets.cli import CLIError

    with pytest.raises(CLIError, match=r"--scale and --out-size conflict"):
        cli_main(["predict", "l.png", "r.png", "--scale", "2", "--out-size", "10x10", "--out",
                  str(tmp_path / "o"), "--debug"])  # fmt: skip


def test_predict_empty_image(model):
    left = torch.rand(1, 3, 0, 64)
    with pytest.raises(ValueError, match=r"left must have a positive height and width"):
        model.predict(left, left.clone(), scale=1.0)


@pytest.mark.slow
def test_cli_subprocess_one_line_error_and_debug_traceback(tmp_path):
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
    }
    args = ["predict", "l.png", "r.png", "--scale", "2", "--out-size", "10x10", "--out", "o"]
    plain = subprocess.run([sys.executable, "-m", "smdnets", *args], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert plain.returncode == 2
    assert plain.stderr.strip().splitlines() == [
        "smdnets predict: error: --scale and --out-size conflict: give exactly one"
    ]
    assert plain.stdout == ""
    debug = subprocess.run([sys.executable, "-m", "smdnets", "--debug", *args], cwd=tmp_path,
                           env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert debug.returncode != 0
    assert "Traceback (most recent call last)" in debug.stderr
    assert "CLIError: --scale and --out-size conflict" in debug.stderr
