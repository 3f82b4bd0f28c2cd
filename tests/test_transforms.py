"""Transforms on StereoSample: crop alignment, flips, chromatic augmentation, point sampling."""

import numpy as np
import pytest
import torch

from smdnets.data import StereoSample
from smdnets.data.rendering import box_downsample
from smdnets.data.synthetic import make_frame, resolve_config
from smdnets.data.transforms import (
    ChromaticAugment,
    Compose,
    HorizontalFlipSwap,
    RandomCrop,
    Resize,
    SamplePoints,
    VerticalFlip,
)


@pytest.fixture(scope="module")
def frame():
    cfg = resolve_config("tiny", "binocular", 0)
    return cfg["gt_scale"], make_frame(cfg, "train", 0)


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def t(a):
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def chw(img):
    return t(img.transpose(2, 0, 1))


def input_sample(frame):
    """Input-res images (box-downsampled renderings), GT at 4x in input px, both views."""
    f, out = frame
    return StereoSample(
        left=chw(box_downsample(out["image0"], f)),
        right=chw(box_downsample(out["image1"], f)),
        disp=t(out["disp0"] / f),
        valid=torch.ones(out["disp0"].shape, dtype=torch.bool),
        disp_right=t(out["disp1"] / f),
        valid_right=torch.ones(out["disp1"].shape, dtype=torch.bool),
        name="train/00000",
        scale=float(f),
    ).validate()


def gt_res_sample(frame):
    """The same pair at GT resolution (scale 1): images and GT on one grid."""
    _, out = frame
    return StereoSample(
        left=chw(out["image0"]),
        right=chw(out["image1"]),
        disp=t(out["disp0"]),
        valid=torch.ones(out["disp0"].shape, dtype=torch.bool),
        disp_right=t(out["disp1"]),
        valid_right=torch.ones(out["disp1"].shape, dtype=torch.bool),
        name="gt",
        scale=1.0,
    ).validate()


def warp_error(sample, layer_left, layer_right, shift=0.0):
    """Mean |left - right(x - disp - shift)| over pixels matched away from surface edges."""
    left, right = sample.left.numpy(), sample.right.numpy()
    d = sample.disp.numpy().astype(np.float64)
    H, W = d.shape
    pos = np.arange(W)[None] + 0.5 - d - shift - 0.5  # continuous column index in the right
    j0 = np.floor(pos).astype(int)
    inside = (j0 >= 0) & (j0 <= W - 2)
    j0 = np.clip(j0, 0, W - 2)
    rows = np.arange(H)[:, None]
    w = pos - j0
    warped = right[:, rows, j0] * (1 - w) + right[:, rows, j0 + 1] * w
    same = (layer_right[rows, j0] == layer_left) & (layer_right[rows, j0 + 1] == layer_left)
    edge = np.zeros_like(same)
    edge[:, 1:-1] = (layer_left[:, 2:] != layer_left[:, :-2]) | (layer_left[:, 1:-1] == -1)
    mask = inside & same & ~edge
    return np.abs(warped - left).mean(0)[mask].mean()


def test_random_crop_matches_gt_region(frame):
    f, out = frame
    s = input_sample(frame)
    # disp := the GT-resolution red channel; then box(GT crop) must equal the input crop
    s.disp = t(out["image0"][..., 0])
    offsets = set()
    for seed in range(6):
        c = RandomCrop(size_input=(16, 24))(s, gen(seed))
        assert c.left.shape == (3, 16, 24) and c.disp.shape == (64, 96)
        assert c.disp_right.shape == c.valid.shape == (64, 96) and c.scale == 4.0
        down = box_downsample(c.disp.numpy().astype(np.float64), f)
        np.testing.assert_allclose(down, c.left[0].numpy(), atol=1e-6)
        hits = [
            (oy, ox)
            for oy in range(32 - 16 + 1)
            for ox in range(64 - 24 + 1)
            if torch.equal(s.left[:, oy : oy + 16, ox : ox + 24], c.left)
        ]
        oy, ox = hits[0]
        assert torch.equal(c.disp, s.disp[4 * oy : 4 * oy + 64, 4 * ox : 4 * ox + 96])
        offsets.add((oy, ox))
    assert len(offsets) > 1  # the offset is random
    same = RandomCrop(size_gt=(64, 96))
    a, b = same(s, gen(1)), same(s, gen(1))
    assert torch.equal(a.left, b.left) and torch.equal(a.disp, b.disp)
    with pytest.raises(ValueError, match="larger than the input"):
        RandomCrop(size_input=(64, 24))(s)
    with pytest.raises(ValueError, match="multiple of the scale"):
        RandomCrop(size_gt=(62, 96))(s)
    s.scale = 3.5
    with pytest.raises(ValueError, match="integer scale"):
        RandomCrop(size_input=(16, 24))(s)


def test_random_crop_redraws_a_crop_without_gt_and_only_then(frame):
    s = input_sample(frame)
    dense = RandomCrop(size_input=(16, 24))
    g1, g2 = gen(3), gen(3)
    dense(s, g1)
    torch.randint(32 - 16 + 1, (), generator=g2), torch.randint(64 - 24 + 1, (), generator=g2)
    # dense GT: one draw, the generator advanced exactly as by the two randint calls
    assert torch.equal(torch.rand(4, generator=g1), torch.rand(4, generator=g2))
    # sparse GT (LiDAR-like): valid only in the bottom 40 of 128 GT rows; a 64-row GT crop
    # starting above GT row 88 (input row 7) holds none
    s.valid = torch.zeros_like(s.valid)
    s.valid[-40:, :] = True
    first_rows = [int(torch.randint(32 - 16 + 1, (), generator=gen(seed))) for seed in range(8)]
    assert min(first_rows) < 7  # some first draws miss the GT: those seeds redraw
    for seed in range(8):
        c = dense(s, gen(seed))
        assert bool(c.valid.any())
    s.valid[:] = False
    with pytest.raises(ValueError, match=r"'.*': none of 7 random 16x24 crops.*data\.crop"):
        RandomCrop(size_input=(16, 24), attempts=7)(s, gen(0))
    with pytest.raises(ValueError, match="attempts >= 1"):
        RandomCrop(size_input=(16, 24), attempts=0)


def test_flip_swap_involution_and_geometry(frame):
    _, out = frame
    s = gt_res_sample(frame)
    flip = HorizontalFlipSwap(p=1.0)
    once = flip(s)
    twice = flip(once)
    for key in ("left", "right", "disp", "valid", "disp_right", "valid_right"):
        assert torch.equal(getattr(twice, key), getattr(s, key)), key
    assert torch.equal(once.left, torch.flip(s.right, (-1,)))
    assert torch.equal(once.disp, torch.flip(s.disp_right, (-1,)))
    l0, l1 = out["layer0"], out["layer1"]
    e_orig = warp_error(s, l0, l1)
    e_flip = warp_error(once, l1[:, ::-1], l0[:, ::-1])
    e_shift = warp_error(once, l1[:, ::-1], l0[:, ::-1], shift=1.0)
    # the flipped, swapped pair is still an exact stereo pair with positive disparity
    assert e_flip < 3e-3 and e_flip < 0.2 * e_shift and e_flip < 3 * e_orig + 1e-4
    # flipping without swapping is not a stereo pair: the warp fails
    wrong = StereoSample(
        left=torch.flip(s.left, (-1,)),
        right=torch.flip(s.right, (-1,)),
        disp=torch.flip(s.disp, (-1,)),
        valid=s.valid,
    )
    assert warp_error(wrong, l0[:, ::-1], l1[:, ::-1]) > 5 * e_flip


def test_flip_swap_refuses_without_right_gt(frame):
    s = input_sample(frame)
    s.disp_right = s.valid_right = None
    with pytest.raises(ValueError, match="right-view GT"):
        HorizontalFlipSwap(p=1.0)(s)
    s = input_sample(frame)
    s.right = None
    with pytest.raises(ValueError, match="no right image"):
        HorizontalFlipSwap(p=1.0)(s)
    assert HorizontalFlipSwap(p=0.0)(s) is s  # not applied: no error


def test_vertical_flip(frame):
    s = input_sample(frame)
    v = VerticalFlip(p=1.0)(s)
    assert torch.equal(v.left, torch.flip(s.left, (-2,)))
    assert torch.equal(v.disp_right, torch.flip(s.disp_right, (-2,)))
    back = VerticalFlip(p=1.0)(v)
    assert torch.equal(back.disp, s.disp) and torch.equal(back.right, s.right)


def test_chromatic_same_for_both_views_and_in_range(frame):
    s = input_sample(frame)
    s.right = s.left.clone()
    for seed in range(5):
        a = ChromaticAugment(brightness=(0.5, 2.0))(s, gen(seed))
        assert torch.equal(a.left, a.right)
        assert a.left.min() >= 0 and a.left.max() <= 1
    a, b = ChromaticAugment()(s, gen(7)), ChromaticAugment()(s, gen(7))
    assert torch.equal(a.left, b.left)
    assert not torch.equal(a.left, ChromaticAugment()(s, gen(8)).left)
    half = ChromaticAugment(brightness=(0.5, 0.5), gamma=(1, 1), color=(1, 1))(s)
    torch.testing.assert_close(half.left, 0.5 * s.left)
    sq = ChromaticAugment(brightness=(1, 1), gamma=(2, 2), color=(1, 1), right=False)(s)
    torch.testing.assert_close(sq.left, s.left**2)
    assert torch.equal(sq.right, s.right)


@pytest.mark.parametrize("method", ["random", "dda"])
def test_sample_points_count_and_units(frame, method):
    s = input_sample(frame)
    s.valid[:, :40] = False  # invalid GT is never sampled
    p = SamplePoints(500, method=method, rho=10)(s, gen(0))
    assert p.coords.shape == (500, 2) and p.values.shape == (500,)
    assert p.coords.dtype == p.values.dtype == torch.float32
    h, w = s.input_size
    assert (p.coords[:, 0] >= 40 / 4).all() and (p.coords[:, 0] < w).all()
    assert (p.coords[:, 1] >= 0).all() and (p.coords[:, 1] < h).all()
    # values are the input-px GT at the GT pixel each point falls in (coords * scale)
    ij = (p.coords * s.scale).floor().long()
    torch.testing.assert_close(p.values, s.disp[ij[:, 1], ij[:, 0]])
    again = SamplePoints(500, method=method)(s, gen(0))
    assert torch.equal(again.coords, p.coords)
    with pytest.raises(ValueError, match="SamplePoints last"):
        RandomCrop(size_input=(8, 8))(p)


def test_resize_and_compose(frame):
    s = input_sample(frame)
    r = Resize(width=32)(s)
    assert r.left.shape == (3, 16, 32) and r.scale == 8.0 and r.disp.shape == s.disp.shape
    torch.testing.assert_close(r.disp, s.disp / 2)
    assert r.left.min() >= 0 and r.left.max() <= 1
    with pytest.raises(ValueError, match="aspect ratio"):
        Resize(size=(16, 64))(s)
    chain = Compose(
        [
            RandomCrop(size_input=(16, 32)),
            HorizontalFlipSwap(),
            VerticalFlip(),
            ChromaticAugment(),
            SamplePoints(64, method="dda"),
        ]
    )
    a, b = chain(s, gen(3)), chain(s, gen(3))
    assert torch.equal(a.left, b.left) and torch.equal(a.coords, b.coords)
    assert a.coords.shape == (64, 2) and a.validate() is a
