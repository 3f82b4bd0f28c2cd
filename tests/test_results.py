"""Reference results (smdnets.paper.reference.result_files): the files' round trip, the comparison
line, the magnitude reading, and the committed cpu reference's schema."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from smdnets.paper.book import status_data
from smdnets.paper.reference import rebuilds, result_files
from smdnets.paper.stats import verdicts
from smdnets.paper.stats.verdicts import Check, magnitude
from smdnets.paper.tables.claims import Claim

REPO = Path(__file__).resolve().parents[1]


def _frame():
    return pd.DataFrame(
        [
            {"preset": "psm-bimodal-dda10", "variant": "dda rho=10", "mode": "binocular",
             "backbone": "psm", "metric": m, "seed_values": [v, v * 1.1], "seeds": [0, 1],
             "eval_keys": ["test/none/gt"] * 2}
            for m, v in (("EPE_avg", 1.0 / 3.0), ("SEE3_avg", 2.0 / 7.0))
        ]
    )  # fmt: skip


def test_rows_round_trip_exactly_and_compare_identical(tmp_path):
    rows = result_files.rows_records({"table2": _frame(), "table7": "no Middlebury data"})
    assert list(rows.columns) == result_files.ROW_COLUMNS and len(rows) == 4
    result_files._write_csv(tmp_path / "rows.csv", rows)
    back = pd.read_csv(tmp_path / "rows.csv")
    assert (back["value"].to_numpy() == rows["value"].to_numpy()).all()  # to the last bit
    same = result_files.compare_rows(back, back.copy())
    assert (same["identical"], same["total"], len(same["differ"])) == (4, 4, 0)
    line = result_files.comparison_line(same, {"commit": "0123456789abcdef"})
    assert line == "**4 of 4 numbers identical** to the reference build of `0123456789`."


def test_compare_lists_what_moved_and_by_how_much():
    rows = result_files.rows_records({"table2": _frame()})
    moved = rows.copy()
    moved.loc[0, "value"] *= 1.01
    moved = moved.drop(index=3)
    out = result_files.compare_rows(moved, rows)
    assert (out["identical"], out["total"], out["missing"], out["new"]) == (2, 4, 1, 0)
    assert out["differ"]["relative"].iloc[0] == pytest.approx(0.01)
    line = result_files.comparison_line(out, {"commit": "abc"})
    assert line.startswith("**2 of 4 numbers identical**")
    assert (
        "1 differ (largest relative difference 1 %" in line
        and "1 reference numbers missing" in line
    )
    assert "No committed reference" in result_files.comparison_line(None, {})


def test_magnitude_reads_the_interval_against_the_paper_effect():
    assert magnitude(-0.2, -0.1, -0.3) == verdicts.SMALLER
    assert magnitude(-0.4, -0.1, -0.3) == verdicts.CONTAINS
    assert magnitude(-0.5, -0.35, -0.3) == verdicts.LARGER
    assert magnitude(0.01, 0.05, 0.1) == verdicts.SMALLER  # positive paper effect
    assert magnitude(-0.1, 0.1, 0.0) == magnitude(-0.1, 0.1, float("nan")) == verdicts.NO_PAPER


def test_checks_records_carry_verdict_sizes_and_magnitude():
    check = verdicts.compare(np.array([[0.8, 0.7], [0.75, 0.72]]), np.ones((2, 2)), "x vs y")
    claim = Claim("table2.dda", "DDA", (check,))
    frame = result_files.checks_records([claim], paper={("table2.dda", "x vs y"): -0.5})
    r = frame.iloc[0]
    assert list(frame.columns) == result_files.CHECK_COLUMNS
    assert (r.claim, r.check_id, r.n_seeds, r.n_images) == (3, "table2.dda", 2, 2)
    assert r.magnitude == magnitude(check.lo, check.hi, -0.5)
    assert r.var_seed == pytest.approx(check.var_seed) and not r.added


def test_publish_copies_with_provenance_and_skips_without_results(tmp_path):
    runs, root = tmp_path / "runs", tmp_path / "repo"
    assert result_files.publish("cpu", runs_dir=runs, root=root) is None
    claim = Claim("table2.dda", "DDA", (Check("x", "held", -0.2, -0.3, -0.1, n_seeds=2,
                                              n_images=40),))  # fmt: skip
    result_files.write_store_results({"table2": _frame()}, [claim], profile="cpu", runs_dir=runs)
    first = {"start": "s0", "end": "e0", "wall_s": 10.0, "make_wall_s": 12.0,
             "phases_s": {"notebooks": 3.0}, "environment": {"git_sha": "aaa"}}  # fmt: skip
    history = [first, {"start": "s1", "end": "e1", "environment": {"git_sha": "bbb"}}]
    out = result_files.publish("cpu", runs_dir=runs, history=history, root=root)
    prov = json.loads((out / "provenance.json").read_text())
    assert out == root / "book" / "results" / "cpu"
    assert (prov["commit"], prov["trained_at_commit"], prov["wall_s"]) == ("bbb", "aaa", 12.0)
    assert (prov["start"], prov["end"], prov["seeds"], prov["numbers"]) == ("s0", "e1", [0, 1], 4)
    assert prov["test_pairs"] == {"table2.dda": 40}
    assert sorted(p.name for p in out.iterdir()) == ["checks.csv", "provenance.json", "rows.csv"]


def _references() -> list[Path]:
    root = REPO / "book" / "results"
    return sorted(p for p in root.iterdir() if (p / "rows.csv").is_file()) if root.is_dir() else []


def test_the_committed_references_have_the_schema_and_known_check_ids():
    refs = _references()
    assert [p.name for p in refs if p.name == "tiny"], "book/results/tiny/ is not committed"
    for ref in refs:
        rows, prov = result_files.read_reference(ref)
        assert list(rows.columns) == result_files.ROW_COLUMNS and len(rows) == prov["numbers"]
        checks = pd.read_csv(ref / "checks.csv")
        assert list(checks.columns) == result_files.CHECK_COLUMNS
        assert set(checks["check_id"]) <= set(status_data.CLAIM_NUMBER)
        assert set(checks["verdict"]) <= {"held", "not held", "inconclusive", "missing"}
        assert set(checks["magnitude"]) <= set(verdicts.MAGNITUDES)
        # the paper's own comparisons keep their labels (a check renamed is a check lost)
        paper = status_data.paper_effects()
        own = checks[~checks["added"].astype(bool) & checks["check_id"].str.startswith("table")]
        assert set(zip(own["check_id"], own["label"])) <= set(paper)
        for key in ("commit", "start", "end", "wall_s", "phases_s", "machine", "torch", "seeds"):
            assert prov.get(key) is not None, f"{ref}/provenance.json lacks {key}"


@pytest.mark.slow
def test_a_fresh_tiny_book_build_reproduces_the_committed_numbers(tiny_book):
    """The tiny book built by this test run (a fresh store in CI) against book/results/tiny/."""
    built = tiny_book.parents[1] / "book" / "results" / "tiny" / "rows.csv"
    assert built.is_file(), f"the tiny book build wrote no results ({built})"
    reference, prov = result_files.read_reference(REPO / "book" / "results" / "tiny")
    out = result_files.compare_rows(pd.read_csv(built), reference)
    line = result_files.comparison_line(out, prov)
    assert out["identical"] == out["total"] and not out["new"], (
        f"{line}\nA change moved these numbers: rebuild with `make book PROFILE=tiny` and commit "
        "book/results/tiny/ with the change."
    )


def test_publish_leaves_an_identical_reference_untouched(tmp_path):
    runs, root = tmp_path / "runs", tmp_path / "repo"
    claim = Claim("table2.dda", "DDA", (Check("x", "held", -0.2, -0.3, -0.1, n_seeds=2,
                                              n_images=40),))  # fmt: skip
    result_files.write_store_results({"table2": _frame()}, [claim], profile="cpu", runs_dir=runs)
    out = result_files.publish("cpu", runs_dir=runs, history=[{"start": "first"}], root=root)
    result_files.publish("cpu", runs_dir=runs, history=[{"start": "second"}], root=root)
    assert json.loads((out / "provenance.json").read_text())["start"] == "first"


def test_evaluation_keys_are_portable_across_clones():
    # the dataset-options hash covers the data root's absolute path: another clone, another hash
    assert (
        result_files.portable_key("kitti2015:val:9846e0b7/none/gt/first4")
        == "kitti2015:val/none/gt/first4"
    )
    assert (
        result_files.portable_key("middlebury:trainingQ:b8cda9b3/sm/gt")
        == "middlebury:trainingQ/sm/gt"
    )
    assert result_files.portable_key("test/none/gt") == "test/none/gt"
    frame = _frame().assign(eval_keys=[["kitti2015:val:0123abcd/none/gt"] * 2] * 2)
    assert set(result_files.rows_records({"table5": frame})["evaluation_key"]) == {
        "kitti2015:val/none/gt"
    }


def test_rebuild_refuses_unknown_presets_and_a_missing_reference(tmp_path):
    with pytest.raises(ValueError, match="unknown \\['psm-nope'\\].*valid presets"):
        rebuilds.rebuild(["psm-nope"], profile="tiny", seeds=[0], runs_dir=tmp_path)
    with pytest.raises(ValueError, match="seeds \\[\\]"):
        rebuilds.rebuild(["psm-bimodal-dda10"], profile="tiny", seeds=[], runs_dir=tmp_path)
    assert rebuilds.rebuild_lines("cpu", root=tmp_path) == []


def test_rebuild_lines_read_the_committed_records(tmp_path):
    folder = tmp_path / "book" / "results" / "cpu" / "rebuilds"
    folder.mkdir(parents=True)
    (folder / "clone-2.json").write_text(json.dumps({
        "commit": "0123456789abcdef", "presets": ["a", "b"], "seeds": [0], "wall_s": 61.2,
        "where": "a second clone", "line": "**4 of 4 numbers identical** to x.",
    }))  # fmt: skip
    assert rebuilds.rebuild_lines("cpu", root=tmp_path) == [
        "Rebuild `clone-2` (commit `0123456789`, a second clone, seeds [0], a, b; 61 s): "
        "**4 of 4 numbers identical** to x."
    ]


def test_compare_build_records_a_full_build_elsewhere(tmp_path):
    """A finished build's run store compared with the committed tiny reference: identical when
    its rows.csv is; one moved number is named; the record is listed as a full build."""
    ref = result_files.reference_dir("tiny")
    runs = tmp_path / "runs"
    store = result_files.store_dir("tiny", runs)
    store.mkdir(parents=True)
    for name in ("rows.csv", "checks.csv"):
        (store / name).write_bytes((ref / name).read_bytes())
    history = [
        {
            "make_wall_s": 3600.0,
            "phases_s": {"notebooks": 60.0},
            "workers": 2,
            "start": "s",
            "end": "e",
            "cpu_count": 2,
            "environment": {"git_sha": "fedcba9876543210", "cpu_capability": "AVX2"},
        }
    ]
    (runs / "book_build-tiny.json").write_text(json.dumps({"history": history}))  # fmt: skip
    rec = rebuilds.compare_build("tiny", runs)
    n = len(pd.read_csv(ref / "rows.csv"))
    assert (rec["kind"], rec["identical"], rec["total"], rec["differ"]) == ("build", n, n, [])
    assert rec["checks_identical"] and rec["wall_s"] == 3600.0
    assert rec["machine"]["cpu_capability"] == "AVX2" and rec["commit"] == "fedcba9876543210"
    rows = pd.read_csv(store / "rows.csv")
    rows.loc[0, "value"] = rows.loc[0, "value"] * 2 + 1
    rows.to_csv(store / "rows.csv", index=False)
    moved = rebuilds.compare_build("tiny", runs)
    assert (moved["identical"], len(moved["differ"])) == (n - 1, 1)
    assert not moved["checks_identical"] and f"{n - 1} of {n} numbers identical" in moved["line"]
    folder = tmp_path / "book" / "results" / "tiny" / "rebuilds"
    folder.mkdir(parents=True)
    (folder / "full.json").write_text(json.dumps({**rec, "where": "another machine"}))
    (line,) = rebuilds.rebuild_lines("tiny", root=tmp_path)
    n_presets = len(rec["presets"])
    assert line.startswith(
        "Full build `full` (commit `fedcba9876`, another machine, seeds [0], "
        f"every row ({n_presets} presets); 60 min from make to HTML)"
    )
    # a build that stopped before its record: the trainings' env.json say where it ran
    (runs / "book_build-tiny.json").unlink()
    (runs / "a-run").mkdir()
    (runs / "a-run" / "env.json").write_text(json.dumps({"git_sha": "abc", "cpu_capability": "X"}))
    bare = rebuilds.compare_build("tiny", runs)
    assert (bare["commit"], bare["machine"]["cpu_capability"], bare["wall_s"]) == ("abc", "X", None)
    # a build whose HTML step failed saved no record of its times: the line says so
    (folder / "full.json").write_text(json.dumps({**rec, "wall_s": None, "where": "x"}))
    assert "every row" in rebuilds.rebuild_lines("tiny", root=tmp_path)[0]
    assert "; wall time not recorded)" in rebuilds.rebuild_lines("tiny", root=tmp_path)[0]
    with pytest.raises(FileNotFoundError, match="no finished full build.*run make book there"):
        rebuilds.compare_build("tiny", tmp_path / "empty")


@pytest.mark.slow
def test_a_rebuild_from_scratch_reproduces_the_committed_tiny_numbers(tmp_path):
    """One row retrained in an empty store gives the committed tiny numbers to the last bit."""
    rows, out = rebuilds.rebuild(["unet-bimodal-random"], profile="tiny", seeds=[0],
                                runs_dir=tmp_path / "runs")  # fmt: skip
    assert set(rows["preset"]) == {"unet-bimodal-random"} and set(rows["table"]) == {"table1"}
    assert out["total"] == len(rows) > 0 and not out["new"] and not out["missing"]
    assert out["identical"] == out["total"], result_files.comparison_line(out, {})
    assert rebuilds.main(["rebuild", "--profile", "tiny", "--preset", "unet-bimodal-random",
                         "--runs", str(tmp_path / "runs"), "--out",
                         str(tmp_path / "r.json")]) == 0  # fmt: skip
    rec = json.loads((tmp_path / "r.json").read_text())
    assert (rec["identical"], rec["total"], rec["differ"]) == (out["total"], out["total"], [])


def test_every_committed_rebuild_record_is_listed_and_reproduced_its_numbers():
    """The records of book/results/<profile>/rebuilds/ (subset rebuilds and full builds
    elsewhere) each give one status-page line, and each found every number identical."""
    for profile in ("tiny", "cpu"):
        folder = result_files.reference_dir(profile) / "rebuilds"
        paths = sorted(folder.glob("*.json")) if folder.is_dir() else []
        lines = rebuilds.rebuild_lines(profile)
        assert len(lines) == len(paths)
        for path, line in zip(paths, lines, strict=True):
            rec = json.loads(path.read_text())
            assert rec["identical"] == rec["total"] > 0 and rec["differ"] == [], path.name
            assert f"`{path.stem}`" in line and rec["line"] in line


def test_the_plan_names_run_as_written(tmp_path):
    """``python -m smdnets.paper.rebuilds compare`` (the reproduction plan's spelling) is the
    same command as ``smdnets.paper.reference.rebuilds``: it compares a build's store and exits
    1 when a number moved; ``smdnets.paper.sizing`` holds the same objects as its module."""
    import subprocess
    import sys

    from smdnets.paper import sizing as named
    from smdnets.paper.stats import sizing

    assert named.__all__ == sizing.__all__
    assert all(getattr(named, n) is getattr(sizing, n) for n in sizing.__all__)
    ref = result_files.reference_dir("tiny")
    runs = tmp_path / "runs"
    store = result_files.store_dir("tiny", runs)
    store.mkdir(parents=True)
    rows = pd.read_csv(ref / "rows.csv")
    rows.loc[0, "value"] = rows.loc[0, "value"] + 1.0
    rows.to_csv(store / "rows.csv", index=False)
    (store / "checks.csv").write_bytes((ref / "checks.csv").read_bytes())
    (runs / "book_build-tiny.json").write_text(json.dumps({"history": []}))
    out = tmp_path / "record.json"
    cmd = [sys.executable, "-m", "smdnets.paper.rebuilds", "compare", "--profile", "tiny"]
    done = subprocess.run(
        [*cmd, "--runs", str(runs), "--out", str(out)], capture_output=True, text=True
    )
    n = len(rows)
    assert done.returncode == 1, done.stderr
    assert f"{n - 1} of {n} numbers identical" in done.stdout
    assert json.loads(out.read_text())["identical"] == n - 1
