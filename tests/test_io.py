"""File formats (smdnets.data.io), the sample type, batching and the dataset registry."""

import os

import cv2
import numpy as np
import pytest
import torch

from smdnets.data import create_dataset, list_datasets, register_dataset
from smdnets.data.io import (
    read_calib,
    read_disparity,
    read_image,
    read_pfm,
    write_kitti_png,
    write_pfm,
)
from smdnets.data.sample import StereoSample, check_pair, collate, make_sample


def _disp_with_holes(h=7, w=5, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.5, 80.0, (h, w)).astype(np.float32)
    valid = rng.random((h, w)) > 0.3
    return d, valid


# ------------------------------------------------------------------------------------- PFM
def test_pfm_round_trip_with_inf(tmp_path):
    d, valid = _disp_with_holes()
    write_pfm(tmp_path / "d.pfm", d, valid)
    back, back_valid = read_disparity(tmp_path / "d.pfm")
    np.testing.assert_array_equal(back_valid, valid)
    np.testing.assert_array_equal(back[valid], d[valid])
    assert np.all(back[~valid] == 0)
    assert np.isinf(read_pfm(tmp_path / "d.pfm")[~valid]).all()
    assert [p.name for p in tmp_path.iterdir()] == ["d.pfm"]  # atomic: no temp file left


def test_pfm_rows_are_stored_bottom_to_top(tmp_path):
    d = np.arange(6, dtype=np.float32).reshape(3, 2)  # top row [0, 1]
    write_pfm(tmp_path / "d.pfm", d)
    raw = (tmp_path / "d.pfm").read_bytes()
    assert raw.startswith(b"Pf\n2 3\n-1.0\n")
    first_stored_row = np.frombuffer(raw[len(b"Pf\n2 3\n-1.0\n") :][:8], "<f4")
    np.testing.assert_array_equal(first_stored_row, [4, 5])  # bottom image row comes first


def test_pfm_big_endian_and_scale_magnitude_ignored(tmp_path):
    d = np.array([[1.5, 2.0], [30.25, np.inf]], dtype=np.float32)
    body = np.ascontiguousarray(d[::-1]).astype(">f4").tobytes()
    (tmp_path / "be.pfm").write_bytes(b"Pf\n2 2\n0.003922\n" + body)  # +scale = big-endian
    back, valid = read_disparity(tmp_path / "be.pfm")
    np.testing.assert_array_equal(back, [[1.5, 2.0], [30.25, 0.0]])  # NOT multiplied by scale
    np.testing.assert_array_equal(valid, [[True, True], [True, False]])


def test_pfm_colour_gives_first_channel(tmp_path):
    rgb = np.stack([np.full((2, 3), 7.0), np.full((2, 3), 8.0), np.full((2, 3), 9.0)], -1)
    body = np.ascontiguousarray(rgb[::-1]).astype("<f4").tobytes()
    (tmp_path / "c.pfm").write_bytes(b"PF\n3 2\n-1.0\n" + body)
    d, _ = read_disparity(tmp_path / "c.pfm")
    assert d.shape == (2, 3) and np.all(d == 7.0)


def test_truncated_and_bad_pfm_raise(tmp_path):
    write_pfm(tmp_path / "d.pfm", np.ones((10, 10), np.float32))
    raw = (tmp_path / "d.pfm").read_bytes()
    (tmp_path / "t.pfm").write_bytes(raw[:-20])
    with pytest.raises(ValueError, match=r"t\.pfm.*truncated"):
        read_disparity(tmp_path / "t.pfm")
    (tmp_path / "bad.pfm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(ValueError, match=r"bad\.pfm.*not a valid PFM"):
        read_disparity(tmp_path / "bad.pfm")
    with pytest.raises(FileNotFoundError):
        read_disparity(tmp_path / "missing.pfm")


# ----------------------------------------------------------------------------------- KITTI
def test_kitti_png_round_trip(tmp_path):
    d, valid = _disp_with_holes(9, 11, seed=1)
    d[0, 0], valid[0, 0] = 0.0, True  # a valid zero disparity stays valid (stored as 1/256)
    write_kitti_png(tmp_path / "k.png", d, valid)
    raw = cv2.imread(str(tmp_path / "k.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[0, 0] == 1
    back, back_valid = read_disparity(tmp_path / "k.png")
    np.testing.assert_array_equal(back_valid, valid)
    err = np.abs(back - d)
    err[0, 0] = 0.0  # the clipped valid zero, checked above
    assert err[valid].max() <= 0.5 / 256 + 1e-6
    with pytest.raises(ValueError, match="do not fit"):
        write_kitti_png(tmp_path / "big.png", np.full((2, 2), 300.0))


def test_8bit_png_as_kitti_gt_raises_and_scale_reads_it(tmp_path):
    img = np.array([[0, 4, 8], [12, 255, 1]], dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "disp2.png"), img)
    with pytest.raises(ValueError, match="KITTI GT must be 16-bit"):
        read_disparity(tmp_path / "disp2.png")
    d, valid = read_disparity(tmp_path / "disp2.png", scale=4)
    np.testing.assert_allclose(d, img / 4.0)
    np.testing.assert_array_equal(valid, img > 0)
    cv2.imwrite(str(tmp_path / "disp3.pgm"), img)
    with pytest.raises(ValueError, match="scale="):
        read_disparity(tmp_path / "disp3.pgm")
    np.testing.assert_allclose(read_disparity(tmp_path / "disp3.pgm", scale=16)[0], img / 16.0)


def test_npy_and_corrupt_files(tmp_path):
    d = np.array([[1.0, np.nan], [np.inf, 4.0]], dtype=np.float32)
    np.save(tmp_path / "d.npy", d)
    back, valid = read_disparity(tmp_path / "d.npy")
    np.testing.assert_array_equal(valid, [[True, False], [False, True]])
    np.testing.assert_array_equal(back, [[1.0, 0.0], [0.0, 4.0]])
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ValueError, match=r"bad\.npy"):
        read_disparity(tmp_path / "bad.npy")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(ValueError, match=r"bad\.png.*cannot decode"):
        read_disparity(tmp_path / "bad.png")
    with pytest.raises(ValueError, match="unsupported"):
        read_disparity(tmp_path / "d.tiff")


# ---------------------------------------------------------------------------------- images
def test_read_image_channels_and_depths(tmp_path):
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 255, 128, 0  # orange in RGB
    bgra = np.concatenate([rgb[..., ::-1], np.full((2, 3, 1), 7, np.uint8)], -1)
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    img = read_image(tmp_path / "a.png")
    assert img.shape == (2, 3, 3) and img.dtype == np.float32
    np.testing.assert_allclose(img[0, 0], [1.0, 128 / 255, 0.0], atol=1e-6)
    cv2.imwrite(str(tmp_path / "g.png"), np.full((4, 5), 51, np.uint8))
    assert read_image(tmp_path / "g.png").shape == (4, 5, 3)
    g = read_image(tmp_path / "g.png", grey=True)
    assert g.shape == (4, 5, 1) and np.allclose(g, 0.2)
    assert read_image(tmp_path / "a.png", grey=True).shape == (2, 3, 1)
    cv2.imwrite(str(tmp_path / "w.png"), np.full((2, 2, 3), 65535, np.uint16))
    np.testing.assert_allclose(read_image(tmp_path / "w.png"), 1.0)
    np.save(tmp_path / "a.npy", rgb)  # fast format: RGB order
    np.testing.assert_allclose(read_image(tmp_path / "a.npy"), img)
    rgb[..., ::-1].tofile(tmp_path / "a.raw")  # official raw: BGR
    np.testing.assert_allclose(read_image(tmp_path / "a.raw", shape=(2, 3)), img)


# ----------------------------------------------------------------------------- calibration
CALIB = """cam0=[1038.018 0 322.037; 0 1038.018 243.393; 0 0 1]
cam1=[1038.018 0 375.308; 0 1038.018 243.393; 0 0 1]
doffs=53.271
baseline=176.252
width=718
height=496
ndisp=73
isint=0
vmin=8
vmax=65
dyavg=0.184
dymax=0.423
"""


def test_read_calib(tmp_path):
    (tmp_path / "calib.txt").write_text(CALIB)
    c = read_calib(tmp_path / "calib.txt")
    assert c["cam0"].shape == (3, 3) and c["cam0"][0, 2] == pytest.approx(322.037)
    assert c["cam1"][0, 2] - c["cam0"][0, 2] == pytest.approx(c["doffs"])
    assert (c["width"], c["height"], c["ndisp"], c["vmin"], c["vmax"]) == (718, 496, 73, 8, 65)
    assert isinstance(c["width"], int) and c["baseline"] == pytest.approx(176.252)
    (tmp_path / "short.txt").write_text(CALIB.splitlines()[0] + "\n")
    with pytest.raises(ValueError, match=r"short\.txt.*missing"):
        read_calib(tmp_path / "short.txt")
    (tmp_path / "m.txt").write_text(CALIB.replace("0 0 1]\ncam1", "0 1]\ncam1"))
    with pytest.raises(ValueError, match="3x3"):
        read_calib(tmp_path / "m.txt")


# --------------------------------------------------------------------- sample and collate
def _sample(h=4, w=6, f=2, name="s", right=True):
    rng = np.random.default_rng(0)
    img = rng.random((h, w, 3)).astype(np.float32)
    disp = np.full((h * f, w * f), 8.0, np.float32)
    return make_sample(img, img if right else None, disp, disp > 0, name=name)


def test_make_sample_scale_and_units():
    s = _sample()
    assert s.scale == 2.0 and s.left.shape == (3, 4, 6) and s.disp.shape == (8, 12)
    assert torch.all(s.disp == 4.0)  # 8 GT px = 4 input px
    s2 = make_sample(
        np.zeros((8, 12, 3), np.float32),
        None,
        np.full((8, 12), 8.0, np.float32),
        np.ones((8, 12), bool),
        name="x",
        input_scale=0.25,
    )
    assert s2.left.shape == (3, 2, 3) and s2.scale == 4.0 and torch.all(s2.disp == 2.0)
    with pytest.raises(ValueError, match="aspect"):
        make_sample(
            np.zeros((4, 6, 3), np.float32),
            None,
            np.ones((8, 6), np.float32),
            np.ones((8, 6), bool),
            name="bad",
        )


def test_check_pair_messages():
    with pytest.raises(ValueError, match=r"same size.*\(3, 4, 6\) and \(3, 4, 5\)"):
        check_pair(torch.zeros(3, 4, 6), torch.zeros(3, 4, 5))
    with pytest.raises(ValueError, match="channels"):
        check_pair(torch.zeros(2, 4, 6), None)
    with pytest.raises(TypeError, match="floating"):
        check_pair(torch.zeros(3, 4, 6, dtype=torch.uint8), None)
    with pytest.raises(TypeError, match="torch.Tensor"):
        check_pair(np.zeros((3, 4, 6)), None)


def test_collate():
    batch = collate([_sample(name="a"), _sample(name="b")])
    assert batch["left"].shape == (2, 3, 4, 6) and batch["disp"].shape == (2, 8, 12)
    assert batch["name"] == ["a", "b"] and batch["scale"].tolist() == [2.0, 2.0]
    assert "nocc" not in batch and "calib" not in batch
    with pytest.raises(ValueError, match=r"'left': shapes differ"):
        collate([_sample(), _sample(h=5)])
    with pytest.raises(ValueError, match=r"'right'.*\['m'\]"):
        collate([_sample(), _sample(name="m", right=False)])
    with pytest.raises(ValueError, match="NaN"):
        StereoSample(
            left=torch.zeros(3, 2, 2),
            right=None,
            disp=torch.full((2, 2), float("nan")),
            valid=torch.ones(2, 2, dtype=torch.bool),
        ).validate()


def test_registry():
    names = list_datasets()
    for n in ("unrealstereo4k", "kitti2015", "kitti2012", "middlebury", "eth3d"):
        assert n in names
    with pytest.raises(ValueError, match="valid names: .*middlebury"):
        create_dataset("nope", "/tmp", "train")

    @register_dataset("dummy_for_test")
    def _dummy(root, split="x"):
        return [root, split]

    assert create_dataset("DUMMY_FOR_TEST", "r", "s") == ["r", "s"]
    with pytest.raises(ValueError, match="already registered"):
        register_dataset("dummy_for_test")(lambda root, split: None)


def test_writers_are_atomic_on_failure(tmp_path, monkeypatch):
    write_pfm(tmp_path / "d.pfm", np.ones((2, 2), np.float32))
    before = (tmp_path / "d.pfm").read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        write_pfm(tmp_path / "d.pfm", np.zeros((3, 3), np.float32))
    assert (tmp_path / "d.pfm").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.pfm"]
