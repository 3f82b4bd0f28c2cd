"""Real-dataset loaders: values on the shipped samples (data_scripts/samples) and tmp layouts.

Values (valid ranges, invalid fractions) are those measured and recorded in
``data_scripts/samples/SOURCES.md``. Photometric checks warp the right image with the GT (left
pixel x matches right pixel x - d) and require the lowest error at offset 0 compared with +-2 px.
"""

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from smdnets.data import (
    ETH3D,
    KITTI,
    Middlebury,
    UnrealStereo4K,
    collate,
    create_dataset,
    instance_edges,
    read_disparity,
    read_image,
    write_kitti_png,
    write_pfm,
)

MB = "middlebury2014"
# scene: (valid min, valid max, invalid %) from SOURCES.md
MIDDLEBURY = {
    "Adirondack": (9.46, 63.04, 0.3),
    "ArtL": (19.25, 55.50, 0.2),
    "Motorcycle": (9.18, 62.88, 2.1),
    "MotorcycleE": (9.18, 62.88, 2.1),
    "Piano": (10.13, 51.44, 5.4),
    "PianoL": (10.13, 51.44, 5.4),
    "Playroom": (9.76, 73.58, 5.4),
    "Recycle": (9.34, 55.85, 1.7),
}


def warp_error(left, right, disp, valid, offset=0.0, sign=-1.0):
    """Mean |left - right(x + sign (d + offset))| over valid pixels that stay inside the image.

    Args: left/right (H, W, C) float arrays, disp (H, W) px, valid (H, W) bool.
    """
    h, w = disp.shape
    xr = np.arange(w)[None, :] + sign * (disp + offset)
    x0 = np.floor(xr).astype(int)
    a = (xr - x0)[..., None]
    ok = valid & (x0 >= 0) & (x0 + 1 < w)
    x0 = np.clip(x0, 0, w - 2)
    rows = np.arange(h)[:, None]
    warped = right[rows, x0] * (1 - a) + right[rows, x0 + 1] * a
    return float(np.abs(warped - left).mean(-1)[ok].mean())


def assert_photometric_right(sample):
    """The right-view GT maps right pixel x to left pixel x + d (warp the left image)."""
    left = sample.left.permute(1, 2, 0).numpy()
    right = sample.right.permute(1, 2, 0).numpy()
    disp, valid = sample.disp_right.numpy(), sample.valid_right.numpy()
    errs = {o: warp_error(right, left, disp, valid, o, sign=1.0) for o in (-2, 0, 2)}
    assert errs[0] < 0.9 * min(errs[-2], errs[2]), errs


def assert_photometric(sample, disp=None, valid=None):
    left = sample.left.permute(1, 2, 0).numpy()
    right = sample.right.permute(1, 2, 0).numpy()
    disp = sample.disp.numpy() if disp is None else disp
    valid = sample.valid.numpy() if valid is None else valid
    errs = {o: warp_error(left, right, disp, valid, o) for o in (-2, 0, 2)}
    assert errs[0] < 0.9 * min(errs[-2], errs[2]), errs
    return errs[0]


# -------------------------------------------------------------------------------- Middlebury
@pytest.mark.realdata
def test_middlebury_values_and_orientation(realdata):
    ds = Middlebury(realdata / MB, "trainingQ")
    assert ds.scenes == sorted(MIDDLEBURY)
    for i, scene in enumerate(ds.scenes):
        s = ds[i]
        lo, hi, invalid_pct = MIDDLEBURY[scene]
        d = s.disp[s.valid]
        assert float(d.min()) == pytest.approx(lo, abs=0.006)
        assert float(d.max()) == pytest.approx(hi, abs=0.006)
        assert 100 * (1 - s.valid.float().mean().item()) == pytest.approx(invalid_pct, abs=0.06)
        assert s.scale == 1.0 and s.left.shape[1:] == s.disp.shape
        assert s.nocc is not None and not (s.nocc & ~s.valid).any()
        assert s.calib["width"] == s.disp.shape[1] and s.calib["height"] == s.disp.shape[0]
    s = ds[ds.scenes.index("Adirondack")]
    assert_photometric(s)
    # Not flipping the PFM rows (the classic bug) breaks the consistency.
    flipped = s.disp.numpy()[::-1]
    left, right = s.left.permute(1, 2, 0).numpy(), s.right.permute(1, 2, 0).numpy()
    good = warp_error(left, right, s.disp.numpy(), s.valid.numpy())
    assert warp_error(left, right, flipped, s.valid.numpy()[::-1]) > 1.5 * good
    assert s.disp_right is None  # disp1GT.pfm of Adirondack is not shipped (SOURCES.md)
    art = ds[ds.scenes.index("ArtL")]
    assert art.disp_right is not None and art.disp_right.shape == art.disp.shape
    assert_photometric_right(art)
    assert ds[ds.scenes.index("MotorcycleE")].disp_right is None  # none in MiddEval3 either


@pytest.mark.realdata
def test_middlebury_calib_values(realdata):
    s = Middlebury(realdata / MB, "Q", scenes=["Adirondack"])[0]
    c = s.calib
    assert c["cam0"][0, 0] == pytest.approx(1038.018) and c["doffs"] == pytest.approx(53.271)
    assert c["baseline"] == pytest.approx(176.252) and c["ndisp"] == 73
    assert (c["vmin"], c["vmax"]) == (8, 65)
    d = s.disp[s.valid]  # GT lies inside the stated [vmin, vmax] up to rounding
    assert c["vmin"] - 1 <= float(d.min()) and float(d.max()) <= c["vmax"] + 1


@pytest.mark.realdata
def test_middlebury_input_scale_keeps_full_res_gt(realdata):
    full = Middlebury(realdata / MB, "trainingQ", scenes=["Adirondack"])[0]
    half = Middlebury(realdata / MB, "trainingQ", scenes=["Adirondack"], input_scale=0.5)[0]
    assert half.left.shape == (3, 248, 359) and half.disp.shape == full.disp.shape
    assert half.scale == pytest.approx(718 / 359)
    torch.testing.assert_close(half.disp * half.scale, full.disp)


# ------------------------------------------------------------------------------------- KITTI
@pytest.mark.realdata
def test_kitti2015_values(realdata):
    ds = create_dataset("kitti2015", realdata / "kitti2015", "train")
    assert ds.frames == ["000000", "000046"]  # both in the shipped train list
    for s, invalid_pct, dmax in zip(ds, (80.9, 88.2), (64.09, 65.74)):
        assert 100 * (1 - s.valid.float().mean().item()) == pytest.approx(invalid_pct, abs=0.06)
        assert float(s.disp.max()) == pytest.approx(dmax, abs=0.01)
        assert s.edges is None and s.nocc is None  # no instance maps / disp_noc in realdata
        assert_photometric(s)
    batch = next(iter(DataLoader(ds, batch_size=2, collate_fn=collate)))
    assert batch["left"].shape == (2, 3, 375, 1242) and batch["name"] == ["000000", "000046"]
    with pytest.raises(FileNotFoundError, match="none of the 40 frames"):
        create_dataset("kitti2015", realdata / "kitti2015", "val")


@pytest.mark.realdata
def test_kitti2012_values(realdata):
    ds = create_dataset("kitti2012", realdata / "kitti2012", "all")
    (s,) = list(ds)
    assert 100 * (1 - s.valid.float().mean().item()) == pytest.approx(64.2, abs=0.06)
    assert float(s.disp.max()) == pytest.approx(69.82, abs=0.01)
    assert_photometric(s)
    with pytest.raises(ValueError, match="2012 ships no train/val"):
        KITTI(realdata / "kitti2012", "train", year=2012)


def test_instance_edges_hand_case():
    ids = np.array([[1, 1, 2], [1, 1, 2], [3, 3, 3]], dtype=np.uint16)
    expected = np.array([[0, 1, 1], [1, 1, 1], [1, 1, 1]], dtype=bool)
    np.testing.assert_array_equal(instance_edges(ids), expected)
    valid = np.ones((3, 3), bool)
    valid[2] = False
    np.testing.assert_array_equal(instance_edges(ids, valid), expected & valid)


def test_kitti_instance_maps_give_edges(tmp_path):
    h, w = 6, 8
    t = tmp_path / "training"
    for sub in ("image_2", "image_3", "disp_occ_0", "disp_noc_0", "instance"):
        (t / sub).mkdir(parents=True)
    img = np.full((h, w, 3), 100, np.uint8)
    cv2.imwrite(str(t / "image_2" / "000003_10.png"), img)
    cv2.imwrite(str(t / "image_3" / "000003_10.png"), img)
    disp = np.full((h, w), 10.0)
    valid = np.ones((h, w), bool)
    valid[0, :] = False
    write_kitti_png(t / "disp_occ_0" / "000003_10.png", disp, valid)
    noc = valid.copy()
    noc[:, 0] = False
    write_kitti_png(t / "disp_noc_0" / "000003_10.png", disp, noc)
    ids = np.zeros((h, w), np.uint16)
    ids[:, 4:] = 26 * 256 + 1  # a car (class 26, instance 1) on the right half
    cv2.imwrite(str(t / "instance" / "000003_10.png"), ids)
    s = KITTI(tmp_path, "all")[0]
    expected = np.zeros((h, w), bool)
    expected[1:, 3:5] = True  # columns 3 and 4 touch the id change; row 0 has no GT
    np.testing.assert_array_equal(s.edges.numpy(), expected)
    np.testing.assert_array_equal(s.nocc.numpy(), noc)
    assert KITTI(tmp_path, frames=["000003", "000009"]).frames == ["000003"]
    cv2.imwrite(str(t / "instance" / "000003_10.png"), ids.astype(np.uint8))
    with pytest.raises(ValueError, match="uint16"):
        KITTI(tmp_path, "all")[0]


# ------------------------------------------------------------------------------------- ETH3D
@pytest.mark.realdata
def test_eth3d_values(realdata):
    ds = create_dataset("eth3d", realdata / "eth3d", "training")
    assert ds.scenes == ["terrace"]
    s = ds[0]
    assert 100 * (1 - s.valid.float().mean().item()) == pytest.approx(46.8, abs=0.06)
    d = s.disp[s.valid]
    assert float(d.min()) == pytest.approx(8.12, abs=0.006)
    assert float(d.max()) == pytest.approx(17.42, abs=0.006)
    assert s.calib["baseline"] == pytest.approx(59.9432) and s.calib["doffs"] == 0
    assert_photometric(s)


def test_eth3d_official_layout(tmp_path):
    scene = tmp_path / "two_view_training" / "delivery_area_1l"
    gt = tmp_path / "two_view_training_gt" / "delivery_area_1l"
    scene.mkdir(parents=True)
    gt.mkdir(parents=True)
    for n in ("im0.png", "im1.png"):
        cv2.imwrite(str(scene / n), np.full((4, 6), 90, np.uint8))  # grey PNG
    d = np.full((4, 6), 3.0, np.float32)
    write_pfm(gt / "disp0GT.pfm", d, d > 0)
    mask = np.full((4, 6), 255, np.uint8)
    mask[:, 0] = 128
    cv2.imwrite(str(gt / "mask0nocc.png"), mask)
    for root in (tmp_path, tmp_path / "two_view_training"):
        s = ETH3D(root)[0]
        assert s.name == "delivery_area_1l" and s.left.shape == (3, 4, 6)
        assert s.nocc[:, 1:].all() and not s.nocc[:, 0].any()


# ----------------------------------------------------------------------------- older Middlebury
@pytest.mark.realdata
@pytest.mark.parametrize(
    "folder, left, right, gt, scale",
    [
        ("middlebury2001/tsukuba", "im3.png", "im4.png", "disp3.pgm", 16),
        ("middlebury2001/venus", "im2.png", "im6.png", "disp2.pgm", 8),
        ("middlebury2003/cones", "im2.png", "im6.png", "disp2.png", 4),
        ("middlebury2006/Aloe", "aloeL.jpg", "aloeR.jpg", "aloeGT.png", 1),
    ],
)
def test_8bit_middlebury_scale_is_photometrically_right(realdata, folder, left, right, gt, scale):
    l_img, r_img = read_image(realdata / folder / left), read_image(realdata / folder / right)
    disp, valid = read_disparity(realdata / folder / gt, scale=scale)
    best = warp_error(l_img, r_img, disp, valid)
    for wrong in (scale / 2, scale * 2):  # half / double the scale is clearly worse
        assert best < 0.7 * warp_error(l_img, r_img, disp * scale / wrong, valid)
    assert best < 0.9 * min(warp_error(l_img, r_img, disp, valid, o) for o in (-2, 2))


# ----------------------------------------------------------------------- missing roots
@pytest.mark.parametrize(
    "name, split, expected",
    [
        ("middlebury", "trainingQ", "MiddEval3/trainingQ"),
        ("kitti2015", "train", "training/image_2"),
        ("kitti2012", "all", "training/colored_0"),
        ("unrealstereo4k", "train", "root folder"),
        ("eth3d", "training", "root folder"),
    ],
)
def test_missing_root_lists_expected_paths(tmp_path, name, split, expected):
    with pytest.raises(FileNotFoundError, match=expected) as info:
        create_dataset(name, tmp_path / "nowhere", split)
    assert str(tmp_path / "nowhere") in str(info.value)


def test_middlebury_missing_gt_is_listed(tmp_path):
    scene = tmp_path / "MiddEval3" / "trainingH" / "Foo"
    scene.mkdir(parents=True)
    cv2.imwrite(str(scene / "im0.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(FileNotFoundError, match=r"Foo/im1\.png[\s\S]*Foo/disp0GT\.pfm"):
        Middlebury(tmp_path, "H")
    with pytest.raises(ValueError, match="unknown Middlebury split"):
        Middlebury(tmp_path, "trainingX")


# --------------------------------------------------------------- UnrealStereo4K layout (tmp)
def _unreal_tree(root, f=4, h=3, w=5, fmt="png"):
    """Two frames of scene 00000: images (h, w) and GT (f h, f w) in GT px; split files."""
    rng = np.random.default_rng(0)
    for frame in ("00000", "00001"):
        for v in ("Image0", "Image1", "Disp0", "Disp1"):
            (root / "00000" / v).mkdir(parents=True, exist_ok=True)
        for v in ("Image0", "Image1"):
            rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            if fmt == "png":
                bgra = np.concatenate([rgb[..., ::-1], np.full((h, w, 1), 255, np.uint8)], -1)
                cv2.imwrite(str(root / "00000" / v / f"{frame}.png"), bgra)
            else:
                np.save(root / "00000" / v / f"{frame}.npy", rgb)
        d = np.full((f * h, f * w), 20.0, np.float32)
        d[0, 0] = np.inf
        np.save(root / "00000" / "Disp0" / f"{frame}.npy", d)
        np.save(root / "00000" / "Disp1" / f"{frame}.npy", d * 0.5)
    (root / "splits").mkdir(exist_ok=True)
    (root / "splits" / "train.txt").write_text("# comment\n00000/00000\n\n00000/00001\n")
    (root / "splits" / "official.txt").write_text(
        "00000/Image0/00001.png 00000/Image1/00001.png "
        "00000/Disp0/00001.npy 00000/Disp1/00001.npy\n"
    )


def test_unrealstereo4k_layout_and_units(tmp_path):
    _unreal_tree(tmp_path)
    ds = create_dataset("unrealstereo4k", tmp_path, "train")
    assert len(ds) == 2 and ds.frames[1] == ("00000", "00001")
    s = ds[0]
    assert s.name == "00000/00000" and s.scale == 4.0
    assert s.left.shape == (3, 3, 5) and s.disp.shape == (12, 20)
    assert not s.valid[0, 0] and float(s.disp[1, 1]) == 5.0  # 20 GT px / 4 = 5 input px
    assert float(s.disp_right[1, 1]) == 2.5
    raw = cv2.imread(str(tmp_path / "00000/Image0/00000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(s.left.permute(1, 2, 0).numpy(), raw[..., 2::-1] / 255.0, atol=1e-6)
    off = UnrealStereo4K(tmp_path, "official")
    assert off.frames == [("00000", "00001")]
    assert UnrealStereo4K(tmp_path, str(tmp_path / "splits" / "official.txt")).frames == off.frames


def test_unrealstereo4k_fast_format_image_dir_and_errors(tmp_path):
    _unreal_tree(tmp_path / "png")
    _unreal_tree(tmp_path / "npy", fmt="npy")
    a = UnrealStereo4K(tmp_path / "png", "train")[1]
    b = UnrealStereo4K(tmp_path / "png", "train", image_dir=tmp_path / "npy")[1]
    assert b.left.shape == a.left.shape and b.scale == a.scale
    # 4K-style: images at GT size, downscaled on the fly by input_scale
    _unreal_tree(tmp_path / "full", f=1, h=12, w=20)
    c = UnrealStereo4K(tmp_path / "full", "train", input_scale=0.25)[0]
    assert c.left.shape == (3, 3, 5) and c.scale == 4.0 and float(c.disp[1, 1]) == 5.0
    (tmp_path / "png" / "00000" / "Image1" / "00001.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"1 files .*\n.*Image1/00001"):
        UnrealStereo4K(tmp_path / "png", "train")
    mono = UnrealStereo4K(tmp_path / "png", "train", require_right=False)[1]
    assert mono.right is None
    with pytest.raises(FileNotFoundError, match=r"split file not found.*available splits"):
        UnrealStereo4K(tmp_path / "png", "nosuch")
    (tmp_path / "png" / "splits" / "bad.txt").write_text("a/b/c/d\n")
    with pytest.raises(ValueError, match=r"bad\.txt:1"):
        UnrealStereo4K(tmp_path / "png", "bad")
