"""The repository stands alone: nothing reads or cites a folder beside it, and the package works
as an installed wheel, away from the source tree."""

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
CHECKED = ("smdnets", "notebooks", "book", "tests", "data_scripts")
TEXT_SUFFIXES = {".py", ".ipynb", ".md", ".yml", ".yaml", ".toml", ".txt", ".cfg", ".json"}

# Built by concatenation so that this file does not match itself.
_WORD = "sha" + "red"
SIBLING = re.compile(rf"\.\./{_WORD}|{_WORD}/realdata|['\"]{_WORD}['\"]")
PARENTS = re.compile(r"parents\[(\d+)\]")


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", *CHECKED],
        cwd=REPO, capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    return [REPO / f for f in out if Path(f).suffix in TEXT_SUFFIXES and (REPO / f).is_file()]


def test_nothing_names_a_folder_beside_the_repository():
    found = []
    for path in _tracked_text_files():
        text = path.read_text(errors="ignore")
        rel = path.relative_to(REPO)
        for match in SIBLING.finditer(text):
            found.append(f"{rel}: {match.group(0)}")
        # Path(__file__).parents[k] of a file d folders deep leaves the repository when k > d
        depth = len(rel.parts) - 1
        for match in PARENTS.finditer(text):
            if path.suffix == ".py" and int(match.group(1)) > depth:
                found.append(f"{rel}: {match.group(0)} walks out of the repository")
    assert found == []


def test_samples_are_shipped_with_their_sources():
    samples = REPO / "data_scripts" / "samples"
    files = [p for p in samples.rglob("*") if p.is_file() and p.name != "SOURCES.md"]
    listed = (samples / "SOURCES.md").read_text()
    assert files, "no shipped samples"
    for f in files:
        assert f"| {f.relative_to(samples).as_posix()} |" in listed, f"{f} not in SOURCES.md"
    total = sum(f.stat().st_size for f in files)
    assert total <= 30 * 2**20, f"samples take {total / 2**20:.1f} MiB (budget 30)"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of this checkout, built from a copy (a build writes build/ beside the sources)."""
    source = tmp_path_factory.mktemp("source")
    files = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=REPO, capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    for name in files:
        if name.startswith("data_scripts/samples/") or not (REPO / name).is_file():
            continue  # the samples are not package data
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, source / name)
    out = tmp_path_factory.mktemp("wheel")
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-v",
           "-w", str(out), str(source)]  # fmt: skip
    done = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=out)
    # -v shows the backend's warnings: none may be about this project's own metadata (e.g.
    # setuptools' "`project.license` as a TOML table is deprecated ... By 2027-Feb-18")
    log = (done.stdout + done.stderr).splitlines()
    about_us = ("setuptools/config", "project.", "pyproject")
    ours = [line for line in log if "Warning" in line and any(s in line for s in about_us)]
    assert not ours, "the build warns about pyproject.toml:\n" + "\n".join(ours)
    (found,) = out.glob("smdnets-*.whl")
    return found


@pytest.mark.slow
def test_wheel_holds_the_package_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for data in ("smdnets/resources/reported.csv",
                 "smdnets/resources/weights/psm-bimodal-dda10-cpu.pt",
                 "smdnets/resources/weights/psm-bimodal-dda10-cpu.json",
                 "smdnets/resources/splits/kitti2015_train.txt",
                 "smdnets/resources/splits/kitti2015_val.txt"):  # fmt: skip
        assert data in names, f"{data} is not in {wheel.name}"
    assert not any(n.startswith(("tests/", "notebooks/", "data_scripts/")) for n in names)


def _readme_snippet() -> str:
    text = (REPO / "README.md").read_text()
    return re.search(r"```python\n(.*?)```", text, re.S).group(1)


@pytest.mark.slow
def test_installed_wheel_works_outside_the_source_tree(wheel, tmp_path):
    """The wheel unpacked into a folder of its own, run from another folder: the README's
    snippet, ``predict`` with the shipped weights and a tiny ``train`` into ``./runs``."""
    import cv2

    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(site), str(wheel)], check=True, capture_output=True)  # fmt: skip
    work = tmp_path / "work"
    work.mkdir()
    # only the unpacked wheel on the path: the checkout's editable install must not answer
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    for key in ("SMDNETS_RUNS", "SMDNETS_DATA", "SMDNETS_PROFILE", "SMDNETS_DATA_ROOT"):
        env.pop(key, None)

    def python(*args, **kw):
        done = subprocess.run([sys.executable, *args], cwd=work, env=env, capture_output=True,
                              text=True, timeout=900, **kw)  # fmt: skip
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        return done.stdout

    where = python("-c", "import smdnets, smdnets.paper.book.repository as r; "
                   "print(smdnets.__file__); print(r.source_root())")  # fmt: skip
    assert where.splitlines() == [str(site / "smdnets" / "__init__.py"), "None"]
    python("-c", _readme_snippet() + "\nassert maps['disparity'].shape[-2:] == (256, 512)\n")

    rng = np.random.default_rng(0)
    texture = (rng.random((96, 160, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(work / "left.png"), texture[:, 8:136])
    cv2.imwrite(str(work / "right.png"), texture[:, 0:128])  # an 8 px disparity
    python("-m", "smdnets", "predict", "left.png", "right.png", "--scale", "2", "--out", "out/")
    assert sorted(p.name for p in (work / "out").iterdir())
    from smdnets.data.io import read_pfm

    disp = read_pfm(work / "out" / "disparity.pfm")
    assert disp.shape == (192, 256) and np.isfinite(disp).all()

    python("-m", "smdnets", "train", "--preset", "psm-bimodal-dda10", "--profile", "tiny",
           "--quiet")  # fmt: skip
    (run,) = (work / "runs").glob("psm-bimodal-dda10-tiny-*")
    assert json.loads((run / "config.json").read_text())["profile"] == "tiny"
    assert (run / "metrics.json").is_file() and (work / "data").is_dir()

    err = subprocess.run([sys.executable, "-m", "smdnets.paper.book.build", "--profile", "tiny"],
                         cwd=work, env=env, capture_output=True, text=True)  # fmt: skip
    assert err.returncode != 0 and "needs the smdnets source repository" in err.stderr
