"""`smdnets bench --gpu` on a machine without CUDA: one line, at once, status NO_CUDA_STATUS."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from smdnets.bench import gpu_check

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: the check runs")
def test_gpu_check_without_cuda_exits_at_once_with_one_line():
    proc = subprocess.run([sys.executable, "-m", "smdnets", "bench", "--gpu"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, check=False)  # fmt: skip
    assert proc.returncode == gpu_check.NO_CUDA_STATUS == 3
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nothing measured" in lines[0] and "CUDA" in lines[0], lines
    assert proc.stdout == ""
    assert gpu_check.no_cuda_reason() is not None


def test_gpu_check_documented_in_the_book():
    doc = " ".join((ROOT / "book" / "gpu.md").read_text().split())
    assert "smdnets bench --gpu" in doc and "has not been run on a GPU" in doc
