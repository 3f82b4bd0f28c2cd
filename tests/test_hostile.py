"""Hostile and unlucky input (issue 30): the project writes only where it owns the place, names
never escape their folders, outputs are whole or absent, a cached answer is never stale, the
store's checks have no hole, meaningless values are refused, and errors say what happened.

Each test asserts the message AND what is left on disk: nothing outside the temporary root
changed, no partial file remains. A full disk is a patched writer (the tests cannot mount a
tmpfs everywhere); a kill is a SIGKILL of a real process.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from smdnets.cli import main
from smdnets.data.synthetic import MARKER, generate_benchmark
from smdnets.engine import experiments

ROOT = Path(__file__).resolve().parents[1]


def snapshot(folder: Path) -> dict:
    """{relative path: (size, mtime_ns, first bytes)} of every file under a folder."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns,
                                         p.read_bytes()[:64])
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


def run_cli(argv, capsys) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# 1. Nothing outside the project's own folders


def test_a_foreign_data_root_is_refused_and_left_as_it_was(tmp_path):
    foreign = tmp_path / "etc"
    foreign.mkdir()
    (foreign / "manifest.json").write_text('{"mine": true}\n')
    (foreign / "hosts").write_text("127.0.0.1 localhost\n")
    before = snapshot(foreign)
    with pytest.raises(ValueError, match=r"refusing to write the synthetic benchmark into .*etc: "
                       "the folder is not empty and smdnets did not create it"):  # fmt: skip
        generate_benchmark(foreign, "tiny", progress=False, workers=1)
    assert snapshot(foreign) == before


def test_cli_train_into_a_foreign_data_root_creates_no_run(tmp_path, capsys):
    foreign = tmp_path / "conf"
    foreign.mkdir()
    (foreign / "a.conf").write_text("x = 1\n")
    before = snapshot(foreign)
    rc, err = run_cli(["train", "--preset", "unet-bimodal-random", "--profile", "tiny", "--set",
                       f"data.root={foreign}", "--runs-dir", tmp_path / "runs", "--quiet"],
                      capsys)  # fmt: skip
    assert rc == 1 and "refusing to write the synthetic benchmark" in err
    assert snapshot(foreign) == before


def test_an_empty_or_own_data_root_is_written(tmp_path):
    root = tmp_path / "new"
    generate_benchmark(root, "tiny", progress=False, workers=1, counts={"train": 1, "test": 1})
    assert (root / MARKER).is_file() and (root / "meta.json").is_file()
    assert MARKER not in json.loads((root / "manifest.json").read_text())["files"]
    # again, with more frames: its own folder, extended (frames are seeded per index)
    generate_benchmark(root, "tiny", progress=False, workers=1, counts={"train": 2, "test": 1})
    assert (root / "train" / "Image0" / "00001.png").is_file()


@pytest.mark.parametrize(
    "key, value, said",
    [
        ("preset", "../../../x", "preset '../../../x' is not a plain name"),
        ("preset", "/abs/x", "preset '/abs/x' is not a plain name"),
        ("profile", "../../x", "unknown profile '../../x'"),
        ("eval.split", "../../x", "eval.split '../../x' is not a plain name"),
        ("data.test_split", "a/b", "data.test_split 'a/b' is not a plain name"),
    ],
)
def test_names_that_become_paths_are_refused_before_anything_exists(
    tmp_path, capsys, key, value, said
):
    runs = tmp_path / "runs"
    rc, err = run_cli(["train", "--preset", "unet-bimodal-random", "--profile", "tiny", "--set",
                       f"{key}={value}", "--runs-dir", runs, "--quiet"], capsys)  # fmt: skip
    assert rc != 0 and said in err
    assert not runs.exists() and list(tmp_path.iterdir()) == []


def test_a_split_name_cannot_leave_the_dataset(tmp_path):
    from smdnets.data.unrealstereo4k import UnrealStereo4K, read_split_file

    root = tmp_path / "data"
    (root / "splits").mkdir(parents=True)
    with pytest.raises(ValueError, match="split '../../x' is not a plain name"):
        UnrealStereo4K(root, "../../x")
    (root / "splits" / "evil.txt").write_text("../passwd\n")
    with pytest.raises(ValueError, match="leaves the dataset folder"):
        read_split_file(root / "splits" / "evil.txt")


# ---------------------------------------------------------------------------------------------
# 3. Outputs are whole or absent


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    rng = np.random.default_rng(0)
    folder = tmp_path_factory.mktemp("pair")
    img = (rng.uniform(size=(48, 83, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(folder / "left.png"), img[:, :-3])
    cv2.imwrite(str(folder / "right.png"), img[:, 3:])
    return folder


def _predict(pair, out, *extra):
    return ["predict", pair / "left.png", pair / "right.png", "--scale", "2", "--out", out,
            *extra]  # fmt: skip


def test_predict_on_a_full_disk_writes_nothing_and_keeps_the_earlier_output(
    pair, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "out"
    assert run_cli(_predict(pair, out), capsys)[0] == 0
    before = snapshot(out)

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    rc, err = run_cli(_predict(pair, out, "--scale", "3"), capsys)
    assert rc == 1 and "no space left on the device of" in err and "is as it was" in err
    assert snapshot(out) == before  # the earlier output, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no partial folder left


def test_predict_interrupted_keeps_the_earlier_output_whole(pair, tmp_path, monkeypatch):
    from smdnets.engine import predict
    from smdnets.model import SMDNet

    out = tmp_path / "out"
    predict.predict_files(pair / "left.png", pair / "right.png", out_dir=out, scale=2)
    before = snapshot(out)

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(SMDNet, "predict", interrupted)
    with pytest.raises(KeyboardInterrupt):
        predict.predict_files(pair / "left.png", pair / "right.png", out_dir=out, scale=3)
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_predict_killed_leaves_the_earlier_output_and_the_next_run_cleans_up(pair, tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "smdnets", *map(str, _predict(pair, out))]
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    before = snapshot(out)
    slow = [sys.executable, "-m", "smdnets", *map(str, _predict(pair, out, "--scale", "12"))]
    proc = subprocess.Popen(slow, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(600):  # until it stages its output
        if list(tmp_path.glob(".out.partial-*")):
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert snapshot(out) == before  # never a mix of old and new files
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # the dead stage is gone


def test_predict_checks_every_option_before_any_work(pair, tmp_path, capsys):
    out = tmp_path / "out"
    rc, err = run_cli(_predict(pair, out, "--calib", tmp_path / "missing.txt"), capsys)
    assert rc != 0 and "missing.txt" in err
    rc, err = run_cli(_predict(pair, out, "--device", "cuda"), capsys)
    if not torch.cuda.is_available():
        assert rc == 1 and "CUDA is not available on this machine" in err
        assert "corrupt" not in err and "delete" not in err
    assert not out.exists()


def test_predict_refuses_a_folder_of_other_files(pair, tmp_path, capsys):
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("\\documentclass{article}\n")
    before = snapshot(home)
    rc, err = run_cli(_predict(pair, home), capsys)
    assert rc == 1 and "holds files smdnets predict did not write" in err
    assert snapshot(home) == before


# ---------------------------------------------------------------------------------------------
# 4. No stale answer


@pytest.mark.slow
def test_evaluate_on_other_data_is_a_cache_miss(tmp_path):
    counts = {"train": 4, "test": 2, "val": 0, "ood": 0}
    a, b = tmp_path / "a", tmp_path / "b"
    generate_benchmark(a, "tiny", seed=0, progress=False, workers=1, counts=counts)
    generate_benchmark(b, "tiny", seed=7, progress=False, workers=1, counts=counts)
    run = experiments.run("unet-bimodal-random", "tiny", runs_dir=tmp_path / "runs",
                          overrides={"data.root": str(a)}, evaluate=False,
                          progress=False)  # fmt: skip
    first = run.evaluate()
    other = experiments.Run(dir=run.dir, config=experiments.resolve(
        "unet-bimodal-random", "tiny", {"data.root": str(b)}))  # fmt: skip
    moved = other.evaluate()
    assert moved["EPE_avg"] != first["EPE_avg"]  # recomputed on the other data
    assert run.evaluate()["EPE_avg"] == first["EPE_avg"]  # and back


# ---------------------------------------------------------------------------------------------
# 6. Values that would silently change meaning


@pytest.mark.parametrize("key", ["sampling.threshold", "optim.lr", "data.input_scale",
                                 "optim.grad_clip", "model.scale_floor"])  # fmt: skip
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_floats_are_refused_and_nothing_is_created(tmp_path, capsys, key, value):
    runs = tmp_path / "runs"
    rc, err = run_cli(["train", "--preset", "psm-bimodal-dda10", "--profile", "tiny", "--set",
                       f"{key}={value}", "--runs-dir", runs, "--quiet"], capsys)  # fmt: skip
    assert rc != 0 and f"{key} must be finite" in err
    assert not runs.exists()


# ---------------------------------------------------------------------------------------------
# 7. Errors say what happened


def test_a_full_disk_during_a_checkpoint_write_says_no_space(tmp_path, monkeypatch):
    from smdnets import files
    from smdnets.engine.checkpoint import save_checkpoint

    def torch_on_a_full_disk(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64")

    monkeypatch.setattr(torch, "save", torch_on_a_full_disk)
    monkeypatch.setattr(files, "no_space_left", lambda folder, need=0: True)
    with pytest.raises(OSError, match=r"no space left on the device of .* while writing "
                       r"checkpoint\.pt \(RuntimeError: \[enforce fail"):  # fmt: skip
        save_checkpoint(tmp_path / "checkpoint.pt", {"step": 1})
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone


def test_an_unavailable_device_is_named_as_such():
    from smdnets.engine.runtime import check_device

    assert check_device("cpu").type == "cpu"
    with pytest.raises(ValueError, match="is not a device name"):
        check_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available on this machine"):
            check_device("cuda:0")
