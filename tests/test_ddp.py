"""DistributedDataParallel on CPU: 2 gloo processes under torchrun vs one process, same batch."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from smdnets.engine import checkpoint as ck

ROOT = Path(__file__).resolve().parents[1]
PRESET = "psm-bimodal-dda10"  # has BatchNorm: checks the global-batch statistics across ranks


def _args(store, data_root):
    """``smdnets train`` as a user types it, the one training entry point (also under torchrun)."""
    return ["-m", "smdnets", "train", "--preset", PRESET, "--profile", "tiny", "--runs-dir",
            str(store), "--no-eval", "--quiet", "--set", f"data.root={data_root}",
            "optim.steps=4", "optim.batch_size=2", "optim.log_every=1", "optim.ckpt_every=2",
            "optim.milestones=3"]  # fmt: skip


def _run_dir(store) -> Path:
    (run_dir,) = [p for p in Path(store).iterdir() if p.is_dir()]
    return run_dir


def _log(store):
    with open(_run_dir(store) / "train_log.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_two_gloo_ranks_match_one_process(tmp_path):
    data_root = tmp_path / "synthetic-tiny"
    # One thread per process: the two ranks share the 2 cores, and results do not depend on it.
    pythonpath = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "PYTHONPATH": pythonpath, "OMP_NUM_THREADS": "1"}
    single = subprocess.run([sys.executable, *_args(tmp_path / "single", data_root)], env=env,
                            capture_output=True, text=True, timeout=900)  # fmt: skip
    assert single.returncode == 0, single.stderr[-3000:]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                "--nproc_per_node=2"]  # fmt: skip
    ddp = subprocess.run([*torchrun, *_args(tmp_path / "ddp", data_root)], env=env,
                         capture_output=True, text=True, timeout=900)  # fmt: skip
    assert ddp.returncode == 0, ddp.stderr[-3000:]

    a, b = _log(tmp_path / "single"), _log(tmp_path / "ddp")
    assert [r["step"] for r in b] == ["1", "2", "3", "4"]  # rank 0 alone wrote, once per step
    for ra, rb in zip(a, b, strict=True):
        assert float(rb["loss"]) == pytest.approx(float(ra["loss"]), rel=1e-3)
        assert float(rb["grad_norm"]) == pytest.approx(float(ra["grad_norm"]), rel=1e-2)
        assert rb["lr"] == ra["lr"]
    # the same training (train hash); on CPU two ranks add floats in another order than one
    # process, so the run is marked as not the reference's (numerics_tag "w2"): it is never
    # taken for a reference run (on CUDA, with no CPU reference, the key is the same)
    assert _run_dir(tmp_path / "ddp").name == _run_dir(tmp_path / "single").name + "-w2"
    wa = ck.load_checkpoint(_run_dir(tmp_path / "single") / "checkpoint.pt")
    wb = ck.load_checkpoint(_run_dir(tmp_path / "ddp") / "checkpoint.pt")
    assert wb["step"] == 4 and len(wb["rng"]) == 2  # one RNG state per rank
    # Adam moves entries whose gradient is ~0 by up to lr per step with a noise-decided sign,
    # so weights agree to a few lr (1e-4) while the losses agree to 1e-3 relative.
    for key, value in wa["model"].items():
        if value.is_floating_point():
            torch.testing.assert_close(wb["model"][key], value, rtol=1e-3, atol=5e-4, msg=key)
