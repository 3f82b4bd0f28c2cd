"""Figure helpers: Fig. 3 maps (smdnets.paper.figures.fig3_maps), Fig. 5 scales / zooms / memory
(fig5_resolution), Figs. 1 and 7 point clouds (fig1_point_clouds), the shared runs
(figure_runs). Untrained tiny models stand
in for trained runs (a checkpoint of their initial weights is written into a temporary run
directory), so nothing here trains."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from smdnets.data.sample import StereoSample  # noqa: E402
from smdnets.engine import experiments  # noqa: E402
from smdnets.engine.builders import build_model  # noqa: E402
from smdnets.engine.checkpoint import save_checkpoint  # noqa: E402
from smdnets.engine.config import get_preset, to_dict  # noqa: E402
from smdnets.paper.figures import fig1_point_clouds, fig3_maps, fig5_resolution  # noqa: E402
from smdnets.paper.figures import runs as figure_runs  # noqa: E402
from smdnets.paper.tables.claims import claim_constant_memory  # noqa: E402


def fake_run(tmp_path, preset: str, seed: int = 0):
    """A Run of ``preset`` (tiny) whose checkpoint holds freshly initialised weights."""
    config = get_preset(preset, "tiny")
    torch.manual_seed(seed)
    model = build_model(config).eval()
    run_dir = tmp_path / preset
    run_dir.mkdir(parents=True, exist_ok=True)
    save_checkpoint(run_dir / "checkpoint.pt", {"model": model.state_dict(),
                                                "config": to_dict(config)})  # fmt: skip
    return experiments.Run(dir=run_dir, config=config), model


def step_sample(h=16, w=32, scale=4, channels=3, near=8.0, far=2.0) -> StereoSample:
    """A pair whose GT is a vertical step: left half ``far``, right half ``near`` (input px)."""
    H, W = h * scale, w * scale
    disp = torch.full((H, W), far)
    disp[:, W // 2 :] = near
    g = torch.Generator().manual_seed(0)
    left = torch.rand(channels, h, w, generator=g)
    return StereoSample(left=left, right=torch.roll(left, -2, dims=-1), disp=disp,
                        valid=torch.ones(H, W, dtype=torch.bool), name="step",
                        scale=float(scale))  # fmt: skip


@pytest.fixture(scope="module")
def smd(tmp_path_factory):
    return fake_run(tmp_path_factory.mktemp("runs"), "psm-bimodal-dda10")


@pytest.fixture(scope="module")
def psm(tmp_path_factory):
    return fake_run(tmp_path_factory.mktemp("runs"), "psm-original")


def test_presets_are_the_papers_rows():
    from smdnets.engine.presets import PRESETS

    used = [fig3_maps.FIG3_PRESET, *fig5_resolution.FIG5_PRESETS.values()]
    used += [p for task in fig1_point_clouds.CLOUD_PRESETS.values() for p in task.values()]
    assert all(p in PRESETS for p in used)
    assert (
        fig5_resolution.FIG5_SCALES["tiny"] == (1, 2, 4)
        and max(fig5_resolution.FIG5_SCALES["cpu"]) == 16
    )
    # paper: 540x960 input at the largest scale is >= 128 Mpx
    assert 540 * 960 * max(fig5_resolution.FIG5_SCALES["paper"]) ** 2 >= 128e6


def test_output_maps_shapes_and_mode(smd):
    _, model = smd
    sample = step_sample()
    maps = fig3_maps.output_maps(model, sample)
    assert set(maps) == {"mu1", "mu2", "pi", "1-pi", "b1", "b2", "entropy", "d"}
    for v in maps.values():
        assert v.shape == (64, 128) and np.isfinite(v).all()
    assert ((0 <= maps["pi"]) & (maps["pi"] <= 1)).all()  # a mixture weight, not a logit
    # Eq. 6: the estimate is one of the two means at every pixel
    is_mode = np.isclose(maps["d"], maps["mu1"]) | np.isclose(maps["d"], maps["mu2"])
    assert is_mode.all()
    fig = fig3_maps.plot_fig3(sample, maps, title="t")
    assert len(fig.axes) >= 8
    plt.close(fig)


def test_output_maps_refuse_non_bimodal(psm):
    with pytest.raises(ValueError, match="bimodal"):
        fig3_maps.output_maps(psm[1], step_sample())


def test_predict_gt_original_is_nearest_upsampled(psm):
    run, model = psm
    sample = step_sample()
    full = figure_runs.predict_gt(model, run, sample)
    low = fig5_resolution.original_prediction(model, run, sample)
    assert full.shape == (64, 128) and low.shape == (16, 32)
    np.testing.assert_array_equal(full, np.repeat(np.repeat(low, 4, 0), 4, 1))


def test_multires_predictions_sizes_and_memmap(smd, tmp_path):
    _, model = smd
    sample = step_sample()
    preds = fig5_resolution.multires_predictions(model, sample, (1, 2, 2.5))
    assert {s: p.shape for s, p in preds.items()} == {1.0: (16, 32), 2.0: (32, 64), 2.5: (40, 80)}
    mm = fig5_resolution.multires_predictions(model, sample, (2,), folder=tmp_path)
    assert (tmp_path / "disparity_x2.npy").is_file()
    np.testing.assert_allclose(mm[2.0], preds[2.0], atol=1e-5)


def test_zoom_center_finds_the_edge_and_panels_cover_same_region():
    sample = step_sample()
    x, y = fig5_resolution.zoom_center(sample, window=8)
    assert abs(x - 16) <= 4  # the step is at input x = 16
    preds = {1.0: np.arange(16 * 32, dtype=float).reshape(16, 32)}
    preds[2.0] = np.repeat(np.repeat(preds[1.0], 2, 0), 2, 1)
    panels = fig5_resolution.zoom_panels(preds, preds[1.0], (x, y), (8, 4))
    assert panels["SMD x2"][8].shape == (16, 16) and panels["SMD x1"][4].shape == (4, 4)
    # the same scene region at both scales: x2 crop = x1 crop nearest-upsampled
    np.testing.assert_array_equal(
        panels["SMD x2"][8], np.repeat(np.repeat(panels["SMD x1"][8], 2, 0), 2, 1)
    )
    np.testing.assert_array_equal(panels["original (nearest)"][8], panels["SMD x1"][8])
    fig = fig5_resolution.plot_zoom_levels(panels, vmin=0, vmax=600)
    assert len(fig.axes) == 3 * 2
    plt.close(fig)
    fig = fig5_resolution.plot_scales(preds, preds[1.0])
    plt.close(fig)


def test_nominal_camera_and_point_cloud_of_a_plane():
    sample = step_sample(near=4.0, far=4.0)
    cam = fig1_point_clouds.nominal_camera(sample)
    assert cam["focal"] == 128 and cam["baseline"] == 1.0 and "nominal" in cam["source"]
    points, colors, index = fig1_point_clouds.point_cloud(sample.disp.numpy(), sample)
    assert points.shape == (64 * 128, 3) and colors.dtype == np.uint8 and len(index) == 64 * 128
    # d = 4 input px = 16 GT px: Z = f B / d = 128 / 16 = 8 everywhere
    np.testing.assert_allclose(points[:, 2], 8.0)
    # Middlebury-style calibration (doffs) is used when present
    sample.calib = {"cam0": [[100, 0, 60], [0, 100, 30], [0, 0, 1]], "baseline": 200.0,
                    "doffs": 4.0, "width": 128}  # fmt: skip
    cam = fig1_point_clouds.nominal_camera(sample)
    assert cam == {"focal": 100.0, "baseline": 200.0, "doffs": 4.0, "cx": 60.0, "cy": 30.0,
                   "source": "calib.txt"}  # fmt: skip
    points, _, _ = fig1_point_clouds.point_cloud(sample.disp.numpy(), sample)
    np.testing.assert_allclose(points[:, 2], 100 * 200 / (16 + 4))


def test_cloud_comparison_counts_flying_pixels(smd, psm, tmp_path):
    from smdnets.pointcloud import read_ply

    runs = {"original": psm[0], "SMD": smd[0]}
    models = {"original": psm[1], "SMD": smd[1]}
    sample = step_sample()
    table, clouds = fig1_point_clouds.cloud_comparison(models, runs, sample, out_dir=tmp_path)
    assert list(table["method"]) == ["GT", "original", "SMD"]
    gt = table.set_index("method").loc["GT"]
    assert gt["flying"] == 0 and gt["EPE"] == 0 and gt["band_pixels"] > 0
    assert (table["flying"] <= table["band_pixels"]).all()
    for label, c in clouds.items():
        assert c["flying_map"].sum() == table.set_index("method").loc[label, "flying"]
        assert c["flying"].sum() <= c["flying_map"].sum()
        pts, _ = read_ply(tmp_path / f"{label}.ply")
        assert pts.shape == c["points"].shape
    fig = fig1_point_clouds.plot_point_clouds(clouds, max_points=500)
    assert len(fig.axes) == 6
    plt.close(fig)


def test_memory_helpers(tmp_path):
    import pandas as pd

    df = pd.DataFrame({"method": ["SMD"] * 3 + ["PSM"], "scale": [1.0, 2.0, 4.0, 1.0],
                       "peak_anon_mib": [100.0, 101.0, 104.0, 90.0]})  # fmt: skip
    peaks = fig5_resolution.memory_peaks(df)
    assert peaks == {1.0: 100.0, 2.0: 101.0, 4.0: 104.0}
    assert claim_constant_memory(peaks).held
    with pytest.raises(ValueError, match="methods"):
        fig5_resolution.memory_peaks(df, "nope")
    path = fig5_resolution.fig5_memory_path(tmp_path, "tiny")
    assert path == tmp_path.resolve() / "fig5_memory_tiny.csv"
    fig5_resolution.write_memory_csv(df, path)
    assert pd.read_csv(path).shape == df.shape


@pytest.mark.slow
def test_measure_memory_in_fresh_processes(smd, psm):
    sample = step_sample()
    df = fig5_resolution.measure_memory({"SMD": smd[0], "PSM": psm[0]}, sample, (1, 2), threads=1)
    assert list(df["method"]) == ["SMD", "SMD", "PSM", "PSM"]
    assert list(df["out_size"]) == ["16x32", "32x64"] * 2
    assert df["finite"].all() and (df["peak_anon_mib"] > 10).all()
    assert (df["peak_anon_mib"] >= df["delta_anon_mib"]).all()
    assert df.loc[df["scale"] == 1.0, "vs_x1"].tolist() == [1.0, 1.0]
    fig = fig5_resolution.plot_memory(df)
    plt.close(fig)


def test_map_statistics_regions(smd):
    _, model = smd
    sample = step_sample()
    maps = fig3_maps.output_maps(model, sample)
    stats = fig3_maps.map_statistics(maps, sample, band=3)
    assert list(stats.index) == ["boundary band", "elsewhere"]
    # the step at x = 64 of a 128-wide GT: band = columns 62..65 (2 boundary + 1 each side)
    assert stats.loc["boundary band", "pixels"] == 64 * 4
    assert stats["pixels"].sum() == 64 * 128
    assert ((stats["estimate = mu1"] >= 0) & (stats["estimate = mu1"] <= 1)).all()
    assert np.isfinite(stats.to_numpy(dtype=float)).all()


def test_memory_rows_in_mib_and_relative_to_scale_one():
    import pandas as pd

    run, _ = fake_run_config_only("psm-bimodal-dda10")
    res = {"out_size": [40, 80], "seconds": 0.5, "peak_anon": 3 * 2**20, "base_anon": 2**20,
           "ru_maxrss": 5 * 2**20, "cuda_peak": None, "finite": True}  # fmt: skip
    row = fig5_resolution._memory_row("SMD", run, 2.0, res)
    assert row["out_size"] == "40x80" and row["out_mpx"] == 40 * 80 / 1e6
    assert (row["peak_anon_mib"], row["delta_anon_mib"], row["ru_maxrss_mib"]) == (3.0, 2.0, 5.0)
    assert np.isnan(row["cuda_peak_mib"]) and row["preset"] == "psm-bimodal-dda10"
    df = pd.DataFrame({"method": ["A", "A", "B"], "scale": [1.0, 4.0, 2.0],
                       "peak_anon_mib": [100.0, 150.0, 80.0]})  # fmt: skip
    out = fig5_resolution._with_vs_x1(df)
    assert out["vs_x1"].tolist()[:2] == [1.0, 1.5] and np.isnan(out["vs_x1"].iloc[2])


def fake_run_config_only(preset: str):
    """A Run of ``preset`` (tiny) without a run directory (only its config is read)."""
    return experiments.Run(dir=None, config=get_preset(preset, "tiny")), None
