"""The synthetic benchmark: exact two-view geometry, alignment, layout, determinism."""

import json

import cv2
import numpy as np
import pytest
import torch

from smdnets.boundaries import boundary_mask
from smdnets.data import create_dataset
from smdnets.data.rendering import box_downsample, composite
from smdnets.data.synthetic import generate_benchmark, make_frame, resolve_config

FRAMES = [("train", 0), ("train", 1), ("test", 0), ("ood", 0), ("ood", 1)]
SMALL = {"counts": {"train": 2, "val": 0, "test": 1, "ood": 1}}


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "tiny"
    return generate_benchmark(root, "tiny", "binocular", seed=0, workers=2, progress=False)


@pytest.fixture(scope="module")
def frames():
    cfg = resolve_config("tiny", "binocular", 0)
    return cfg, {key: make_frame(cfg, *key) for key in FRAMES}


def sample_rows(img, xpos):
    """Linear interpolation of img (H, W[, C]) along rows at x (GT px, centres at j + 0.5)."""
    H, W = img.shape[:2]
    t = xpos - 0.5
    j0 = np.floor(t).astype(int)
    w = t - j0
    inside = (j0 >= 0) & (j0 <= W - 2)
    j0 = np.clip(j0, 0, W - 2)
    rows = np.arange(H)[:, None]
    a, b = img[rows, j0], img[rows, j0 + 1]
    w = w[..., None] if img.ndim == 3 else w
    return a + w * (b - a), inside


def layer_edges(layer, radius=2):
    """Pixels within ``radius`` of a change of visible surface (4-neighbour), as float."""
    e = np.zeros(layer.shape, bool)
    e[:, 1:] |= layer[:, 1:] != layer[:, :-1]
    e[:, :-1] |= layer[:, 1:] != layer[:, :-1]
    e[1:] |= layer[1:] != layer[:-1]
    e[:-1] |= layer[1:] != layer[:-1]
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(e.astype(np.uint8), k).astype(float)


def matched_interior(out):
    """Left pixels whose surface is visible in the right view, away from surface edges."""
    H, W = out["disp0"].shape
    x = np.arange(W)[None] + 0.5
    d0 = out["disp0"].astype(np.float64)
    xr = np.floor(x - d0).astype(int)
    seen = out["layer1"][np.arange(H)[:, None], np.clip(xr, 0, W - 1)] == out["layer0"]
    near_edge_r, inside = sample_rows(layer_edges(out["layer1"]), x - d0)
    return seen & inside & (xr >= 0) & (layer_edges(out["layer0"]) == 0) & (near_edge_r == 0)


def test_right_view_warps_to_left_at_gt_resolution(frames):
    cfg, outs = frames
    for key, out in outs.items():
        mask = matched_interior(out)
        assert mask.mean() > 0.4, key
        x = np.arange(out["disp0"].shape[1])[None] + 0.5
        d0 = out["disp0"].astype(np.float64)

        def err(shift, out=out, x=x, d0=d0, mask=mask):
            warped, _ = sample_rows(out["image1"], x - d0 - shift)
            return np.abs(warped - out["image0"])[mask].mean()

        e0, e1, e_in = err(0.0), err(1.0), err(cfg["gt_scale"])
        # exact correspondence: residual = interpolation of supersampled texture only
        assert e0 < 0.2 * e1 and e0 < 0.05 * e_in and e0 < 3e-3, (key, e0, e1, e_in)


def test_left_right_gt_consistency(frames):
    _, outs = frames
    for key, out in outs.items():
        x = np.arange(out["disp0"].shape[1])[None] + 0.5
        d0 = out["disp0"].astype(np.float64)
        d1, inside = sample_rows(out["disp1"].astype(np.float64), x - d0)
        mask = matched_interior(out)
        # planes stay planes in the right view, so linear interpolation is exact (float32 GT)
        assert np.abs(d1 - d0)[mask].max() < 1e-3, key
        assert (out["disp1"] > 0).all() and (out["disp0"] > 0).all()
        # pixels failing a left-right check are (mostly) truly occluded
        fail = inside & (np.abs(d1 - d0) > 0.5)
        assert fail.sum() > 0 and (~mask[fail]).mean() > 0.99, key


def test_input_is_box_downsampled_gt_rendering(tiny_root, frames):
    cfg, outs = frames
    f = cfg["gt_scale"]
    for split, index in (("train", 0), ("ood", 0)):
        out = outs[(split, index)]
        png = cv2.imread(str(tiny_root / split / "Image0" / f"{index:05d}.png"))[..., ::-1]
        expect = np.round(255 * box_downsample(out["image0"], f)).astype(np.uint8)
        np.testing.assert_array_equal(png, expect)
        disp = np.load(tiny_root / split / "Disp0" / f"{index:05d}.npy")
        np.testing.assert_array_equal(disp, out["disp0"])


def test_gt_grid_alignment_half_pixel_convention(frames):
    """Box-downsampled GT / f = the scene disparity at input-pixel centres x_gt = f (j + 0.5)."""
    cfg, outs = frames
    f = cfg["gt_scale"]
    err_centre, err_corner = [], []
    for key in FRAMES:
        out = outs[key]
        scene = out["scene"]
        gt_small = box_downsample(out["disp0"].astype(np.float64), f) / f
        one_surface = box_downsample(layer_edges(out["layer0"], radius=0), f) == 0
        h, w = gt_small.shape
        for offset, errs in ((0.5, err_centre), (0.0, err_corner)):
            xs, ys = np.meshgrid((np.arange(w) + offset) * f, (np.arange(h) + offset) * f)
            d, _, _ = composite(scene, xs, ys, "left")
            errs.append(np.abs(d / f - gt_small)[one_surface].max())
    assert max(err_centre) < 1e-4
    assert max(err_corner) > 100 * max(err_centre)


def test_boundary_fraction_in_stated_range(frames):
    """In-domain GT: 0.5-6 % boundary pixels (threshold 1 input px); ood: denser, 1-15 %."""
    cfg, outs = frames
    for (split, _), out in outs.items():
        frac = boundary_mask(torch.from_numpy(out["disp0"] / cfg["gt_scale"]), 1.0).float().mean()
        lo, hi = (0.005, 0.06) if split != "ood" else (0.01, 0.15)
        assert lo < frac < hi, (split, float(frac))


def test_disparity_ranges_and_ood(tiny_root):
    cfg = json.loads((tiny_root / "meta.json").read_text())
    f = cfg["gt_scale"]
    for split, rng in (("train", "disp_range"), ("test", "disp_range"), ("ood", "ood_disp_range")):
        lo, hi = np.asarray(cfg[rng]) * f
        for i in range(cfg["counts"][split]):
            d = np.load(tiny_root / split / "Disp0" / f"{i:05d}.npy")
            assert lo - 1e-3 <= d.min() and d.max() <= hi + 1e-3, (split, i)
    ood_max = max(np.load(p).max() for p in (tiny_root / "ood" / "Disp0").glob("*.npy"))
    assert ood_max > cfg["disp_range"][1] * f


def test_layout_and_loaders(tiny_root):
    meta = json.loads((tiny_root / "meta.json").read_text())
    assert meta["gt_scale"] == 4 and meta["gt_size"] == [128, 256]
    for split, n in meta["counts"].items():
        assert len((tiny_root / "splits" / f"{split}.txt").read_text().split()) == n
    ds = create_dataset("unrealstereo4k", tiny_root, "train")
    assert len(ds) == 8
    s = ds[0]
    assert s.left.shape == (3, 32, 64) and s.disp.shape == (128, 256) and s.scale == 4.0
    raw = np.load(tiny_root / "train" / "Disp0" / "00000.npy")
    np.testing.assert_allclose(s.disp.numpy(), raw / 4, rtol=1e-6)
    assert s.disp_right is not None and s.valid.all()
    syn = create_dataset("synthetic", tiny_root, "ood")  # config read from meta.json
    assert len(syn) == 4 and syn[0].right.shape == (3, 32, 64)
    nocc = syn[0].nocc  # left-right check on the exact GT: occlusions only
    assert (
        nocc is not None and 0.6 < nocc.float().mean() < 0.99 and not (nocc & ~syn[0].valid).any()
    )


def test_determinism_resume_and_config_guard(tmp_path):
    a = generate_benchmark(tmp_path / "a", "tiny", seed=3, workers=1, progress=False, **SMALL)
    b = generate_benchmark(tmp_path / "b", "tiny", seed=3, workers=2, progress=False, **SMALL)
    c = generate_benchmark(tmp_path / "c", "tiny", seed=4, workers=1, progress=False, **SMALL)
    ma, mb, mc = (json.loads((r / "manifest.json").read_text())["files"] for r in (a, b, c))
    assert ma == mb  # byte-identical (sha256), serial vs parallel
    for p in ma:
        assert (a / p).read_bytes() == (b / p).read_bytes()
    differ = [p for p in ma if p.endswith((".png", ".npy")) and ma[p][1] != mc[p][1]]
    assert len(differ) == len([p for p in ma if p.endswith((".png", ".npy"))])
    # resume: a deleted file is regenerated identically; a complete root is left untouched
    victim = a / "train" / "Disp1" / "00001.npy"
    victim.unlink()
    stamp = (a / "train" / "Image0" / "00000.png").stat().st_mtime_ns
    generate_benchmark(a, "tiny", seed=3, workers=1, progress=False, **SMALL)
    assert victim.read_bytes() == (b / "train" / "Disp1" / "00001.npy").read_bytes()
    assert (a / "train" / "Image0" / "00000.png").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="another config"):
        generate_benchmark(a, "tiny", seed=5, workers=1, progress=False, **SMALL)
    with pytest.raises(ValueError, match="unknown synthetic config keys"):
        resolve_config("tiny", bogus=1)


def test_variants_monocular_and_active(tmp_path):
    binoc = generate_benchmark(
        tmp_path / "b", "tiny", "binocular", workers=1, progress=False, **SMALL
    )
    mono = generate_benchmark(
        tmp_path / "m", "tiny", "monocular", workers=1, progress=False, **SMALL
    )
    act = generate_benchmark(tmp_path / "a", "tiny", "active", workers=1, progress=False, **SMALL)
    frame = "train/Image0/00000.png"
    assert (binoc / frame).read_bytes() == (mono / frame).read_bytes()
    m = create_dataset("synthetic", mono, "train", ensure=False)
    fresh = create_dataset("synthetic", tmp_path / "new", "test", profile="tiny", overrides=SMALL)
    assert len(fresh) == 1 and (tmp_path / "new" / "manifest.json").is_file()
    with pytest.raises(FileNotFoundError, match="make_synthetic.py"):
        create_dataset("synthetic", tmp_path / "missing", "train", ensure=False)
    assert m[0].right is None and m[0].left.shape == (3, 32, 64)
    s = create_dataset("synthetic", act, "train", ensure=False)[0]
    assert s.left.shape == (1, 32, 64) and s.right.shape == (1, 32, 64)
    assert (act / "pattern.png").read_bytes() == (act / "train/Image1/00000.png").read_bytes()
    # the camera image is the pattern warped by the left GT: it correlates with the warped
    # pattern far better than with the unwarped one
    cfg = resolve_config("tiny", "active", 0, **SMALL)
    out = make_frame(cfg, "train", 0)
    x = np.arange(out["disp0"].shape[1])[None] + 0.5
    warped, inside = sample_rows(out["image1"][..., 0], x - out["disp0"])
    left = out["image0"][..., 0]
    corr = [np.corrcoef(left[inside], p[inside])[0, 1] for p in (warped, out["image1"][..., 0])]
    assert corr[0] > 0.6 and corr[0] > 3 * abs(corr[1]), corr
