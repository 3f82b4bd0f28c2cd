"""Point clouds: closed-form back-projection, PLY round trip, flying-pixel count."""

import numpy as np
import pytest
import torch

from smdnets import pointcloud


def test_depth_closed_form_and_invalid():
    disp = np.array([[10.0, 0.0], [20.0, np.inf]])
    depth = pointcloud.disparity_to_depth(disp, focal=100.0, baseline=0.5)
    assert depth[0, 0] == pytest.approx(5.0)
    assert depth[1, 0] == pytest.approx(2.5)
    assert np.isinf(depth[0, 1]) and np.isinf(depth[1, 1])
    # Middlebury doffs shifts the disparity before inversion
    assert pointcloud.disparity_to_depth(disp, focal=100.0, baseline=0.5, doffs=10.0)[
        0, 0
    ] == pytest.approx(2.5)


def test_back_projection_of_pixel_centres():
    depth = np.full((2, 4), 2.0)
    pts, idx = pointcloud.depth_to_points(depth, focal=2.0, cx=2.0, cy=1.0)
    assert len(pts) == 8 and list(idx) == list(range(8))
    # pixel (row 0, col 0) has its centre at (0.5, 0.5): X = (0.5 - 2) * 2 / 2
    np.testing.assert_allclose(pts[0], [-1.5, -0.5, 2.0])
    np.testing.assert_allclose(pts[7], [1.5, 0.5, 2.0])


def test_ply_round_trip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    cols = np.random.default_rng(1).uniform(size=(50, 3))
    path = pointcloud.write_ply(tmp_path / "cloud.ply", pts, cols)
    back, back_cols = pointcloud.read_ply(path)
    np.testing.assert_array_equal(back, pts)
    np.testing.assert_array_equal(back_cols, np.round(cols * 255).astype(np.uint8))
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(ValueError, match="truncated"):
        pointcloud.read_ply(path)


def test_flying_pixels_count_smoothed_step():
    gt = torch.full((8, 16), 10.0)
    gt[:, 8:] = 30.0
    sharp = gt.clone()
    smooth = gt.clone()
    smooth[:, 7] = 20.0  # a regressed value between the two surfaces
    smooth[:, 8] = 20.0
    assert pointcloud.flying_pixels(sharp, gt, band=3)["count"] == 0
    res = pointcloud.flying_pixels(smooth, gt, band=3)
    assert res["count"] == 16
    assert res["band_pixels"] == 8 * 4  # columns 6..9 after a 3x3 dilation of columns 7, 8
    assert res["fraction"] == pytest.approx(0.5)
