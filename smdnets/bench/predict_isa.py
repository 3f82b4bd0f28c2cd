"""``smdnets predict`` in float32 and bfloat16, on AVX2-pinned and on the machine's own kernels.

The commands that train or evaluate pin PyTorch's x86 CPU kernels to AVX2
(:func:`smdnets.engine.runtime.pin_cpu_isa`) so that their numbers agree bit for bit across
machines; ``predict`` keeps the machine's own kernels unless ``SMDNETS_CPU_ISA=avx2``. This
benchmark measures what that choice costs a user: the real command line, ``python -m smdnets
predict LEFT RIGHT --scale S --precision P``, on a shipped KITTI 2015 pair, each run in a fresh
child process (the kernels are chosen once per process, at its first tensor operation) with one
thread, for the four combinations of precision (``float32`` / ``bfloat16``) and kernels
(``avx2`` / ``native``). The four are run interleaved, round after round, so a burst of load
from another process hits all of them; the table gives the median and the range of the child's
wall time (Python start, imports, loading the shipped model, the prediction and writing its
files: what a user waits for) and the CPU capability each child's PyTorch used.

On a CPU with native bfloat16 (AMX / AVX512-BF16) the pin makes the opt-in fast path slow,
because the AVX2 kernels emulate bfloat16; on an AVX2-only CPU both columns run the same
kernels. Nothing here asserts a timing. Part of ``smdnets bench`` (runner:
:mod:`smdnets.bench.runner`).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from smdnets.engine.runtime import CPU_ISA_ENV

__all__ = [
    "COMBINATIONS",
    "bench_predict_isa",
    "kitti_sample_pair",
    "predict_command",
]

#: (precision, kernels) in the order they run within one round.
COMBINATIONS = (
    ("float32", "avx2"),
    ("float32", "native"),
    ("bfloat16", "avx2"),
    ("bfloat16", "native"),
)

_PROBE = (
    "import os, smdnets.engine.runtime as r\n"
    "if os.environ.get(r.CPU_ISA_ENV) == 'avx2': r.pin_cpu_isa()\n"
    "import torch; torch.zeros(8).sum()\n"
    "from smdnets.precision import native_bf16\n"
    "print(torch.backends.cpu.get_cpu_capability(), native_bf16())\n"
)


def kitti_sample_pair(name: str = "000000_10") -> tuple[Path, Path]:
    """The left / right images of a KITTI 2015 training pair shipped in ``data_scripts/samples``.

    Raises:
        FileNotFoundError: outside a source checkout (the samples are not in the wheel).
    """
    root = Path(__file__).resolve().parents[2] / "data_scripts" / "samples" / "kitti2015"
    left = root / "training" / "image_2" / f"{name}.png"
    right = root / "training" / "image_3" / f"{name}.png"
    if not left.is_file() or not right.is_file():
        raise FileNotFoundError(
            f"KITTI sample {name} not found under {root}: the predict_isa benchmark reads the "
            "samples of a source checkout (git clone the repository and run it there)"
        )
    return left, right


def predict_command(left: Path, right: Path, out: Path, *, scale: float, precision: str) -> list:
    """The ``smdnets predict`` command line a child runs (npy output only: no PNG encoding)."""
    return [
        sys.executable,
        "-m",
        "smdnets",
        "predict",
        str(left),
        str(right),
        "--out",
        str(out),
        "--scale",
        f"{scale:g}",
        "--precision",
        precision,
        "--format",
        "",
        "--quiet",
    ]


def _child_env(kernels: str, threads: int) -> dict[str, str]:
    """The environment of one child: its kernels and threads, nothing inherited that pins."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("ONEDNN_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY", "DNNL_MAX_CPU_ISA")
    }
    env[CPU_ISA_ENV] = kernels
    for key in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[key] = str(threads)
    return env


def _capability(kernels: str, threads: int) -> tuple[str, bool]:
    """The CPU capability a child with these kernels uses, and whether bfloat16 is native."""
    out = subprocess.run(
        [sys.executable, "-c", _PROBE],
        env=_child_env(kernels, threads),
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return out[0], out[1] == "True"


def _smoke_pair(left: Path, right: Path, folder: Path) -> tuple[Path, Path]:
    """Quarter-size copies of the pair (tests only: the command path, not its speed)."""
    from PIL import Image

    copies = []
    for path, side in ((left, "left"), (right, "right")):
        image = Image.open(path)
        copy = folder / f"{side}.png"
        image.resize((image.width // 4, image.height // 4), Image.BILINEAR).save(copy)
        copies.append(copy)
    return copies[0], copies[1]


def _run_once(cmd: list, env: dict) -> float:
    start = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr.strip()}")
    return seconds


def bench_predict_isa(ctx):
    """Wall time of ``smdnets predict`` per (precision, kernels), children interleaved."""
    rounds = ctx.pick(5, 3, 1)
    scale = ctx.pick(2.0, 1.0, 1.0)
    threads = 1
    left, right = kitti_sample_pair()
    pair = left.stem + (" (quarter size: smoke run)" if ctx.smoke else "")
    capabilities = {k: _capability(k, threads) for k in ("avx2", "native")}
    seconds: dict[tuple[str, str], list[float]] = {c: [] for c in COMBINATIONS}
    with tempfile.TemporaryDirectory(prefix="smdnets-predict-isa-") as tmp:
        if ctx.smoke:
            left, right = _smoke_pair(left, right, Path(tmp))
        for r in range(rounds):
            for precision, kernels in COMBINATIONS:
                out = Path(tmp) / f"{precision}-{kernels}-{r}"
                cmd = predict_command(left, right, out, scale=scale, precision=precision)
                seconds[(precision, kernels)].append(_run_once(cmd, _child_env(kernels, threads)))
    rows = []
    for precision, kernels in COMBINATIONS:
        times = seconds[(precision, kernels)]
        median = statistics.median(times)
        pinned = statistics.median(seconds[(precision, "avx2")])
        rows.append(
            {
                "precision": precision,
                "kernels": kernels,
                "cpu_capability": capabilities[kernels][0],
                "median_s": median,
                "min_s": min(times),
                "max_s": max(times),
                "runs": len(times),
                "speedup_vs_avx2": pinned / median,
            }
        )
    native_bf16 = capabilities["native"][1]
    notes = [
        f"python -m smdnets predict {pair} (KITTI 2015 training pair shipped in "
        f"data_scripts/samples) --scale {scale:g} --precision P, the shipped cpu-profile model, "
        f"one child process per run ({threads} thread), {rounds} round(s) of the four "
        "combinations interleaved; seconds = the child's wall time (start, imports, model "
        "load, prediction, npy output).",
        f"kernels avx2 = SMDNETS_CPU_ISA=avx2 (the pin of the training commands), native = "
        f"SMDNETS_CPU_ISA=native; PyTorch capability avx2 -> {capabilities['avx2'][0]}, native "
        f"-> {capabilities['native'][0]}; native bfloat16 on this CPU (AMX / AVX512-BF16): "
        f"{native_bf16}.",
        "speedup_vs_avx2 = median(avx2) / median(this row) at the same precision.",
    ]
    return pd.DataFrame(rows), notes
