"""The book's figure style: every text at least 9 pt as shown in an 800 px page, plain log
ticks, short labels; the forest plot, the convergence panels and the recipe search's figure
checked on realistic inputs."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from smdnets import figure_style as fs  # noqa: E402


def test_display_scale_is_the_column_over_the_figure_width():
    fig = plt.figure(figsize=(14, 3), dpi=100)
    assert fs.display_scale(fig, column_px=700) == pytest.approx(0.5)
    fig.set_size_inches(5, 3)
    assert fs.display_scale(fig, column_px=700) == 1.0
    plt.close(fig)


def test_legible_fits_a_wide_figure_and_raises_small_text():
    fig, ax = plt.subplots(figsize=(14, 4), dpi=100)
    ax.plot([1, 2], [3, 4])
    ax.set_title("a 6 pt title", fontsize=6)
    ax.tick_params(labelsize=5)
    assert fs.smallest_text_pt(fig) == pytest.approx(2.5)  # 5 pt shrunk to half
    fs.legible(fig)
    assert fig.get_figwidth() == pytest.approx(7.0)  # drawn at the width it is shown
    assert fs.smallest_text_pt(fig) >= fs.MIN_PT
    assert ax.title.get_fontsize() == pytest.approx(fs.MIN_PT)
    plt.close(fig)


def test_plain_log_ticks_print_plain_numbers():
    fig, ax = plt.subplots()
    ax.plot([1, 10], [0.5, 20])
    ax.set_yscale("log")
    fs.plain_log_ticks(ax, "y")
    fig.canvas.draw()
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert labels and not any("^" in t or "times" in t for t in labels)
    assert {"1", "2", "5", "10"} <= set(labels)
    plt.close(fig)


def test_short_label_and_abbreviations():
    assert fs.short_label("short", 10) == "short"
    assert fs.short_label("binocular unet bimodal versus unimodal", 20) == "binocular unet…"
    assert len(fs.short_label("x" * 50, 12)) == 12
    full = "binocular/psm SEE3_avg bimodal vs dim1 disparity (L1)"
    assert fs.abbreviate(full) == "bino/psm SEE3 bimodal vs L1"


def _checks(n=79):
    rng = np.random.default_rng(0)
    effect = rng.normal(-0.1, 0.1, n)
    return pd.DataFrame({
        "claim": np.repeat(np.arange(1, 11), 8)[:n], "label": [
            f"binocular/unet SEE3_avg bimodal vs dim1 disparity (L1) {i}" for i in range(n)],
        "kind": ["less"] * (n - 4) + ["par"] * 4, "tolerance": [0.05] * n,
        "verdict": rng.choice(["held", "not held", "inconclusive"], n), "effect": effect,
        "lo": effect - 0.1, "hi": effect + 0.1, "paper_effect": effect - 0.05,
    })  # fmt: skip


def test_the_forest_plot_is_legible_and_numbered_like_its_table():
    from smdnets.paper.book import status_page

    checks = _checks()
    fig = status_page.plot_forest(checks)
    assert fs.smallest_text_pt(fig) >= fs.MIN_PT
    assert fig.get_figwidth() <= 7.0 + 1e-9
    labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert labels[0] == "1. bino/unet SEE3 bimodal vs L1 0" and len(labels) == len(checks)
    table = status_page.check_lines(checks.assign(n_seeds=3, n_images=40, magnitude="-"))
    assert table["#"].tolist() == list(range(1, len(checks) + 1))
    plt.close(fig)


def test_convergence_panels_are_legible_and_red_only_when_failed():
    from smdnets.paper.stats import convergence

    steps = range(10, 1001, 10)
    rows = [{"preset": p, "seed": s, "step": st, "loss": 3 * np.exp(-st / 300) + 1,
             "total_steps": 1000}
            for p in ("a", "b", "c", "d") for s in (0, 1) for st in steps]  # fmt: skip
    per_row = pd.DataFrame({"preset": ["a", "b", "c", "d"], "tail_change_min": -0.01,
                            "epe_cv": 0.05, "converged": [True, False, None, True]})  # fmt: skip
    fig = convergence.plot_training_curves(pd.DataFrame(rows), per_row)
    assert fs.smallest_text_pt(fig) >= fs.MIN_PT
    colors = [ax.title.get_color() for ax in fig.axes]
    assert colors == ["black", "firebrick", "black", "black"]  # "c" was not judged
    assert len(fig.axes) == 4  # no empty panel left
    plt.close(fig)


def test_the_comparison_bars_put_both_sides_on_one_relative_scale():
    from smdnets.paper.tables import synthetic as synthetic_tables
    from smdnets.paper.tables import synthetic_page as table_page

    records = []
    for i, row in enumerate(synthetic_tables.rows("table2")):
        records.append({"split": row.split, "mode": row.mode, "backbone": row.backbone,
                        "variant": row.variant, "metric": "SEE3_avg", "value": 10.0 + i,
                        "std": 0.5})  # fmt: skip
    fig = table_page.plot_comparison(pd.DataFrame(records), "table2", metric="SEE3_avg")
    from matplotlib.container import BarContainer

    ax = fig.axes[0]
    ours, theirs = [c for c in ax.containers if isinstance(c, BarContainer)]
    widths = [[bar.get_width() for bar in c] for c in (ours, theirs)]
    assert np.mean(widths[0]) == pytest.approx(1.0) and np.mean(widths[1]) == pytest.approx(1.0)
    assert all(t.get_rotation() == 0 for t in ax.get_yticklabels())
    assert fs.smallest_text_pt(fig) >= fs.MIN_PT and fig.get_figwidth() <= 7.0 + 1e-9
    plt.close(fig)
