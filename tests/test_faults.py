"""Fault injection: SIGKILL and resume, interrupted checkpoint writes, concurrent runs, re-runs,
unwritable run stores, and determinism across processes (issue 8, "Faults" and "Determinism").

Everything runs on CPU in the ``tiny`` profile with a short schedule (STEPS steps) on one
pre-generated synthetic benchmark. The module-scoped ``store`` fixture starts three
``smdnets.engine.experiments.run`` processes AT ONCE: two on the same run store (A: one must train,
the other wait and reuse) and one on a fresh store (B: the same seed must give exactly the same
metrics in another process). While they run it keeps reading ``metrics.json`` and ``per_image.csv``
to catch half-written files.

Wall-clock times live in timings.json, apart from the results, so metrics.json and
per_image.csv of identical runs compare equal as they are.

Every process runs with one thread (OMP_NUM_THREADS=1, see ``env``). Notes on the
environment: the tests run as root, where ``chmod`` does not stop writes, so an
unwritable store is made with a regular file in place of a folder, ``/proc`` (no new entries)
and ``/sys`` (EPERM even for root; skipped where it is writable).
"""

from __future__ import annotations

import csv
import errno
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from smdnets.engine import checkpoint as ck
from smdnets.engine import experiments

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PRESET = "psm-bimodal-dda10"
STEPS, CKPT_EVERY = 24, 3
#: Seed of the random kill steps; set SMDNETS_FAULT_SEED to replay a failure.
SEED = int(os.environ.get("SMDNETS_FAULT_SEED", random.randrange(1_000_000)))

RUN_SCRIPT = """
import json, sys
from smdnets.engine import experiments
r = experiments.run(sys.argv[1], "tiny", overrides=json.loads(sys.argv[2]), runs_dir=sys.argv[3],
                    progress=False)
print(json.dumps({"dir": str(r.dir)}))
"""


def env() -> dict:
    e = {k: v for k, v in os.environ.items() if k not in ("SMDNETS_RUNS", "SMDNETS_DATA")}
    e["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    # One thread per process: with 2 shared cores, 2-thread processes running side by side
    # (or beside other jobs) oversubscribe and train 20x slower. Every process of this module
    # uses the same setting, so results stay comparable bit for bit.
    e.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return e


@pytest.fixture
def one_thread():
    """torch.set_num_threads(1) in this process for the test (restored after)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> str:
    """The tiny synthetic benchmark, generated once (before any concurrent process starts)."""
    from smdnets.data import create_dataset

    root = tmp_path_factory.mktemp("data") / "synthetic-tiny"
    for split in ("train", "test"):
        create_dataset("synthetic", root, split, profile="tiny")
    return str(root)


def overrides(data_root: str) -> dict:
    return {"data.root": data_root, "optim.steps": STEPS, "optim.ckpt_every": CKPT_EVERY,
            "optim.log_every": 1, "optim.milestones": [16]}  # fmt: skip


def run_proc(store: Path, data_root: str) -> subprocess.Popen:
    args = [PRESET, json.dumps(overrides(data_root)), str(store)]
    return subprocess.Popen([sys.executable, "-c", RUN_SCRIPT, *args], env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def train_proc(run_dir: Path, data_root: str, stderr) -> subprocess.Popen:
    sets = [f"{k}={','.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in overrides(data_root).items()]  # fmt: skip
    # `smdnets train` as a user types it: the store is the run's parent (same run-store key)
    cmd = [sys.executable, "-m", "smdnets", "train", "--preset", PRESET, "--profile", "tiny",
           "--runs-dir", str(run_dir.parent), "--no-eval", "--quiet", "--set", *sets]  # fmt: skip
    # stderr to a file, not a pipe: a full pipe would block the trainer and stall the test
    return subprocess.Popen(cmd, env=env(), stdout=subprocess.DEVNULL, stderr=stderr)


def config(data_root: str):
    return experiments.resolve(PRESET, "tiny", overrides(data_root))


def results(run_dir: Path) -> tuple[dict, pd.DataFrame]:
    """(metrics.json, per_image.csv) of a run: its results, without wall-clock times."""
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert not any("seconds" in d for d in metrics.values()), "timings belong in timings.json"
    rows = pd.read_csv(run_dir / "per_image.csv")
    assert "seconds" not in rows.columns
    return metrics, rows


def logged_steps(run_dir: Path) -> list[int]:
    path = run_dir / "train_log.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [int(r["step"]) for r in csv.DictReader(f) if r.get("time")]


def log_rows(run_dir: Path) -> list[tuple[int, float]]:
    with open(run_dir / "train_log.csv", newline="") as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = ck.load_checkpoint(a)["model"], ck.load_checkpoint(b)["model"]
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa), [
        k for k in wa if not torch.equal(wa[k], wb[k])
    ]


def n_test_images(data_root: str) -> int:
    cfg = config(data_root)
    from smdnets.engine.training_data import build_dataset

    return min(len(build_dataset(cfg, cfg.data.test_split, train=False)), cfg.eval.max_images)


@pytest.fixture(scope="module")
def store(tmp_path_factory, data_root):
    """Two processes on run store A and one on store B, started at once; half-written checks."""
    base = tmp_path_factory.mktemp("stores")
    a, b = base / "A", base / "B"
    t0 = time.perf_counter()
    procs = [run_proc(a, data_root), run_proc(a, data_root), run_proc(b, data_root)]
    n_images = n_test_images(data_root)
    torn, reads, seen = [], 0, {}
    while any(p.poll() is None for p in procs):
        for run_dir in [*a.glob("*-tiny-*"), *b.glob("*-tiny-*")]:
            ckpt = run_dir / "checkpoint.pt"
            try:  # every checkpoint the trainer publishes must load and verify at once
                stamp = ckpt.stat().st_mtime_ns
                if seen.get(ckpt) != stamp:
                    ck.load_checkpoint(ckpt)
                    seen[ckpt], reads = stamp, reads + 1
            except FileNotFoundError:
                pass
            except ck.CheckpointError as exc:
                torn.append(f"{run_dir.name}/checkpoint.pt: {exc}")
            try:
                text = (run_dir / "metrics.json").read_text()
            except FileNotFoundError:
                continue
            reads += 1
            try:
                json.loads(text)
                rows = pd.read_csv(run_dir / "per_image.csv")
                if len(rows) != n_images or rows.isna().any().any():
                    torn.append(f"{run_dir.name}/per_image.csv: {len(rows)} rows")
            except (ValueError, FileNotFoundError) as exc:
                torn.append(f"{run_dir.name}: {type(exc).__name__}: {exc}")
        time.sleep(0.005)
    outs = [p.communicate() for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    dirs = [Path(json.loads(out.strip().splitlines()[-1])["dir"]) for out, _ in outs]
    return {"dirs": dirs, "torn": torn, "reads": reads, "seconds": time.perf_counter() - t0,
            "n_images": n_images}  # fmt: skip


def test_two_processes_on_one_experiment_train_once_and_share_the_result(store):
    a1, a2, _ = store["dirs"]
    assert a1 == a2  # both got the same run
    # exactly one training: every step logged once, in order (two trainers would interleave
    # or repeat steps; the waiting one found the finished run and only read it)
    assert logged_steps(a1) == list(range(1, STEPS + 1))
    summary = json.loads((a1 / "summary.json").read_text())
    assert summary["finished"] and summary["step"] == STEPS
    metrics, rows = results(a1)
    # one evaluation, not two appended copies; tiny evaluates the first 4 test images
    assert list(metrics) == ["test/none/gt/first4"]
    assert len(rows) == store["n_images"] and rows["name"].is_unique
    assert not list(a1.glob(".*.tmp")), "temporary files left behind"


def test_run_directory_is_never_half_written(store):
    assert store["reads"] > 0  # checkpoints (and results) were read while the runs went on
    assert store["torn"] == []


def test_same_seed_same_metrics_across_processes(store):
    a, _, b = store["dirs"]
    assert a.parent != b.parent  # two stores, two independent trainings
    ma, ra = results(a)
    mb, rb = results(b)
    assert ma == mb  # exactly, not approximately
    pd.testing.assert_frame_equal(ra, rb, check_exact=True)
    assert log_rows(a) == log_rows(b)
    assert_same_weights(a / "checkpoint.pt", b / "checkpoint.pt")


def test_rerun_reuses_the_finished_run(store, data_root):
    run_dir = store["dirs"][0]
    files = ("checkpoint.pt", "metrics.json", "per_image.csv", "summary.json", "train_log.csv")
    stamps = {f: (run_dir / f).stat().st_mtime_ns for f in files}
    before = results(run_dir)
    again = experiments.run(PRESET, "tiny", overrides=overrides(data_root),
                            runs_dir=run_dir.parent, progress=False)  # fmt: skip
    assert again.dir == run_dir
    assert {f: (run_dir / f).stat().st_mtime_ns for f in files} == stamps  # nothing rewritten
    assert results(run_dir)[0] == before[0]


def test_evaluation_of_another_image_subset_is_not_served_from_the_cache(
    store, data_root, tmp_path
):
    import shutil

    run_dir = shutil.copytree(store["dirs"][0], tmp_path / "runs" / store["dirs"][0].name)
    first4 = results(run_dir)[0]["test/none/gt/first4"]
    subset = {**overrides(data_root), "eval.max_images": 2}
    again = experiments.run(PRESET, "tiny", overrides=subset, runs_dir=run_dir.parent,
                            progress=False)  # fmt: skip
    assert again.dir == run_dir  # same weights, no training
    metrics, rows = results(run_dir)
    assert set(metrics) == {"test/none/gt/first4", "test/none/gt/first2"}
    assert metrics["test/none/gt/first4"] == first4
    assert (rows["eval"] == "test/none/gt/first2").sum() == 2
    two = rows[rows["eval"] == "test/none/gt/first2"].drop(columns="eval")
    four = rows[rows["eval"] == "test/none/gt/first4"].drop(columns="eval").head(2)
    pd.testing.assert_frame_equal(two.reset_index(drop=True), four.reset_index(drop=True))


def test_random_sigkills_then_resume_match_an_uninterrupted_run(store, data_root, tmp_path):
    rng = random.Random(SEED)
    reference = store["dirs"][0]
    runs = tmp_path / "runs"
    run_dir = experiments.run_dir_for(config(data_root), runs)
    ckpt = run_dir / "checkpoint.pt"
    history, last_step = [], 0
    err_path = tmp_path / "train.stderr"
    errlog = open(err_path, "w")  # shared by every process, closed below
    for _ in range(3):  # several kills, each at a random step at least one checkpoint later
        lo = last_step + CKPT_EVERY + 1  # the checkpoint at last_step + CKPT_EVERY is written
        if lo > STEPS - 2:  # before the log row of step last_step + CKPT_EVERY + 1
            break
        target = rng.randint(lo, min(STEPS - 2, lo + 5))
        log = run_dir / "train_log.csv"
        old_log = log.stat().st_mtime_ns if log.is_file() else None
        proc = train_proc(run_dir, data_root, errlog)
        deadline = time.time() + 120
        while proc.poll() is None and time.time() < deadline:
            # rows of the killed run stay in the log until the resumed process truncates it
            fresh = log.is_file() and log.stat().st_mtime_ns != old_log
            steps = logged_steps(run_dir) if fresh else []
            if steps and steps[-1] >= target:
                break
            time.sleep(0.002)
        assert proc.poll() is None, (
            f"seed {SEED}: training ended before the kill at step {target}: "
            f"{err_path.read_text()[-2000:]}"
        )
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        step = ck.load_checkpoint(ckpt)["step"] if ckpt.is_file() else 0  # always loadable
        history.append((target, step))
        print(f"seed {SEED}: killed at logged step >= {target}, resumable from step {step}")
        assert last_step < step < STEPS, f"seed {SEED}: kills {history}"  # it went on
        last_step = step
    assert len(history) >= 2, f"seed {SEED}: only {history}"
    proc = train_proc(run_dir, data_root, errlog)  # the last resume runs to the end
    proc.wait(timeout=300)
    errlog.close()
    assert proc.returncode == 0, err_path.read_text()[-3000:]
    assert ck.load_checkpoint(ckpt)["step"] == STEPS
    assert log_rows(run_dir) == log_rows(reference), f"seed {SEED}: kills {history}"
    assert_same_weights(ckpt, reference / "checkpoint.pt")
    # the experiment API finds the finished training, evaluates only, and gets equal metrics
    stamp = ckpt.stat().st_mtime_ns
    proc = run_proc(runs, data_root)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    assert Path(json.loads(out.strip().splitlines()[-1])["dir"]) == run_dir
    assert ckpt.stat().st_mtime_ns == stamp  # no retraining
    metrics, rows = results(run_dir)
    ref_metrics, ref_rows = results(reference)
    assert metrics == ref_metrics, f"seed {SEED}: kills {history}"
    pd.testing.assert_frame_equal(rows, ref_rows, check_exact=True)


# ---------------------------------------------------------------------------------------------
# Interrupted checkpoint writes


def _half_writing_save(exc: BaseException):
    real = torch.save

    def save(obj, f, *args, **kwargs):
        import io

        buf = io.BytesIO()
        real(obj, buf, *args, **kwargs)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])  # half of the file, then fail
        f.flush()
        raise exc

    return save


@pytest.mark.parametrize(
    "exc", [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()],
    ids=["disk-full", "interrupt"],
)  # fmt: skip
def test_checkpoint_write_interrupted_mid_file_keeps_the_previous_one(tmp_path, monkeypatch, exc):
    path = tmp_path / "checkpoint.pt"
    ck.save_checkpoint(path, {"step": 1, "w": torch.arange(1000.0)})
    monkeypatch.setattr(torch, "save", _half_writing_save(exc))
    with pytest.raises(type(exc)) as info:
        ck.save_checkpoint(path, {"step": 2, "w": torch.zeros(1000)})
    if isinstance(exc, OSError):
        assert info.value.errno == errno.ENOSPC
        assert re.search(r"no space left on the device of .* while writing checkpoint\.pt "
                         r".*the previous version .* is unchanged", str(info.value))  # fmt: skip
    monkeypatch.undo()
    state = ck.load_checkpoint(path)
    assert state["step"] == 1 and torch.equal(state["w"], torch.arange(1000.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # temp file removed


KILL_SCRIPT = """
import sys, torch
from smdnets.engine.checkpoint import save_checkpoint
save_checkpoint(sys.argv[1], {"step": 1, "w": torch.arange(10.0)})
print("saved", flush=True)
save_checkpoint(sys.argv[1], {"step": 2, "w": torch.ones(48 * 2**20)})  # 192 MB
print("done", flush=True)
"""


def test_sigkill_during_a_large_checkpoint_write_keeps_the_previous_one(tmp_path):
    path = tmp_path / "checkpoint.pt"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(path)], env=env(),
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout.readline().strip() == "saved"
    partial, deadline = [], time.time() + 120
    while not partial and proc.poll() is None and time.time() < deadline:
        partial = [p for p in tmp_path.glob(".checkpoint.pt.*.tmp") if p.stat().st_size > 0]
    os.kill(proc.pid, signal.SIGKILL)
    rest = proc.communicate()[0]
    assert partial and "done" not in rest, "the write finished before the kill: use a bigger one"
    state = ck.load_checkpoint(path)  # the previous checkpoint, intact and verified
    assert state["step"] == 1 and torch.equal(state["w"], torch.arange(10.0))
    # the stale temporary file does not disturb the next save
    ck.save_checkpoint(path, {"step": 3})
    assert ck.load_checkpoint(path)["step"] == 3
    for stale in tmp_path.glob(".checkpoint.pt.*.tmp"):  # what a SIGKILL leaves: 192 MB
        stale.unlink()


def test_disk_full_during_training_names_the_problem_and_resumes(
    tmp_path, data_root, monkeypatch, one_thread
):
    from smdnets.engine.train import fit

    cfg = config(data_root)
    calls = []
    real = torch.save

    def failing_second_save(obj, f, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            return _half_writing_save(OSError(errno.ENOSPC, "No space left on device"))(obj, f)
        return real(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", failing_second_save)
    with pytest.raises(
        OSError, match=r"no space left on the device of .* while writing checkpoint\.pt"
    ):
        fit(cfg, tmp_path / "run", progress=False)
    monkeypatch.undo()
    assert ck.load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == CKPT_EVERY
    assert not list((tmp_path / "run").glob(".*.tmp"))
    summary = fit(cfg, tmp_path / "run", progress=False)
    assert summary["finished"] and logged_steps(tmp_path / "run") == list(range(1, STEPS + 1))


# ---------------------------------------------------------------------------------------------
# Unwritable run stores (tests run as root: chmod does not block writes, see module docstring)


def _sys_is_read_only() -> bool:
    try:
        os.mkdir("/sys/smdnets-probe")
    except OSError as exc:
        return exc.errno in (errno.EPERM, errno.EACCES, errno.EROFS)
    os.rmdir("/sys/smdnets-probe")
    return False


@pytest.mark.skipif(not _sys_is_read_only(), reason="/sys is writable here")
def test_unwritable_run_store_gives_a_clear_message(data_root):
    with pytest.raises(PermissionError, match=r"cannot write to the run store at /sys/runs/.*"
                       r"set --runs-dir or SMDNETS_RUNS to a writable directory"):  # fmt: skip
        experiments.run(PRESET, "tiny", overrides=overrides(data_root), runs_dir="/sys/runs",
                        progress=False)  # fmt: skip


@pytest.mark.skipif(not _sys_is_read_only(), reason="/sys is writable here")
def test_cli_unwritable_run_store_is_a_one_line_error(data_root, capsys):
    from smdnets.cli import main

    rc = main(["train", "--preset", PRESET, "--profile", "tiny", "--runs-dir", "/sys/runs",
               "--quiet", "--set", f"data.root={data_root}"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "cannot write to the run store at /sys/runs" in err


@pytest.mark.parametrize("where", ["file", "proc"])
def test_run_store_that_cannot_be_created_gives_a_clear_message(tmp_path, data_root, where):
    if where == "file":
        (tmp_path / "store").write_text("a file where the run store folder should be")
        runs_dir = tmp_path / "store" / "runs"
    else:
        runs_dir = Path("/proc/smdnets-runs")
    with pytest.raises(OSError, match=r"cannot write to the run store .*writable directory"):
        experiments.run(PRESET, "tiny", overrides=overrides(data_root), runs_dir=runs_dir,
                        progress=False)  # fmt: skip
