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


X86 = __import__("platform").machine().lower() in ("x86_64", "amd64")


@pytest.mark.skipif(not X86, reason="the pinned kernels are x86's")
def test_cpu_kernels_are_pinned_and_reproduce_an_avx2_machine(tmp_path):
    """conftest pins the kernels (pin_cpu_isa) before any test: the first logged loss of a
    ``cpu`` psm-original training, seed 1, is the one the AVX2-only machine of the committed
    plateau-1 search logged (book/results/cpu/recipe_search/plateau-1/curves.csv), to the last
    printed digit, here too (an AVX-512 machine without the pin: 23.728127098083)."""
    import pandas as pd

    from smdnets.engine.experiments import resolve, run_dir_for
    from smdnets.engine.runtime import PINNED_CPU_ISA
    from smdnets.paper.reference.result_files import reference_dir

    assert torch.backends.cpu.get_cpu_capability() == "AVX2"
    assert all(os.environ[k] == v for k, v in PINNED_CPU_ISA.items())
    curves = pd.read_csv(reference_dir("cpu") / "recipe_search" / "plateau-1" / "curves.csv")
    old = curves[(curves["candidate"] == "recipe 2") & (curves["preset"] == "psm-original")
                 & (curves["seed"] == 1)]["loss"].iloc[0]  # fmt: skip
    torch.set_num_threads(1)
    config = resolve("psm-original", "cpu", {"optim.seed": 1})
    run = run_dir_for(config, tmp_path)
    fit(config, run, max_steps=10, progress=False)
    assert pd.read_csv(run / "train_log.csv")["loss"].iloc[0] == old


@pytest.mark.skipif(not X86, reason="the pinned kernels are x86's")
def test_native_opts_out_of_the_pin_in_a_fresh_process():
    import subprocess
    import sys

    code = ("import os; from smdnets.engine.runtime import pin_cpu_isa; c = pin_cpu_isa(); "
            "print(c, os.environ.get('ONEDNN_MAX_CPU_ISA'))")  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k not in ("ONEDNN_MAX_CPU_ISA",
           "ATEN_CPU_CAPABILITY", "SMDNETS_CPU_ISA")}  # fmt: skip

    def run(**extra):
        out = subprocess.run([sys.executable, "-c", code], env={**env, **extra}, check=True,
                             capture_output=True, text=True)  # fmt: skip
        return out.stdout.split()

    assert run() == ["AVX2", "AVX2"]
    native, onednn = run(SMDNETS_CPU_ISA="native")
    assert onednn == "None" and native in ("AVX2", "AVX512", "DEFAULT", "ZVECTOR")
