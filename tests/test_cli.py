"""The ``smdnets`` command line as a user types it (issue 16): repeatable options accumulate,
a repeated ``--set`` key is an error, ``--version``, plain ``smdnets`` prints the help, and
``smdnets train`` says which run directory and overrides it uses and whether the run is cached.

Subprocess cases (``@pytest.mark.slow``) run ``python -m smdnets`` with ``PYTHONPATH`` at the
repository root; they train the tiny profile for a few steps without evaluation. The parser
cases run in-process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from smdnets import __version__
from smdnets.cli import CLIError, build_parser, parse_overrides

ROOT = Path(__file__).resolve().parents[1]
PRESET = "psm-bimodal-dda10"
STEPS = 3


def smdnets(*args, cwd: Path) -> subprocess.CompletedProcess:
    """Run ``python -m smdnets ARGS`` in ``cwd`` with the repository on ``PYTHONPATH``."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("SMDNETS_RUNS", "SMDNETS_DATA", "SMDNETS_PROFILE")}  # fmt: skip
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    env["OMP_NUM_THREADS"] = "1"  # 2 shared cores: one thread trains fastest beside other jobs
    return subprocess.run([sys.executable, "-m", "smdnets", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def train(store: Path, data: Path, *sets: str) -> subprocess.CompletedProcess:
    """``smdnets train`` of the tiny PRESET in ``store`` (no evaluation, no progress bars)."""
    return smdnets("train", "--preset", PRESET, "--profile", "tiny", "--runs-dir", store,
                   "--data-dir", data, "--no-eval", "--quiet", *sets, cwd=store.parent)  # fmt: skip


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """A first ``train`` with two ``--set`` options: (its process, the store, the data dir)."""
    base = tmp_path_factory.mktemp("cli")
    store, data = base / "runs", base / "data"
    proc = train(store, data, "--set", f"optim.steps={STEPS}", "--set", "optim.ckpt_every=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc, store, data


def the_run(store: Path) -> Path:
    (run_dir,) = store.iterdir()
    return run_dir


def test_the_postprocess_choices_are_the_predictor_registrys():
    from smdnets.engine.predictors import POSTPROCESS

    evaluate = build_parser()._subparsers._group_actions[0].choices["evaluate"]
    option = next(a for a in evaluate._actions if "--postprocess" in a.option_strings)
    assert tuple(option.choices) == POSTPROCESS


# ---------------------------------------------------------------------------------------------
# Repeatable options accumulate


@pytest.mark.slow
def test_repeated_set_options_all_apply(first):
    _, store, _ = first
    config = json.loads((the_run(store) / "config.json").read_text())
    assert config["optim"]["steps"] == STEPS  # the tiny profile's default is 20
    assert config["optim"]["ckpt_every"] == 1  # and 10
    summary = json.loads((the_run(store) / "summary.json").read_text())
    assert summary["step"] == STEPS and summary["finished"]


def test_set_forms_accumulate_in_order():
    args = build_parser().parse_args(
        ["train", "--preset", PRESET, "--set", "a.x=1", "b.y=2", "--set", "c.z=3"]
    )
    assert args.set == ["a.x=1", "b.y=2", "c.z=3"]
    assert parse_overrides(args.set) == {"a.x": "1", "b.y": "2", "c.z": "3"}


def test_set_without_a_value_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["train", "--preset", PRESET, "--set"])
    assert exc.value.code == 2
    assert "--set: expected at least one argument" in capsys.readouterr().err


@pytest.mark.slow
def test_repeated_set_key_is_an_error_naming_the_key(tmp_path):
    proc = train(tmp_path / "runs", tmp_path / "data",
                 "--set", "optim.steps=1500", "--set", "optim.steps=20")  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "smdnets train: error: --set optim.steps given twice (optim.steps=1500 and "
        "optim.steps=20); give each key once"
    ]
    assert proc.stdout == ""
    assert not (tmp_path / "runs").exists()  # nothing trained


def test_repeated_key_is_found_after_stripping_spaces():
    with pytest.raises(CLIError, match=r"--set optim.steps given twice \(optim.steps=3 and"):
        parse_overrides(["optim.steps=3", " optim.steps = 4"])


def test_set_item_without_equals_is_a_cli_error():
    with pytest.raises(CLIError, match=r"--set expects key=value .*got 'optim.steps'"):
        parse_overrides(["optim.steps"])


@pytest.mark.slow
def test_repeated_bench_only_options_all_apply(tmp_path):
    # Unknown names fail before any benchmark runs; the error lists every name given.
    proc = smdnets("bench", "--only", "nope1", "--only", "nope2", "nope3", "--out",
                   tmp_path / "bench", cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 1
    assert "unknown benchmark(s) ['nope1', 'nope2', 'nope3']; valid names are" in proc.stderr


def test_bench_only_accumulates():
    args = build_parser().parse_args(["bench", "--only", "a", "--only", "b", "c"])
    assert args.only == ["a", "b", "c"]


# ---------------------------------------------------------------------------------------------
# --version, plain smdnets


@pytest.mark.slow
def test_version_prints_the_package_version(tmp_path):
    proc = smdnets("--version", cwd=tmp_path)
    assert proc.returncode == 0
    assert proc.stdout == f"smdnets {__version__}\n"
    assert proc.stderr == ""


@pytest.mark.slow
def test_no_command_prints_the_help_and_exits_0(tmp_path):
    proc = smdnets(cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert proc.stdout.startswith("usage: smdnets ")
    for command in ("train", "evaluate", "predict", "bench"):
        assert any(line.split()[:1] == [command] for line in proc.stdout.splitlines()), command
    assert proc.stdout == smdnets("-h", cwd=tmp_path).stdout


# ---------------------------------------------------------------------------------------------
# smdnets train says what it does


@pytest.mark.slow
def test_train_prints_run_directory_and_overrides_before_training(first):
    proc, store, _ = first
    lines = proc.stdout.splitlines()
    assert lines[:3] == [
        f"run directory: {the_run(store)}",
        f"overrides: optim.steps={STEPS}, optim.ckpt_every=1",
        f"training {STEPS} steps",
    ]
    assert lines[-1] == f"run: {the_run(store)}"


@pytest.mark.slow
def test_train_of_a_stored_run_says_cached_and_how_to_retrain(first):
    _, store, data = first
    run_dir = the_run(store)
    stamp = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    proc = train(store, data, "--set", f"optim.steps={STEPS}", "optim.ckpt_every=2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[:2] == [f"run directory: {run_dir}",
                         f"overrides: optim.steps={STEPS}, optim.ckpt_every=2"]  # fmt: skip
    assert lines[2].startswith("cached run, not retrained")
    assert "use another store (--runs-dir DIR or SMDNETS_RUNS=DIR)" in lines[2]
    # ckpt_every is not part of the run key: the user is told the stored value and why
    assert lines[3].startswith("note: the stored run was trained with optim.ckpt_every=1; ")
    assert "not part of the run key" in lines[3]
    assert (run_dir / "checkpoint.pt").stat().st_mtime_ns == stamp  # not retrained
    assert json.loads((run_dir / "config.json").read_text())["optim"]["ckpt_every"] == 1


@pytest.mark.slow
def test_train_in_another_store_trains_afresh(first, tmp_path):
    _, _, data = first
    other = tmp_path / "other-runs"
    proc = train(other, data, "--set", f"optim.steps={STEPS}", "optim.ckpt_every=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.splitlines()[2] == f"training {STEPS} steps"
    assert json.loads((the_run(other) / "summary.json").read_text())["step"] == STEPS


@pytest.mark.slow
def test_train_of_an_unfinished_run_says_it_resumes(first, tmp_path, monkeypatch):
    from smdnets.engine.config import config_hash
    from smdnets.engine.experiments import resolve
    from smdnets.engine.train import fit

    _, _, data = first
    store = tmp_path / "runs"
    config = resolve(PRESET, "tiny", {"optim.steps": STEPS})
    run_dir = store / f"{PRESET}-tiny-{config_hash(config, scope='train')}"
    monkeypatch.setenv("SMDNETS_DATA", str(data))
    partial = fit(config, run_dir, progress=False, max_steps=1)  # an interrupted run
    assert partial["step"] == 1 and not partial["finished"]
    proc = train(store, data, "--set", f"optim.steps={STEPS}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.splitlines()[:3] == [
        f"run directory: {run_dir}",
        f"overrides: optim.steps={STEPS}",
        f"resuming the unfinished run ({STEPS} steps in all)",
    ]
    assert json.loads((run_dir / "summary.json").read_text())["step"] == STEPS


# ---------------------------------------------------------------------------------------------
# smdnets plan: the book build's trainings and evaluations as command lines


def test_plan_lists_every_prefetch_job_once_with_fine_tunings_after_their_parents(
    tmp_path, monkeypatch
):
    from smdnets.engine import experiments
    from smdnets.paper.reference.schedule import job_label, plan_commands, prefetch_jobs

    monkeypatch.setenv("SMDNETS_DATA", str(tmp_path / "data"))  # the prepared KITTI frames
    runs, quiet = (tmp_path / "runs").resolve(), lambda _: None
    lines = plan_commands(profile="tiny", seeds=(0, 1), runs_dir=runs, log=quiet)
    jobs = prefetch_jobs(profile="tiny", seeds=(0, 1), runs_dir=runs, log=quiet)
    labels = [label for line in lines for label in line["jobs"]]
    assert sorted(labels) == sorted(job_label(j) for j in jobs) and len(set(labels)) == len(jobs)
    assert all(d < i for i, line in enumerate(lines) for d in line["depends_on"])
    trains = [line for line in lines if line["command"].startswith("smdnets train ")]
    assert len(trains) == len({(t["run_dir"]) for t in trains})  # each run trained once
    assert lines[0]["command"] == (
        f"smdnets train --preset unet-disparity-random --profile tiny --set optim.seed=0 "
        f"--runs-dir {runs} --quiet"
    )
    fine_tunings = [line for line in lines if line["preset"].endswith("-kitti-ft")]
    assert len(fine_tunings) == 3 * 2
    for line in fine_tunings:
        (parent,) = [lines[i] for i in line["depends_on"]]
        assert parent["preset"] == line["preset"].removesuffix("-kitti-ft")
        assert parent["seed"] == line["seed"] and parent["command"].startswith("smdnets train ")
        assert f"--parent-runs-dir {runs} --no-eval --quiet" in line["command"]
    # a row evaluated otherwise than its preset's default: an evaluate line on the shared run
    bf = [line for line in lines if line["preset"] == "psm-original-bf" and line["seed"] == 1]
    run_dir = experiments.run_dir_for(
        experiments.resolve("psm-original", "tiny", {"optim.seed": 1}), runs
    )
    assert [line["command"] for line in bf] == [
        f"smdnets evaluate {run_dir} --split test --postprocess bf --resolution gt --quiet",
        f"smdnets evaluate {run_dir} --split ood --postprocess bf --resolution gt --quiet",
    ]


@pytest.mark.slow
def test_plan_prints_the_commands_and_its_first_line_runs(tmp_path):
    import shlex

    runs, data = tmp_path / "runs", tmp_path / "data"
    proc = smdnets("plan", "--profile", "tiny", "--seeds", "0", "--runs-dir", runs,
                   "--data-dir", data, "--json", cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = json.loads(proc.stdout)
    assert {tuple(sorted(line)) for line in lines} == {
        ("command", "depends_on", "jobs", "preset", "run_dir", "seed")
    }
    text = smdnets("plan", "--profile", "tiny", "--seeds", "0", "--runs-dir", runs,
                   "--data-dir", data, cwd=tmp_path)  # fmt: skip
    assert text.stdout.splitlines() == [line["command"] for line in lines]
    first = shlex.split(lines[0]["command"])
    assert first[:2] == ["smdnets", "train"] and f"--data-dir {data}" in lines[0]["command"]
    proc = smdnets(*first[1:], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run_dir = Path(lines[0]["run_dir"])
    assert json.loads((run_dir / "summary.json").read_text())["finished"]
    assert list(json.loads((run_dir / "metrics.json").read_text())) == ["test/none/gt/first4"]


def test_train_config_reruns_a_stored_run_to_the_same_numbers(tmp_path, capsys):
    """smdnets train --config RUN/config.json trains that stored config again (same run key,
    same numbers in another store); --preset and --config exclude each other."""
    from smdnets.cli import main

    args = ["--set", "optim.steps=3", "--quiet"]
    assert main(["train", "--preset", "unet-bimodal-random", "--profile", "tiny", *args,
                 "--runs-dir", str(tmp_path / "a")]) == 0  # fmt: skip
    (first,) = (tmp_path / "a").iterdir()
    first_out = capsys.readouterr().out
    assert main(["train", "--config", str(first / "config.json"), "--quiet",
                 "--runs-dir", str(tmp_path / "b")]) == 0  # fmt: skip
    (again,) = (tmp_path / "b").iterdir()
    assert again.name == first.name
    assert json.loads((again / "metrics.json").read_text()) == json.loads(
        (first / "metrics.json").read_text())  # fmt: skip
    assert first_out.splitlines()[-1] == capsys.readouterr().out.splitlines()[-1]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--preset", "x", "--config", "y"])
    assert main(["train", "--config", str(tmp_path / "none.json")]) == 2


def test_a_closed_pipe_ends_the_command_without_a_traceback():
    # `smdnets reproduce --status | head -0`: the reader is gone before the first line
    child = subprocess.Popen([sys.executable, "-m", "smdnets", "reproduce", "--status"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    child.stdout.close()
    stderr = child.stderr.read().decode()
    assert child.wait(timeout=120) == 141  # 128 + SIGPIPE, as a shell reports it
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr, stderr
