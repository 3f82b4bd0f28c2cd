"""The performance page's loader reads the committed benchmark files, each with its provenance."""

from pathlib import Path

import pandas as pd
import pytest

from smdnets.bench import page
from smdnets.bench.runner import BENCHMARKS, default_out_dir

BENCH = Path(__file__).resolve().parents[1] / "book" / "bench"


def test_committed_files_load_with_provenance():
    assert default_out_dir() == BENCH  # a source checkout writes where the page reads
    results = page.load()
    # every benchmark of smdnets bench has its committed table (the page renders them all)
    assert set(BENCHMARKS) <= set(results), sorted(set(BENCHMARKS) - set(results))
    for name, r in results.items():
        assert isinstance(r.table, pd.DataFrame) and len(r.table), name
        assert r.notes, f"{name}.txt is missing or empty"
        missing = [k for k in page.PROVENANCE_KEYS if k not in r.provenance]
        assert not missing, f"{name}.json lacks {missing}"
        p = r.provenance
        assert p["name"] == name and p["mode"] in ("quick", "full")
        assert len(p["git"]["commit"]) == 40 and isinstance(p["git"]["dirty"], bool)
        assert p["command"].startswith("smdnets bench") and p["wall_s"] > 0
        assert {"cpu", "logical_cpus", "torch", "date"} <= set(p["machine"])
    prov = page.provenance_table(results)
    assert list(prov["benchmark"]) == list(results) and not (prov["commit"] == "unknown").any()
    assert len(page.machine_table(results)) >= 1
    assert {"cpu", "mode", "git"} <= set(page.machine())
    assert "command" not in prov  # long commands are code blocks, not table cells
    commands = page.commands_markdown(results)
    assert commands.count("```console") >= 1 and "smdnets bench" in commands
    line = page.measured_line(results["predict"])
    commit = results["predict"].provenance["git"]["commit"][:10]
    assert line.startswith("Measured ") and f"`{commit}`" in line
    behind = page.commits_since(results["predict"].provenance["git"]["commit"])
    if behind:
        assert f"The code is {behind} commit(s) newer" in line
    elif behind == 0:
        assert line.endswith("The code is that commit's.")


def test_full_width_rows_carry_the_official_figures():
    results = page.load()
    pred, train = results["full_predict"].table, results["full_train"].table
    assert {"official_s", "official_peak_gib", "time_vs_official", "peak_rss_gib"} <= set(pred)
    assert set(pred.dropna(subset=["official_s"])["scale"]) >= {1.0, 2.0}
    assert {"official_s", "time_vs_official", "target_s"} <= set(train)
    assert train["official_s"].iloc[0] == 31.6


def test_shown_tables_and_plots_render():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = page.load()
    for r in results.values():
        assert len(page.shown(r).columns) > 0
    for name, plot in (("full_predict", page.plot_full_predict), ("full_train",
                       page.plot_full_train), ("head", page.plot_head),
                       ("predict", page.plot_predict)):  # fmt: skip
        plt.close(plot(results[name]))


def test_empty_folder_says_how_to_fill_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="make bench"):
        page.load(tmp_path)


def _result(name, rows):
    return page.BenchResult(name, pd.DataFrame(rows))


def test_full_predict_verdict_by_hand():
    rows = [
        {"impl": "new", "scale": s, "official_s": 10.0, "time_vs_official": t, "peak_rss_gib": m}
        for s, t, m in ((1.0, 0.4, 1.0), (2.0, 0.6, 1.05), (8.0, 0.5, 1.10))
    ] + [{"impl": "previous", "scale": 1.0, "official_s": 10.0, "time_vs_official": 0.1,
          "peak_rss_gib": 9.0}]  # fmt: skip
    text = page.full_predict_verdict(_result("full_predict", rows))
    assert "(x1, x2, x8): **not met** (worst: x2, 0.60 x the official time)" in text
    assert "Peak RSS at x8 / x1 = 1.100, target <= 1.15: **met**" in text
    quick = page.full_predict_verdict(_result("full_predict", rows[:2]))
    assert "(x1, x2): **not met**" in quick and "x8 not measured in this mode" in quick
    # another impl's rows, judged on their own: 0.1 <= 0.5 at x1, one scale only
    other = page.full_predict_verdict(_result("full_predict", rows), impl="previous")
    assert "(x1): **met**" in other
    with pytest.raises(ValueError, match="no rows of 'bf16'.*'new', 'previous'"):
        page.full_predict_verdict(_result("full_predict", rows), impl="bf16")


def test_full_train_verdict_by_hand():
    row = {"median_s": 18.0, "official_s": 31.6, "time_vs_official": 0.57, "target_s": 20.0}
    assert page.full_train_verdict(_result("full_train", [row])) == (
        "18.0 s, 0.57 x the official 31.6 s; target <= 20 s: **met**."
    )
    slow = page.full_train_verdict(_result("full_train", [{**row, "median_s": 43.0}]))
    assert slow.endswith("**not met**.")
    other = page.full_train_verdict(_result("full_train", [{**row, "official_s": float("nan")}]))
    assert "no verdict" in other
    two = _result("full_train", [{**row, "median_s": 43.0}, row])
    assert page.full_train_verdict(two, row=1).endswith("**met**.")


def test_a_process_wide_peak_column_is_not_shown_per_row():
    """ru_maxrss is the peak of the process that measured every row: one value repeated is
    left out of the shown table (the per-row peak is peak_anon)."""
    results = page.load()
    table = results["predict"].table
    if "ru_maxrss_mib" in table and table["ru_maxrss_mib"].dropna().nunique() < 3:
        assert "ru_maxrss_mib" not in page.shown(results["predict"]).columns
    assert "peak_anon_mib" in page.shown(results["predict"]).columns
