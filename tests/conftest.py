"""Shared pytest fixtures."""

import os
from pathlib import Path

import pytest
import torch

from smdnets.engine.runtime import pin_cpu_isa

# Before any test runs a tensor op: the CPU kernels and the thread count of the committed
# reference numbers (the tiny book's reference is compared to the last bit; a run on two
# threads gets another run key), on any x86 machine, under `make test` or a plain `pytest`.
pin_cpu_isa()
os.environ.setdefault("OMP_NUM_THREADS", "1")  # the CLI's child processes
torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

#: The real stereo samples shipped in the repository (see data_scripts/samples/SOURCES.md).
SAMPLES = Path(__file__).resolve().parents[1] / "data_scripts" / "samples"


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Root of the real stereo samples shipped in the repository (``data_scripts/samples``)."""
    assert SAMPLES.is_dir(), f"the shipped samples are missing: {SAMPLES} (a partial checkout?)"
    return SAMPLES


@pytest.fixture(scope="session")
def tiny_book(tmp_path_factory) -> Path:
    """The HTML folder of a tiny-profile build of the book (with -W), shared by the book and the
    browser tests: ``$SMDNETS_BOOK_HTML`` when it names a built book (e.g. ``_build/html`` after
    ``make book PROFILE=tiny``), else a fresh build in a temporary work folder (the run store
    stays shared through ``$SMDNETS_RUNS``)."""
    import os
    import subprocess
    import sys

    given = os.environ.get("SMDNETS_BOOK_HTML")
    if given:
        html = Path(given).resolve()
        assert (html / "book" / "intro.html").is_file(), f"$SMDNETS_BOOK_HTML={given}: no book"
        return html
    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "SMDNETS_PROFILE": "tiny"}
    env.setdefault("SMDNETS_RUNS", str(repo / "runs"))
    env.setdefault("SMDNETS_DATA", str(repo / "data"))
    work = tmp_path_factory.mktemp("book")
    cmd = [sys.executable, "-m", "smdnets.paper.book.build", "--profile", "tiny",
           "--workdir", str(work)]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3000)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return work / "_build" / "html"
