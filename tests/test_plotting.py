"""Colour maps and figure helpers."""

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from smdnets import plotting


def test_colorize_range_and_invalid():
    v = np.array([[0.0, 1.0], [np.nan, 0.5]])
    rgb = plotting.colorize(v, cmap="gray", vmin=0, vmax=1)
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 2, 3)
    assert tuple(rgb[0, 0]) == (0, 0, 0) and tuple(rgb[0, 1]) == (255, 255, 255)
    assert tuple(rgb[1, 0]) == (0, 0, 0)  # NaN drawn black
    assert rgb[1, 1, 0] == 128
    with pytest.raises(ValueError, match="expects an"):
        plotting.colorize(np.zeros(3))


def test_save_png_round_trip(tmp_path):
    import cv2

    rgb = plotting.colorize(np.arange(12.0).reshape(3, 4))
    path = plotting.save_png(tmp_path / "a.png", rgb)
    np.testing.assert_array_equal(cv2.imread(str(path))[..., ::-1], rgb)


def test_zoom_clips_to_image():
    a = np.arange(100).reshape(10, 10)
    assert plotting.zoom(a, (0, 0), 4).tolist() == a[:4, :4].tolist()
    assert plotting.zoom(a, (9, 9), 4).tolist() == a[6:, 6:].tolist()


def test_show_maps_makes_one_axis_per_panel():
    fig = plotting.show_maps(
        {"a": np.zeros((4, 8)), "b": np.ones((4, 8)), "img": np.zeros((4, 8, 3))}, ncols=2
    )
    assert len([ax for ax in fig.axes if ax.get_title()]) == 3
