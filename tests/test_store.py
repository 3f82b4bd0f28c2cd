"""The run store checks what it reads (issue 23): every kind of file corrupted on a real tiny run.

One tiny run (PRESET, STEPS steps, evaluated on the first 4 test pairs) is trained once per module;
each test corrupts a copy of it. A derived file that fails (metrics.json, per_image.csv,
summary.json, a size or checksum that does not match manifest.json) is recomputed with a
one-line warning naming it, to the same numbers; a primary file that fails (config.json,
checkpoint.pt) is an error naming the file and the fix; ``smdnets store verify`` prints one line
per problem and ``--repair`` deletes only derived files. A store without a manifest (written
before it existed) still loads.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import pandas as pd
import pytest
import torch

from smdnets.cli import main
from smdnets.engine import experiments
from smdnets.engine.store import StoreError, StoreWarning

PRESET = "psm-bimodal-dda10"
STEPS = 3
KEY = "test/none/gt/first4"  # the tiny profile evaluates the first 4 test pairs


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """(run directory, overrides) of a finished, evaluated tiny run; never modified."""
    from smdnets.data import create_dataset

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("store")
    root = base / "data" / "synthetic-tiny"
    for split in ("train", "test"):
        create_dataset("synthetic", root, split, profile="tiny")
    overrides = {"data.root": str(root), "optim.steps": STEPS}
    run = experiments.run(PRESET, "tiny", overrides=overrides, runs_dir=base / "runs",
                          progress=False)  # fmt: skip
    torch.set_num_threads(before)
    return run.dir, overrides


@pytest.fixture
def copy(pristine, tmp_path):
    """A copy of the pristine run in a store of its own: (run directory, overrides)."""
    src, overrides = pristine
    return Path(shutil.copytree(src, tmp_path / "runs" / src.name)), overrides


def rerun(run_dir: Path, overrides: dict) -> experiments.Run:
    """``experiments.run`` of the run in ``run_dir``'s store (cached: trains nothing)."""
    return experiments.run(PRESET, "tiny", overrides=overrides, runs_dir=run_dir.parent,
                           progress=False)  # fmt: skip


def store_warnings(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, StoreWarning)]


def truncate(path: Path, keep: int | None = None) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2 if keep is None else keep])


def results(run_dir: Path) -> tuple[dict, pd.DataFrame]:
    return json.loads((run_dir / "metrics.json").read_text()), pd.read_csv(
        run_dir / "per_image.csv"
    )


# ---------------------------------------------------------------------------------------------
# The manifest


def test_a_finished_run_has_a_manifest_of_every_file_it_wrote(pristine):
    run_dir, _ = pristine
    files = json.loads((run_dir / "manifest.json").read_text())["files"]
    assert sorted(files) == sorted(["checkpoint.pt", "config.json", "env.json", "metrics.json",
                                    "per_image.csv", "summary.json", "timings.json",
                                    "train_log.csv"])  # fmt: skip
    for name, entry in files.items():
        assert entry["size"] == (run_dir / name).stat().st_size, name
        assert len(entry["sha256"]) == 64


def test_a_rerun_rewrites_no_file_not_even_the_manifest(copy):
    run_dir, overrides = copy
    files = sorted(p for p in run_dir.iterdir() if p.name != ".lock")  # the lock is opened "w"
    stamps = [p.stat().st_mtime_ns for p in files]
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        rerun(run_dir, overrides)
    assert store_warnings(record) == []
    assert sorted(p for p in run_dir.iterdir() if p.name != ".lock") == files
    assert [p.stat().st_mtime_ns for p in files] == stamps


# ---------------------------------------------------------------------------------------------
# Derived files: a cache miss, recomputed to the same numbers, with a warning naming the file


def test_truncated_metrics_json_is_recomputed_with_a_warning(copy, pristine):
    run_dir, overrides = copy
    truncate(run_dir / "metrics.json", keep=40)
    with pytest.warns(StoreWarning) as record:
        again = rerun(run_dir, overrides)
    (message,) = store_warnings(record)
    assert message.startswith(f"run store: {run_dir / 'metrics.json'} is unreadable (JSONDecode")
    assert message.endswith("treated as a cache miss, its evaluations are recomputed")
    assert again.metrics == results(pristine[0])[0]  # the same numbers, exactly
    assert results(run_dir)[0] == results(pristine[0])[0]


def test_cli_train_with_truncated_metrics_json_warns_on_one_line_and_exits_0(copy, capsys):
    run_dir, overrides = copy
    truncate(run_dir / "metrics.json", keep=40)
    sets = [f"{k}={v}" for k, v in overrides.items()]
    code = main(["train", "--preset", PRESET, "--profile", "tiny", "--runs-dir",
                 str(run_dir.parent), "--quiet", "--set", *sets])  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 0, err
    (line,) = [x for x in err.splitlines() if "warning" in x]
    assert line.startswith(f"smdnets train: warning: run store: {run_dir / 'metrics.json'} is ")
    assert f"{KEY}: " in out


def test_garbage_per_image_csv_is_no_longer_a_silent_empty_frame(copy, pristine):
    run_dir, overrides = copy
    (run_dir / "per_image.csv").write_text("garbage\n")
    run = experiments.Run(dir=run_dir, config=experiments.resolve(PRESET, "tiny", overrides))
    with pytest.warns(StoreWarning, match=r"per_image.csv is unreadable \(ValueError: no column "
                      r"eval, name \(columns: \['garbage'\]\)\)"):  # fmt: skip
        assert len(run.per_image_rows(KEY)) == 0
    with pytest.warns(StoreWarning, match="per_image.csv is unreadable .*recomputed"):
        summary = run.evaluate()
    assert summary == results(pristine[0])[0][KEY]
    expected = experiments.Run(dir=pristine[0], config=run.config).per_image_rows(KEY)
    assert len(expected) == 4
    pd.testing.assert_frame_equal(run.per_image_rows(KEY), expected, check_exact=True)


@pytest.mark.parametrize("damage", ["column", "row"])
def test_per_image_csv_with_missing_columns_or_rows_is_recomputed(copy, pristine, damage):
    run_dir, overrides = copy
    rows = pd.read_csv(run_dir / "per_image.csv")
    rows = rows.drop(columns="SEE3_avg") if damage == "column" else rows.iloc[:3]
    rows.to_csv(run_dir / "per_image.csv", index=False)
    # the column/row check alone: the manifest vouches for the damaged file
    from smdnets.engine.store import write_manifest

    write_manifest(run_dir, ["per_image.csv"])
    said = f"lacks the columns SEE3_avg of evaluation {KEY}" if damage == "column" else (
        f"holds 3 of the 4 rows of evaluation {KEY}")  # fmt: skip
    with pytest.warns(StoreWarning) as record:
        again = rerun(run_dir, overrides)
    (message,) = store_warnings(record)
    assert message == (f"run store: {run_dir / 'per_image.csv'} {said}; treated as a cache miss, "
                       "recomputed")  # fmt: skip
    assert again.metrics == results(pristine[0])[0]
    pd.testing.assert_frame_equal(results(run_dir)[1], results(pristine[0])[1], check_exact=True)


def test_a_derived_file_that_parses_but_differs_from_the_manifest_is_recomputed(copy, pristine):
    run_dir, overrides = copy
    metrics = json.loads((run_dir / "metrics.json").read_text())
    metrics[KEY]["EPE_avg"] = 0.5  # a plausible, valid, wrong number
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    size = (run_dir / "metrics.json").stat().st_size
    listed = json.loads((run_dir / "manifest.json").read_text())["files"]["metrics.json"]["size"]
    assert size != listed
    with pytest.warns(StoreWarning) as record:
        again = rerun(run_dir, overrides)
    assert store_warnings(record) == [
        f"run store: {run_dir / 'metrics.json'} has {size} bytes, manifest.json says {listed} "
        "(changed or truncated after it was written); treated as a cache miss, its evaluations "
        "are recomputed"
    ]
    assert again.metrics[KEY]["EPE_avg"] == results(pristine[0])[0][KEY]["EPE_avg"] != 0.5


def test_truncated_summary_json_is_rebuilt_from_the_checkpoint_without_training(copy):
    run_dir, overrides = copy
    checkpoint = (run_dir / "checkpoint.pt").read_bytes()
    log = (run_dir / "train_log.csv").read_text()
    truncate(run_dir / "summary.json")
    with pytest.warns(StoreWarning, match=r"summary.json is unreadable .*; deleted, rebuilt from "
                      "checkpoint.pt"):  # fmt: skip
        rerun(run_dir, overrides)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["finished"] and summary["step"] == STEPS
    assert (run_dir / "checkpoint.pt").read_bytes() == checkpoint  # not retrained
    assert (run_dir / "train_log.csv").read_text() == log


# ---------------------------------------------------------------------------------------------
# Primary files: an error naming the file and the fix


FIX = "it is a primary file of the run, which nothing can recompute: restore it from a copy, or "


def test_truncated_checkpoint_is_an_error_naming_the_file_and_the_fix(copy):
    run_dir, overrides = copy
    truncate(run_dir / "checkpoint.pt")
    with pytest.raises(StoreError) as err:
        rerun(run_dir, overrides)
    assert str(err.value) == (
        f"run store: {run_dir / 'checkpoint.pt'} is unreadable (BadZipFile: File is not a zip "
        f"file); {FIX}delete the run directory {run_dir} to retrain"
    )


def test_checkpoint_of_another_size_than_the_manifest_says_is_an_error(copy):
    run_dir, overrides = copy
    size = (run_dir / "checkpoint.pt").stat().st_size
    with open(run_dir / "checkpoint.pt", "ab") as f:
        f.write(b"\0" * 100)  # the archive still opens: only the manifest tells
    with pytest.raises(StoreError) as err:
        rerun(run_dir, overrides)
    assert str(err.value) == (
        f"run store: {run_dir / 'checkpoint.pt'} has {size + 100} bytes, manifest.json says "
        f"{size} (changed or truncated after it was written); {FIX}delete the run directory "
        f"{run_dir} to retrain"
    )


def test_truncated_checkpoint_without_a_manifest_is_found_by_its_archive(copy):
    run_dir, overrides = copy
    (run_dir / "manifest.json").unlink()
    truncate(run_dir / "checkpoint.pt")
    with pytest.raises(StoreError, match=r"checkpoint.pt is unreadable \(BadZipFile: .*\); " + FIX):
        rerun(run_dir, overrides)


def test_cli_evaluate_with_broken_config_json_names_the_file_and_the_fix(copy, capsys):
    run_dir, _ = copy
    (run_dir / "config.json").write_text('{"model": {"backbone": "psm",')
    assert main(["evaluate", str(run_dir), "--quiet"]) == 1
    _, err = capsys.readouterr()
    assert err.splitlines() == [
        f"smdnets evaluate: error: run store: {run_dir / 'config.json'} is unreadable "
        "(JSONDecodeError: Expecting property name enclosed in double quotes: line 1 column 30 "
        f"(char 29)); {FIX}delete the run directory {run_dir} to retrain"
    ]


# ---------------------------------------------------------------------------------------------
# A store written before the manifest existed


def test_a_store_without_manifest_recomputes_its_results_and_gets_one(copy, pristine):
    """Without a manifest nothing vouches for the results: they are recomputed from the
    checkpoint (a changed number is not served), and the run gets a manifest again."""
    run_dir, overrides = copy
    (run_dir / "manifest.json").unlink()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    metrics[KEY]["EPE_avg"] = 0.5  # a plausible, valid, wrong number
    (run_dir / "metrics.json").write_text(json.dumps(metrics))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        again = rerun(run_dir, overrides)
    said = store_warnings(record)
    assert said and all("not recorded in manifest.json" in m for m in said)
    assert again.metrics == results(pristine[0])[0]
    files = json.loads((run_dir / "manifest.json").read_text())["files"]
    assert sorted(files) == ["checkpoint.pt", "config.json", "env.json", "metrics.json",
                             "per_image.csv", "summary.json", "timings.json",
                             "train_log.csv"]  # fmt: skip
    assert main(["store", "verify", str(run_dir.parent)]) == 0


def test_store_verify_calls_a_run_without_manifest_unverified_and_repair_blesses_nothing(
    copy, pristine, capsys
):
    run_dir, overrides = copy
    (run_dir / "manifest.json").unlink()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    metrics[KEY]["EPE_avg"] = 0.5
    (run_dir / "metrics.json").write_text(json.dumps(metrics))
    assert main(["store", "verify", str(run_dir.parent)]) == 1
    out = capsys.readouterr().out
    assert "manifest.json is missing: the run is unverified" in out
    assert "metrics.json is not recorded in manifest.json" in out
    assert main(["store", "verify", "--repair", str(run_dir.parent)]) == 0
    assert not (run_dir / "metrics.json").exists()  # deleted, not blessed
    files = json.loads((run_dir / "manifest.json").read_text())["files"]
    assert sorted(files) == ["checkpoint.pt", "config.json", "env.json", "train_log.csv"]
    assert rerun(run_dir, overrides).metrics == results(pristine[0])[0]


# ---------------------------------------------------------------------------------------------
# smdnets store verify [--repair]


def test_store_verify_of_a_good_store_prints_one_line_and_exits_0(pristine, capsys):
    run_dir, _ = pristine
    assert main(["store", "verify", str(run_dir.parent)]) == 0
    assert capsys.readouterr().out == f"checked 1 run(s) in {run_dir.parent}: no problems\n"


def test_store_verify_lists_each_problem_and_repair_deletes_only_derived_files(
    copy, pristine, capsys
):
    run_dir, overrides = copy
    name, store = run_dir.name, run_dir.parent
    truncate(run_dir / "metrics.json", keep=40)
    (run_dir / "timings.json").write_text("[1, 2]\n")
    (run_dir / "config.json").write_text("{")
    assert main(["store", "verify", str(store)]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        f"primary: {name}/config.json is unreadable (JSONDecodeError: Expecting property name "
        "enclosed in double quotes: line 1 column 2 (char 1)); restore the file from a copy, or "
        "delete the run directory to retrain",
        f"derived: {name}/metrics.json is unreadable (JSONDecodeError: Unterminated string "
        "starting at: line 3 column 5 (char 33)); a cache miss, recomputed on next use "
        "(--repair deletes it)",
        f"derived: {name}/timings.json is unreadable (ValueError: a JSON list, not an object); "
        "a cache miss, recomputed on next use (--repair deletes it)",
        f"checked 1 run(s) in {store}: 3 problem(s), 0 repaired",
    ]
    assert main(["store", "verify", "--repair", str(store)]) == 1  # config.json is left
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].endswith("; deleted: recomputed on next use")
    assert lines[-1] == f"checked 1 run(s) in {store}: 3 problem(s), 2 repaired"
    assert (run_dir / "config.json").read_text() == "{"  # a primary file is never deleted
    assert not any(
        (run_dir / n).exists() for n in ("metrics.json", "per_image.csv", "timings.json")
    )
    shutil.copy2(pristine[0] / "config.json", run_dir / "config.json")  # the fix it names
    assert main(["store", "verify", str(store)]) == 0
    assert capsys.readouterr().out == f"checked 1 run(s) in {store}: no problems\n"
    assert rerun(run_dir, overrides).metrics == results(pristine[0])[0]  # recomputed


def test_store_verify_finds_a_size_mismatch_and_a_run_key_mismatch(copy, capsys):
    run_dir, _ = copy
    with open(run_dir / "train_log.csv", "a") as f:
        f.write(f"{STEPS + 1},0.5,0.001,1.0,9.0\n")  # parses, but not what training wrote
    config = json.loads((run_dir / "config.json").read_text())
    config["optim"]["lr"] *= 2
    (run_dir / "config.json").write_text(json.dumps(config))
    assert main(["store", "verify", str(run_dir.parent)]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"primary: {run_dir.name}/config.json has ")
    assert "manifest.json says" in lines[0]
    assert lines[1].startswith(f"record: {run_dir.name}/train_log.csv has ")
    assert lines[1].endswith("restore the file from a copy (only retraining remakes it)")
    (run_dir / "manifest.json").unlink()  # without checksums: the run key still tells
    assert main(["store", "verify", str(run_dir.parent)]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert "manifest.json is missing: the run is unverified" in lines[0]
    line = next(x for x in lines if x.startswith("primary: "))
    assert line.startswith(f"primary: {run_dir.name}/config.json trains run key ")
    assert line.endswith(f"the directory's is {run_dir.name[-10:]}; restore the file from a copy, "
                         "or delete the run directory to retrain")  # fmt: skip
