"""`smdnets predict` on your own images with the shipped model: files, sizes, units."""

import json

import cv2
import numpy as np
import pytest

from smdnets.cli import main
from smdnets.data.io import read_disparity
from smdnets.engine.predict import load_model_from_checkpoint, shipped_checkpoint
from smdnets.pointcloud import read_ply

KNOWN_DISPARITY = 3  # px


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A 48x80 textured pair of constant disparity KNOWN_DISPARITY px: left(x) = right(x - d)."""
    rng = np.random.default_rng(0)
    d = KNOWN_DISPARITY
    wide = (rng.uniform(size=(48, 80 + d, 3)) * 255).astype(np.uint8)
    wide = cv2.GaussianBlur(wide, (3, 3), 0)
    folder = tmp_path_factory.mktemp("pair")
    cv2.imwrite(str(folder / "left.png"), wide[:, :-d])
    cv2.imwrite(str(folder / "right.png"), wide[:, d:])
    return folder


def test_prediction_recovers_the_known_disparity(pair, tmp_path):
    """The shipped cpu model on a pair of known constant disparity (input px, scale 1)."""
    out = tmp_path / "known"
    args = ["predict", str(pair / "left.png"), str(pair / "right.png"), "--scale", "1"]
    assert main([*args, "--out", str(out)]) == 0
    disp = np.load(out / "disparity.npy")
    # away from the borders: the left d columns have no match in the right view
    inner = disp[4:-4, KNOWN_DISPARITY + 8 : -4]
    assert abs(float(np.median(inner)) - KNOWN_DISPARITY) < 0.6
    assert np.mean(np.abs(inner - KNOWN_DISPARITY) < 1.0) > 0.9


def test_shipped_checkpoint_has_provenance():
    path = shipped_checkpoint()
    sidecar = json.loads(path.with_suffix(".json").read_text())
    assert sidecar["preset"] == "psm-bimodal-dda10" and sidecar["profile"] == "cpu"
    model, config = load_model_from_checkpoint(path)
    assert config.model.output == "bimodal" and model.head.output == "bimodal"


def test_predict_writes_maps_at_a_non_integer_scale(pair, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["predict", str(pair / "left.png"), str(pair / "right.png"), "--scale", "2.5"]
    assert main([*args, "--out", str(out), "--focal", "100", "--baseline", "0.1"]) == 0
    disp = np.load(out / "disparity.npy")
    assert disp.shape == (120, 200)  # round(48 * 2.5), round(80 * 2.5)
    assert np.isfinite(disp).all() and (disp >= 0).all() and disp.max() <= 64
    pfm, valid = read_disparity(out / "disparity.pfm")
    np.testing.assert_array_equal(pfm, disp)
    assert valid.all()
    entropy = np.load(out / "entropy.npy")
    assert entropy.shape == disp.shape and np.isfinite(entropy).all()
    points, colors = read_ply(out / "points.ply")
    assert len(points) == disp.size and colors.shape == points.shape
    # depth = focal * baseline / disparity (input px), whatever the output grid
    np.testing.assert_allclose(np.sort(points[:, 2]), np.sort((10.0 / disp).ravel()), rtol=1e-4)
    assert "disparity.pfm" in capsys.readouterr().out


def test_predict_explicit_size_and_conflicts(pair, tmp_path, capsys):
    args = ["predict", str(pair / "left.png"), str(pair / "right.png")]
    assert main([*args, "--out-size", "50x70", "--out", str(tmp_path / "o")]) == 0
    assert np.load(tmp_path / "o" / "disparity.npy").shape == (50, 70)
    assert main([*args, "--out-size", "0x70", "--out", str(tmp_path / "p")]) == 2
    assert "must be positive" in capsys.readouterr().err


def test_predict_chunk_bytes_equals_chunk(pair, tmp_path, capsys):
    args = ["predict", str(pair / "left.png"), str(pair / "right.png"), "--scale", "2"]
    model, _ = load_model_from_checkpoint(None)
    points = model.chunk_size(chunk_bytes=300 * model.head.bytes_per_point())
    assert points == 256  # rounded down to whole blocks of 256 points
    assert main([*args, "--out", str(tmp_path / "b"), "--chunk-bytes",
                 str(300 * model.head.bytes_per_point())]) == 0  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "c"), "--chunk", "256"]) == 0
    np.testing.assert_array_equal(
        np.load(tmp_path / "b" / "disparity.npy"), np.load(tmp_path / "c" / "disparity.npy")
    )
    with pytest.raises(SystemExit):  # argparse: the two options exclude each other
        main([*args, "--out", str(tmp_path / "d"), "--chunk", "5", "--chunk-bytes", "100"])
    capsys.readouterr()


def test_predict_bfloat16_recovers_the_known_disparity(pair, tmp_path):
    """--precision bfloat16: the same files, float32 maps, the known disparity recovered as in
    float32 (bfloat16 rounding only)."""
    args = ["predict", str(pair / "left.png"), str(pair / "right.png"), "--scale", "1"]
    assert main([*args, "--out", str(tmp_path / "f"), "--precision", "bfloat16"]) == 0
    assert main([*args, "--out", str(tmp_path / "g")]) == 0
    low, ref = (np.load(tmp_path / d / "disparity.npy") for d in ("f", "g"))
    assert low.dtype == np.float32 and low.shape == ref.shape
    inner = low[4:-4, KNOWN_DISPARITY + 8 : -4]
    assert abs(float(np.median(inner)) - KNOWN_DISPARITY) < 0.6
    assert np.median(np.abs(low - ref)) < 0.05
    with pytest.raises(SystemExit):  # argparse: not a precision
        main([*args, "--out", str(tmp_path / "h"), "--precision", "float16"])


def test_predict_writes_kitti_pngs_in_output_px(pair, tmp_path, capsys):
    """--format kitti: uint16 = 256 x the disparity in px of the OUTPUT grid (KITTI's format),
    read back by the KITTI reader to 1/256 px; without --checkpoint the model is named."""
    out = tmp_path / "k"
    args = ["predict", str(pair / "left.png"), str(pair / "right.png"), "--scale", "2"]
    assert main([*args, "--format", "kitti", "--out", str(out)]) == 0
    from smdnets.engine.predict import shipped_checkpoint

    named = [ln for ln in capsys.readouterr().err.splitlines() if "shipped model" in ln]
    assert len(named) == 1 and shipped_checkpoint().name in named[0]
    assert "trained on the synthetic benchmark only" in named[0]
    names = sorted(p.name for p in out.iterdir())
    assert names == [".smdnets-predict", "disparity.npy", "disparity_kitti.png", "entropy.npy"]
    disp = np.load(out / "disparity.npy")
    kitti = read_disparity(out / "disparity_kitti.png")[0]
    np.testing.assert_allclose(kitti, disp * 2, atol=0.5 / 256 + 1e-6)
    assert main([*args, "--format", "jpeg", "--out", str(tmp_path / "j")]) == 1
    assert "unknown output format" in capsys.readouterr().err
