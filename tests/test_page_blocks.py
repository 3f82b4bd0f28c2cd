"""What the book pages show: verdict summaries, seed figures, narrow tables, real scenes."""

from pathlib import Path
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from smdnets import plotting  # noqa: E402
from smdnets.paper.book import page_blocks as page_blocks  # noqa: E402
from smdnets.paper.stats.verdicts import compare  # noqa: E402
from smdnets.paper.tables.claims import Claim, claims_table1  # noqa: E402


def _claims():
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 0.05, (3, 8)), rng.normal(1.5, 0.05, (3, 8))
    return [
        Claim("t.one", "A is lower than B.", (compare(a, b, "SEE3 A vs B"),)),
        Claim(
            "t.two",
            "A is on par with B.",
            (compare(a, b, "EPE A vs B", kind="par", tolerance=0.15), compare(b, a, "x")),
        ),
    ]


def test_claims_summary_counts_every_check():
    summary = page_blocks.claims_summary(_claims())
    assert list(summary["verdict"]) == ["held", "not held"]
    assert summary.loc[1, ["held", "not held", "inconclusive", "missing"]].tolist() == [1, 1, 0, 0]


def test_checks_compact_has_one_short_row_per_check():
    table = page_blocks.checks_compact(_claims())
    assert len(table) == 3 and table.shape[1] + 1 <= page_blocks.MAX_COLUMNS
    assert table.map(lambda v: len(str(v))).to_numpy().max() <= 200
    assert "tol. +15 %" in table.loc[1, "check"]
    assert (
        table.loc[0, "effect % [90 %]"].startswith("-") and "[" in table.loc[0, "effect % [90 %]"]
    )


def test_verdict_markdown_lists_each_claim():
    text = page_blocks.verdict_markdown(_claims(), profile="tiny")
    assert "**held**: A is lower than B." in text and "**not held**" in text and "noise" in text


def _results(seed_values=True):
    """A Table 1 frame as synthetic_tables.reproduce returns it, three seeds per row."""
    from smdnets.paper.tables.synthetic import rows

    records = []
    for i, row in enumerate(rows("table1")):
        for metric in ("SEE3_avg", "EPE_avg"):
            per_seed = np.array([1.0, 1.2, 1.1]) + i
            record = {"split": row.split, "mode": row.mode, "backbone": row.backbone,
                      "variant": row.variant, "metric": metric, "value": per_seed.mean(),
                      "std": per_seed.std(ddof=1), "n": 3,
                      "samples": np.repeat(per_seed[:, None], 4, axis=1)}  # fmt: skip
            if seed_values:
                record["seed_values"] = per_seed.tolist()
            records.append(record)
    return pd.DataFrame(records)


@pytest.mark.parametrize("seed_values", [True, False])
def test_seed_points_mean_interval_and_paper_value(seed_values):
    points = page_blocks.seed_points(_results(seed_values), "table1", "SEE3_avg")
    assert len(points) == 12
    first = points.iloc[0]
    np.testing.assert_allclose(first["seeds"], [1.0, 1.2, 1.1])
    assert first["mean"] == pytest.approx(1.1)
    assert first["lo"] < first["mean"] < first["hi"]
    # the paper reports every Table 1 row
    assert np.isfinite(points["paper"]).all()
    assert first["label"] == "binocular unet dim1 disparity (L1)"


def test_seed_points_one_seed_has_no_interval():
    frame = _results().assign(seed_values=[[1.0]] * 24, samples=None)
    points = page_blocks.seed_points(frame, "table1", "EPE_avg")
    assert points["lo"].isna().all() and (points["seeds"].map(len) == 1).all()


def test_plot_seeds_draws_dots_bars_and_paper_markers_on_one_axis():
    from smdnets.figure_style import MIN_PT, smallest_text_pt

    fig = page_blocks.plot_seeds(_results(), "table1", title="Table 1")
    axes = fig.axes
    assert len(axes) == 2  # two panels; the paper's values on the same axis, no twin
    dots = [line for line in axes[0].lines if line.get_marker() == "o"]
    assert len(dots) == 12 and all(len(d.get_xdata()) == 3 for d in dots)
    assert len(axes[0].collections) == 12  # one seed-interval bar per row
    paper = [line for ax in axes for line in ax.lines if line.get_marker() == "D"]
    assert len(paper) == 2 and len(paper[0].get_xdata()) == 12
    # both sides relative to their mean row: the means of both average to 1
    means = [np.mean(d.get_xdata()) for d in dots]
    assert np.mean(means) == pytest.approx(1.0)
    assert np.nanmean(paper[0].get_xdata()) == pytest.approx(1.0)
    assert "90 % seed interval" in fig._suptitle.get_text()
    assert smallest_text_pt(fig) >= MIN_PT
    plt.close(fig)


def test_split_columns_keeps_a_metric_together_and_fits():
    from smdnets.paper.tables.reported import side_by_side

    wide = side_by_side(_results(), "table1", compact=True)
    parts = page_blocks.split_columns(wide, max_columns=10)
    assert all(p.shape[1] + 1 <= 10 for p in parts)
    assert sum(p.shape[1] for p in parts) == wide.shape[1]
    for p in parts:
        metrics = p.columns.get_level_values(0)
        assert all((metrics == m).sum() == 3 for m in set(metrics))
    flat = pd.DataFrame(np.zeros((2, 17)))
    assert [p.shape[1] for p in page_blocks.split_columns(flat, max_columns=9)] == [8, 8, 1]


def test_labelled_parts_keep_their_row_labels():
    bench = pd.DataFrame({"impl": ["a", "b"], "pass": pd.Series(["fwd", "bwd"], dtype="str"),
                          **{f"m{i}": [1.0, 2.0] for i in range(12)}})  # fmt: skip
    parts = page_blocks.split_columns(page_blocks.labelled(bench), max_columns=9)
    assert all(p.index.names == ["impl", "pass"] and p.shape[1] + 2 <= 9 for p in parts)
    assert sum(p.shape[1] for p in parts) == 12
    numbers_first = pd.DataFrame({"n": [1, 2], "name": ["a", "b"]})
    assert page_blocks.labelled(numbers_first) is numbers_first
    assert page_blocks.clip_text(pd.Series(["x" * 300], dtype="str")).str.len().max() <= 200


def test_claims_of_a_real_table_frame_summarise():
    from smdnets.paper.tables.reported import load_reported

    paper = load_reported()
    claims = claims_table1(paper[paper["table"] == "table1_output_representation"])
    summary = page_blocks.claims_summary(claims)
    assert (summary["verdict"] == "held").all()


def test_fill_sparse_fills_only_empty_pixels():
    a = np.full((9, 9), np.nan)
    a[4, 4] = 3.0
    out = plotting.fill_sparse(a, 3)
    assert out[4, 4] == 3.0 and out[3, 3] == 3.0 and np.isnan(out[0, 0])


def test_compare_scene_panels_share_colour_scales():
    rng = np.random.default_rng(0)
    gt = np.tile(np.linspace(2, 20, 40), (24, 1))
    preds = {"A": gt + rng.normal(0, 1, gt.shape), "B": gt + 0.1}
    errors = {k: np.abs(v - gt) for k, v in preds.items()}
    fig = plotting.compare_scene(np.zeros((24, 40, 3)), gt, preds, errors, center=(20, 12),
                                 patch=10, title="scene")  # fmt: skip
    images = [ax.images[0] for ax in fig.axes if ax.images]
    assert len(images) == 12
    disp = [im.get_clim() for im in images if im.get_cmap().name == "magma"]
    err = [im.get_clim() for im in images if im.get_cmap().name == "hot"]
    assert len(disp) == 6 and len(set(disp)) == 1 and disp[0] == (2.0, 20.0)
    assert len(err) == 4 and len(set(err)) == 1
    with pytest.raises(ValueError, match="two methods"):
        plotting.compare_scene(gt, gt, {"A": gt}, {"A": gt}, center=(0, 0), patch=4)
    plt.close(fig)


@pytest.mark.realdata
def test_scene_maps_on_a_shipped_middlebury_scene():
    """Table 7's plan on the shipped samples, two untrained tiny models: the maps are on the GT
    grid, the errors are |pred - gt| on valid pixels, the zoom lies inside the image."""
    import torch

    from smdnets.engine import experiments
    from smdnets.engine.builders import build_model
    from smdnets.paper.figures import real_scenes
    from smdnets.paper.tables import real as real_tables

    plan = real_tables.table7_plan(profile="tiny")
    torch.manual_seed(0)
    runs = {}
    for variant in real_scenes.SCENE_METHODS:
        config = experiments.resolve(real_tables.TABLE7_PRESETS[variant], "tiny")
        model = build_model(config).eval()
        runs[variant] = SimpleNamespace(
            config=config, dir=Path(variant), load_model=lambda m=model: m
        )
    scene = real_scenes.scene_maps(plan, runs, index=0)
    H, W = scene.gt.shape
    assert scene.image.shape == (H, W, 3) and not scene.sparse
    assert list(scene.disparity) == ["original PSMNet", "SMD (+Ours)"]
    for m, d in scene.disparity.items():
        assert d.shape == (H, W) and np.isfinite(d).all()
        valid = np.isfinite(scene.gt)
        np.testing.assert_allclose(scene.error[m][valid], np.abs(d - scene.gt)[valid], rtol=1e-5)
        assert np.isnan(scene.error[m][~valid]).all()
    x, y = scene.center
    assert 0 <= x < W and 0 <= y < H
    assert set(scene.metrics.index) == set(scene.disparity)
    fig = real_scenes.plot_scene(scene)
    assert "middlebury" in fig._suptitle.get_text()
    plt.close(fig)
    # the 3D view: one cloud per map, a point per valid GT pixel, with the scene's calibration
    from smdnets.paper.figures.fig1_point_clouds import nominal_camera, plot_point_clouds

    clouds = real_scenes.scene_clouds(scene)
    assert list(clouds) == ["GT", *scene.disparity]
    sample = scene.sample
    assert str(sample.name) == scene.name == str(real_scenes.scene_sample(plan, 0).name)
    assert nominal_camera(sample)["source"] == "calib.txt"
    ok = np.isfinite(scene.gt) & (np.nan_to_num(scene.gt) > 0)
    cam = nominal_camera(sample)
    for label, c in clouds.items():
        assert len(c["points"]) == len(c["index"]) == int(ok.sum())
        np.testing.assert_array_equal(c["disp"], sample.disp.numpy() if label == "GT"
                                      else scene.disparity[label])  # fmt: skip
        # Z = f * B / (d * scale + doffs) at the first point, by hand
        i = c["index"][0]
        d = c["disp"].ravel()[i] * float(sample.scale)
        z = cam["focal"] * cam["baseline"] / (d + cam["doffs"])
        assert c["points"][0, 2] == pytest.approx(z, rel=1e-6)
    assert not clouds["GT"]["flying"].any()  # the GT has no error, so no flying pixel
    fig = plot_point_clouds(clouds, max_points=2000)
    assert len(fig.axes) == 2 * len(clouds)
    plt.close(fig)


def test_clip_text_cuts_long_text_only():
    frame = pd.DataFrame({"a": ["x" * 500, "short"], "n": [1.23456789, 2.0], "l": [[1, 2], [3]]})
    out = page_blocks.clip_text(frame, limit=100)
    assert len(out.loc[0, "a"]) <= 100 and out.loc[0, "a"].endswith("chars)")
    assert out.loc[1, "a"] == "short" and out["n"].tolist() == [1.23456789, 2.0]
    assert out.loc[0, "l"] == "1, 2"


_HIDDEN = {"hide-input", "hide-cell", "remove-input", "remove-cell"}


def _visible_code(name):
    import nbformat

    repo = Path(__file__).resolve().parents[1]
    nb = nbformat.read(repo / "notebooks" / f"{name}.ipynb", as_version=4)
    return [c for c in nb.cells if c.cell_type == "code"
            and not _HIDDEN & set(c.metadata.get("tags", []))]  # fmt: skip


def _notebooks():
    from smdnets.paper.book.build import toc_notebooks

    return [n for n in toc_notebooks() if n != "reproduction_status"]  # the lead's page


@pytest.mark.parametrize("name", _notebooks())
def test_a_page_shows_the_parameters_and_at_most_one_call(name):
    """Plumbing is behind a toggle: the visible code is the parameters cell and at most one
    call a reader would copy, each line within the text column (88 characters)."""
    cells = _visible_code(name)
    assert "parameters" in cells[0].metadata.get("tags", []), f"{name}: parameters hidden"
    assert len(cells) <= 2, f"{name}: {len(cells)} visible code cells"
    long = [line for c in cells for line in c.source.splitlines() if len(line) > 88]
    assert not long, f"{name}: visible lines over 88 characters: {long}"


def test_cell_text_shows_no_repr_no_nan_and_sensible_digits():
    assert page_blocks.cell_text(float("nan")) == "–" and page_blocks.cell_text(None) == "–"
    assert page_blocks.cell_text({"test/none/gt/first4": 4}) == "test/none/gt/first4: 4"
    assert page_blocks.cell_text([1.0, 2.5]) == "1, 2.5"
    assert (
        page_blocks.cell_text(889.0) == "889" and page_blocks.cell_text(0.000123456) == "0.0001235"
    )
    assert page_blocks.cell_text(1.23456789, digits=3) == "1.23"
    assert (
        page_blocks.cell_text(np.bool_(True)) == "yes"
        and page_blocks.cell_text("x" * 500) == "x" * 500
    )


def test_markdown_cell_keeps_a_claim_with_a_pipe_and_a_line_break_in_one_cell():
    assert page_blocks.markdown_cell("SEE |A-B|\nis small") == "SEE \\|A-B\\| is small"
    assert page_blocks.markdown_cell(float("nan")) == "-" and page_blocks.markdown_cell(3) == "3"
    table = page_blocks.markdown_table(pd.DataFrame({"a|b": ["x\ny"]}))
    assert table.splitlines() == ["| a\\|b |", "|---|", "| x y |"]


def test_show_hides_a_range_index_and_wraps_long_cells():
    frame = pd.DataFrame({"a": [1.5, np.nan], "b": ["short", "long " * 80]})
    html = page_blocks.show(frame).to_html()
    assert "white-space: normal" in html and "–" in html and "long long" in html
    assert "...)" not in html and "nan" not in html.lower().replace("nan-", "")
    assert 'class="row_heading' not in html  # no 0..N column
    keyed = page_blocks.show(frame.set_index("b"), caption="Data").to_html()
    assert 'class="row_heading' in keyed and "<caption>Data</caption>" in keyed
