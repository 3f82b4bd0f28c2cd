"""Tests for smdnets.sampling: boundary mask, dilation, random and DDA sampling, lookup."""

import cv2
import numpy as np
import pytest
import torch

from smdnets.boundaries import boundary_mask, dilate
from smdnets.sampling import dda_points, lookup_nearest, random_points


def step_map(h=6, w=8, col=4, low=1.0, high=5.0):
    d = torch.full((h, w), low)
    d[:, col:] = high
    return d


def test_boundary_mask_step_marks_both_sides():
    d = step_map()
    m = boundary_mask(d)
    expected = torch.zeros(6, 8, dtype=torch.bool)
    expected[:, 3] = True
    expected[:, 4] = True
    assert torch.equal(m, expected)


def test_boundary_mask_threshold_is_strict():
    d = step_map(low=1.0, high=2.0)  # jump exactly 1: not a boundary (> threshold)
    assert not boundary_mask(d, threshold=1.0).any()
    assert boundary_mask(d, threshold=0.5).sum() == 12


def test_boundary_mask_invalid_pairs_ignored():
    d = step_map()
    valid = torch.ones(6, 8, dtype=torch.bool)
    valid[2, 4] = False  # pair (2,3)-(2,4) involves an invalid pixel
    d[4, 3] = float("nan")  # NaN is invalid too
    m = boundary_mask(d, valid=valid)
    expected = torch.zeros(6, 8, dtype=torch.bool)
    expected[:, 3] = True
    expected[:, 4] = True
    expected[2, 3] = expected[2, 4] = False
    expected[4, 3] = expected[4, 4] = False
    assert torch.equal(m, expected)


def test_boundary_mask_vertical_and_numpy_and_batch():
    d = np.zeros((5, 3), np.float32)
    d[3:] = 10.0
    m = boundary_mask(d)
    assert m[2].all() and m[3].all() and m.sum() == 6
    mb = boundary_mask(torch.stack([torch.from_numpy(d), torch.zeros(5, 3)]))
    assert torch.equal(mb[0], m) and not mb[1].any()


@pytest.mark.parametrize("rho", [0, 1, 2, 3, 4, 5, 10, 11, 20])
def test_dilate_matches_opencv(rho):
    rng = np.random.default_rng(rho)
    m = rng.random((37, 53)) < 0.02
    k = np.ones((max(rho, 1), max(rho, 1)), np.uint8)
    ref = cv2.dilate(m.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    assert np.array_equal(dilate(torch.from_numpy(m), rho).numpy(), ref.astype(bool))


def test_dilate_even_kernel_anchor():
    m = torch.zeros(1, 12, dtype=torch.bool)
    m[0, 6] = True
    # rho = 4: output i = any(input[i-2 .. i+1]) -> pixels 5..8 set
    assert dilate(m, 4)[0].nonzero().squeeze(1).tolist() == [5, 6, 7, 8]


def test_dilate_rejects_negative():
    with pytest.raises(ValueError, match="rho"):
        dilate(torch.zeros(3, 3, dtype=torch.bool), -1)


def test_random_points_shapes_offsets_and_lookup():
    d = torch.arange(12.0).reshape(3, 4)
    g = torch.Generator().manual_seed(0)
    coords, values = random_points(d, 1000, generator=g)
    assert coords.shape == (1000, 2) and coords.dtype == torch.float32
    assert values.shape == (1000,)
    x, y = coords[:, 0], coords[:, 1]
    assert (x >= 0).all() and (x < 4).all() and (y >= 0).all() and (y < 3).all()
    # value is the pixel the point falls in: d[floor(y), floor(x)] = 4 floor(y) + floor(x)
    assert torch.equal(values, 4 * y.floor() + x.floor())
    assert torch.equal(lookup_nearest(d, coords), values)
    frac = coords - coords.floor()
    assert frac.min() >= 0 and frac.max() < 1 and frac.max() > 0.99


def test_random_points_uniform_coverage_and_valid_only():
    d = torch.zeros(20, 30)
    valid = torch.ones(20, 30, dtype=torch.bool)
    valid[:, :10] = False  # left third invalid
    d[0, 15] = float("inf")
    g = torch.Generator().manual_seed(1)
    coords, _ = random_points(d, 60000, valid=valid, generator=g)
    col, row = coords[:, 0].long(), coords[:, 1].long()
    assert valid[row, col].all() and not ((row == 0) & (col == 15)).any()
    counts = torch.bincount(row * 30 + col, minlength=600).reshape(20, 30)[:, 10:].float()
    counts = counts.flatten()[1:]  # drop the inf pixel (flattened index 5 of row 0 is col 15)
    assert abs(counts.mean().item() - 60000 / 399) < 1.0
    assert counts.std().item() / counts.mean().item() < 0.15  # Poisson: ~ 1/sqrt(150) = 0.08
    # sub-pixel offsets are uniform: mean 0.5, variance 1/12
    frac = coords - coords.floor()
    assert torch.allclose(frac.mean(0), torch.tensor([0.5, 0.5]), atol=0.01)
    assert torch.allclose(frac.var(0), torch.tensor([1 / 12, 1 / 12]), atol=0.005)


def test_dda_half_in_band_none_invalid_reproducible():
    d = step_map(h=40, w=60, col=30)
    valid = torch.ones(40, 60, dtype=torch.bool)
    valid[10:15] = False
    band = dilate(boundary_mask(d, valid=valid), 10) & valid
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    c1, v1 = dda_points(d, 1001, rho=10, valid=valid, generator=g1)
    c2, v2 = dda_points(d, 1001, rho=10, valid=valid, generator=g2)
    assert torch.equal(c1, c2) and torch.equal(v1, v2)
    col, row = c1[:, 0].long(), c1[:, 1].long()
    in_band = band[row, col]
    assert in_band.sum() == 500  # n // 2 for odd n
    assert in_band[:500].all() and not in_band[500:].any()
    assert valid[row, col].all()
    frac = c1 - c1.floor()
    assert frac.min() >= 0 and frac.max() < 1
    assert torch.equal(v1, d[row, col])
    c3, _ = dda_points(d, 1001, rho=10, valid=valid, generator=torch.Generator().manual_seed(8))
    assert not torch.equal(c1, c3)


def test_dda_band_is_rho_wide():
    d = step_map(h=20, w=40, col=20)
    coords, _ = dda_points(d, 2000, rho=10, generator=torch.Generator().manual_seed(0))
    band_cols = coords[:1000, 0].long()
    # boundary at cols 19, 20; rho = 10: out[i] = any(in[i-5 .. i+4]), so a boundary pixel b
    # spreads to b-4 .. b+5 -> band cols 15..25
    assert band_cols.min() == 15 and band_cols.max() == 25
    c0, _ = dda_points(d, 2000, rho=0, generator=torch.Generator().manual_seed(0))
    assert set(c0[:1000, 0].long().tolist()) == {19, 20}


def test_dda_empty_region_falls_back():
    flat = torch.ones(10, 10)
    coords, _ = dda_points(flat, 100, generator=torch.Generator().manual_seed(0))
    assert coords.shape == (100, 2)
    d = step_map(h=4, w=4, col=2)  # rho 10 band covers everything
    coords, values = dda_points(d, 50, rho=10)
    assert coords.shape == (50, 2) and torch.isfinite(values).all()


def test_errors_named():
    d = torch.full((4, 4), float("nan"))
    with pytest.raises(ValueError, match="no valid pixel"):
        random_points(d, 10)
    with pytest.raises(ValueError, match="no valid pixel"):
        dda_points(d, 10)
    with pytest.raises(ValueError, match="rho"):
        dda_points(torch.ones(4, 4), 10, rho=-1)
    with pytest.raises(ValueError, match="positive"):
        random_points(torch.ones(4, 4), 0)
    with pytest.raises(ValueError, match="without replacement"):
        random_points(torch.ones(4, 4), 17, replacement=False)
    with pytest.raises(ValueError, match="inside the map"):
        lookup_nearest(torch.ones(4, 4), torch.tensor([[4.5, 1.0]]))
    with pytest.raises(ValueError, match="same shape"):
        random_points(torch.ones(4, 4), 3, valid=torch.ones(3, 4, dtype=torch.bool))


def test_without_replacement_distinct():
    coords, _ = random_points(torch.ones(5, 5), 25, replacement=False)
    pix = coords[:, 1].long() * 5 + coords[:, 0].long()
    assert pix.unique().numel() == 25


def test_large_coords_floor_is_sampled_pixel():
    # float32 j + u may round to j + 1 at 4K widths; the sampler must clamp below j + 1
    d = torch.arange(4096.0).repeat(2, 1)
    coords, values = random_points(d, 200000, generator=torch.Generator().manual_seed(3))
    assert torch.equal(lookup_nearest(d, coords), values)


def test_lookup_nearest_edges_and_batch():
    d = torch.arange(6.0).reshape(2, 3)
    pts = torch.tensor([[0.0, 0.0], [2.999, 1.5], [3.0, 2.0], [1.5, 0.2]])
    assert lookup_nearest(d, pts).tolist() == [0.0, 5.0, 5.0, 1.0]
    db = torch.stack([d, 10 + d])
    out = lookup_nearest(db, pts[None].repeat(2, 1, 1))
    assert out.tolist() == [[0.0, 5.0, 5.0, 1.0], [10.0, 15.0, 15.0, 11.0]]


def test_float64_and_numpy_input():
    d = np.arange(20.0).reshape(4, 5)  # numpy float64
    coords, values = dda_points(d, 64, rho=2, generator=torch.Generator().manual_seed(0))
    assert coords.dtype == torch.float32 and values.dtype == torch.float64
    assert torch.equal(values, lookup_nearest(torch.from_numpy(d), coords))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_path():
    d = step_map(h=40, w=60, col=30).to("cuda")
    g = torch.Generator(device="cuda").manual_seed(0)
    coords, values = dda_points(d, 1000, generator=g)
    assert coords.device.type == "cuda" and torch.equal(lookup_nearest(d, coords), values)
    coords, _ = random_points(d, 100, generator=torch.Generator().manual_seed(0))  # CPU gen
    assert coords.device.type == "cuda"


# ---------------------------------------------------------------- fast paths vs references


def _random_gt(shape, seed):
    """Piecewise-constant GT with NaN, +-inf and a random valid mask (invalid pixels)."""
    rng = np.random.default_rng(seed)
    d = (rng.integers(0, 5, shape) * 1.5).astype(np.float32)
    d[rng.random(shape) < 0.05] = np.nan
    d[rng.random(shape) < 0.02] = np.inf
    d[rng.random(shape) < 0.02] = -np.inf
    return d, rng.random(shape) > 0.1


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (7, 1), (33, 47), (2, 19, 23)])
def test_boundary_mask_matches_previous_and_torch_path(shape):
    from smdnets.bench import reference as ref
    from smdnets.boundaries import jump_maps

    d, valid = _random_gt(shape, sum(shape))
    for v in (None, valid):
        vt = None if v is None else torch.from_numpy(v)
        want = ref.boundary_mask(torch.from_numpy(d), 1.0, vt)  # previous implementation
        got = boundary_mask(d, 1.0, v)
        assert torch.equal(got, want)
        # the torch code path (CUDA / autograd inputs) gives the same mask
        tor = jump_maps(torch.from_numpy(d), 1.0, vt, torch)
        assert torch.equal(tor, want)
    # float64 and an integer map
    assert torch.equal(boundary_mask(d.astype(np.float64)), ref.boundary_mask(torch.from_numpy(d)))
    di = np.nan_to_num(d, nan=0, posinf=0, neginf=0).astype(np.int64)
    assert torch.equal(boundary_mask(di), ref.boundary_mask(torch.from_numpy(di)))


@pytest.mark.parametrize("rho", [2, 3, 4, 10, 11])
def test_dilate_torch_path_matches_opencv(rho):
    from smdnets.boundaries import _dilate_torch

    m = np.random.default_rng(rho).random((2, 29, 41)) < 0.03
    k = np.ones((rho, rho), np.uint8)
    for b in range(2):
        want = cv2.dilate(m[b].astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        assert np.array_equal(_dilate_torch(torch.from_numpy(m), rho)[b].numpy(), want > 0)
        assert np.array_equal(dilate(torch.from_numpy(m), rho)[b].numpy(), want > 0)  # batch


def test_dda_matches_previous_statistics_with_invalid_pixels():
    from smdnets.bench import reference as ref

    d, valid = _random_gt((60, 80), 5)
    d = np.where(np.isfinite(d), np.repeat(np.arange(80.0)[None] // 20 * 3, 60, 0), d)
    d = d.astype(np.float32)
    band = (ref.dilate(ref.boundary_mask(torch.from_numpy(d), 1.0, torch.from_numpy(valid)), 10)
            & torch.from_numpy(valid & np.isfinite(d)))  # fmt: skip
    ok = torch.from_numpy(valid & np.isfinite(d))
    coords, values = dda_points(d, 4001, valid=valid, generator=torch.Generator().manual_seed(0))
    col, row = coords[:, 0].long(), coords[:, 1].long()
    assert ok[row, col].all() and torch.isfinite(values).all()
    assert band[row, col][:2000].all() and not band[row, col][2000:].any()
    # the off-band half (drawn by rejection) covers its region uniformly, like the previous
    # nonzero-based draw: per-pixel counts are Poisson around 2001 / #region
    rest = (ok & ~band).reshape(-1)
    counts = torch.bincount(row[2000:] * 80 + col[2000:], minlength=4800).float()
    assert counts[~rest].sum() == 0
    mean = 2001 / int(rest.sum())
    assert abs(counts[rest].mean().item() - mean) < 1e-6
    big = dda_points(d, 200_000, valid=valid, generator=torch.Generator().manual_seed(1))[0]
    cb = torch.bincount(big[100_000:, 1].long() * 80 + big[100_000:, 0].long(), minlength=4800)
    cb = cb.float()[rest]
    assert cb.std().item() / cb.mean().item() < 1.5 / cb.mean().sqrt().item()
