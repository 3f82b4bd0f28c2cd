"""The documented CUDA settings (``smdnets.engine.runtime.configure_cuda``) and run-to-run
agreement.

CPU determinism (bit for bit, across processes and after kills) is tested in test_train.py and
test_faults.py. On CUDA the deterministic mode cannot be bitwise (grid_sample / trilinear
backward accumulate with atomic adds), so the GPU test states a tolerance instead.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from smdnets.bench.gpu_check import CUDA_LOSS_RTOL, CUDA_WEIGHT_RTOL
from smdnets.engine import checkpoint as ck
from smdnets.engine.config import get_preset, override
from smdnets.engine.runtime import DETERMINISTIC_ENV, configure_cuda
from smdnets.engine.train import fit

# Run-to-run tolerance of two deterministic-mode CUDA trainings (tiny profile, 30 steps):
# CUDA_WEIGHT_RTOL (relative L2 of all weights) and CUDA_LOSS_RTOL (final logged loss), shared
# with the GPU check (smdnets bench --gpu), which runs the same comparison.


@pytest.fixture
def restore_backends():
    saved = (
        torch.backends.cudnn.benchmark,
        torch.backends.cudnn.deterministic,
        torch.backends.cudnn.allow_tf32,
        torch.backends.cuda.matmul.allow_tf32,
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    yield
    cudnn = torch.backends.cudnn
    cudnn.benchmark, cudnn.deterministic, cudnn.allow_tf32 = saved[:3]
    torch.backends.cuda.matmul.allow_tf32 = saved[3]
    torch.use_deterministic_algorithms(saved[4], warn_only=saved[5])


def test_deterministic_mode_sets_every_documented_flag(restore_backends, monkeypatch):
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    configure_cuda(deterministic=True)
    assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == ":4096:8"
    assert not torch.backends.cudnn.benchmark and torch.backends.cudnn.deterministic
    assert not torch.backends.cudnn.allow_tf32 and not torch.backends.cuda.matmul.allow_tf32
    assert torch.are_deterministic_algorithms_enabled()
    assert torch.is_deterministic_algorithms_warn_only_enabled()


def test_default_mode_autotunes(restore_backends):
    configure_cuda(deterministic=False)
    assert torch.backends.cudnn.benchmark and not torch.backends.cudnn.deterministic


def test_environment_variable_name_is_documented():
    doc = (Path(__file__).resolve().parents[1] / "book" / "gpu.md").read_text()
    assert DETERMINISTIC_ENV == "SMDNETS_DETERMINISTIC" and DETERMINISTIC_ENV in doc


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_run_to_run(tmp_path, monkeypatch):
    monkeypatch.setenv(DETERMINISTIC_ENV, "1")
    cfg = override(
        get_preset("psm-bimodal-dda10", "tiny"),
        {"data.root": str(tmp_path / "data"), "optim.steps": 30, "optim.ckpt_every": 30},
    )
    summaries = [fit(cfg, tmp_path / f"run{i}", progress=False) for i in range(2)]
    assert summaries[0]["cudnn"]["deterministic"] and not summaries[0]["cudnn"]["benchmark"]
    a, b = (ck.load_checkpoint(tmp_path / f"run{i}" / "checkpoint.pt")["model"] for i in range(2))
    floats = [k for k in a if a[k].is_floating_point()]
    flat_a = torch.cat([a[k].double().flatten() for k in floats])
    flat_b = torch.cat([b[k].double().flatten() for k in floats])
    assert _relative(flat_a, flat_b) <= CUDA_WEIGHT_RTOL
    la, lb = (s["final_loss"] for s in summaries)
    assert abs(la - lb) <= CUDA_LOSS_RTOL * abs(lb)
