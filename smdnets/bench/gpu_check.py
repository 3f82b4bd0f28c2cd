"""``smdnets bench --gpu``: a ready check of the GPU figures, one table in <= 8 minutes on one H100.

It measures, on the first CUDA device:

1. paper-profile training iterations/s with AMP (bf16) on generated UnrealStereo4K-size data
   (``psm-bimodal-dda10`` in the ``paper`` profile: full-width PSMNet, max_disp 256, head
   (1024, 512, 256, 128), batch 4, 384x512 input crops with 1536x2048 GT, N = 50,000 DDA
   points; random images and a piecewise-planar GT generated on the device, no files read);
2. 4K prediction: ``SMDNet.predict`` (disparity + entropy into memory-mapped files) of a
   540x960 input (UnrealStereo4K at the paper's input scale 1/4) at x1, x4 (3840x2160) and x16,
   time and peak GPU memory (``torch.cuda.max_memory_allocated``);
3. the CUDA run-to-run tolerance of ``tests/test_determinism.py``: two deterministic-mode
   trainings (tiny profile, 30 steps) agree within :data:`CUDA_WEIGHT_RTOL` (weights) and
   :data:`CUDA_LOSS_RTOL` (final loss).

Without CUDA it prints one line saying why and returns :data:`NO_CUDA_STATUS` at once (no model
is built). Nothing here asserts a timing.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

__all__ = [
    "CUDA_LOSS_RTOL",
    "CUDA_WEIGHT_RTOL",
    "GPU_CHUNK_BYTES",
    "NO_CUDA_STATUS",
    "main",
    "no_cuda_reason",
    "predict_4k",
    "run_to_run",
    "train_rate",
]

#: Exit status of ``smdnets bench --gpu`` on a machine without CUDA (nothing was measured).
NO_CUDA_STATUS = 3
#: Run-to-run tolerance of two deterministic-mode CUDA trainings (tiny profile, 30 steps):
#: relative L2 difference of all weights, and of the final logged loss.
CUDA_WEIGHT_RTOL = 1e-3
CUDA_LOSS_RTOL = 1e-3
#: Activation budget per head call on the GPU (bytes): 1 GiB is ~82,000 paper-head points.
GPU_CHUNK_BYTES = 2**30


def no_cuda_reason() -> str | None:
    """None when a CUDA device is usable, else the one-line reason why not."""
    import torch

    if torch.version.cuda is None:
        return f"torch {torch.__version__} is built without CUDA"
    if not torch.cuda.is_available():
        return f"torch {torch.__version__} (CUDA {torch.version.cuda}) sees no CUDA device"
    return None


def _sync() -> None:
    import torch

    torch.cuda.synchronize()


def train_rate(steps: int, warmup: int) -> dict:
    """Paper-profile training it/s with bf16 autocast (head in fp32) on generated data.

    Args:
        steps: timed iterations; warmup: untimed iterations before them.

    Returns:
        dict with ``it_per_s``, ``s_per_it``, ``batch``, ``crop``, ``points``, ``loss``.
    """
    import torch

    from smdnets.engine.builders import build_model
    from smdnets.engine.config import get_preset
    from smdnets.engine.runtime import autocast_context, configure_cuda, fp32_head
    from smdnets.mixture import bimodal_log_prob
    from smdnets.sampling import dda_points

    configure_cuda(deterministic=False)
    cfg = get_preset("psm-bimodal-dda10", "paper")
    dev = torch.device("cuda")
    torch.manual_seed(0)
    model = build_model(cfg).to(dev).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr)
    autocast, dtype = autocast_context(dev, True)
    if dtype is not None:
        fp32_head(model)
    b, (h, w), f = cfg.optim.batch_size, cfg.data.crop, 4
    g = torch.Generator(device=dev).manual_seed(0)
    left = torch.rand(b, 3, h, w, device=dev, generator=g)
    right = torch.roll(left, -8, dims=-1)
    yy, xx = torch.meshgrid(
        torch.arange(h * f, device=dev), torch.arange(w * f, device=dev), indexing="ij"
    )
    disp = 20.0 + 0.02 * xx + 40.0 * ((xx // 256 + yy // 256) % 2)  # planes with jumps (px)
    valid = torch.ones_like(disp, dtype=torch.bool)

    def step():  # the bimodal NLL (Eq. 8) of the preset on N DDA points per pair
        pts = [dda_points(disp, cfg.sampling.n_points, rho=10, valid=valid) for _ in range(b)]
        coords = torch.stack([c for c, _ in pts]) / f
        values = torch.stack([v for _, v in pts])
        with autocast:
            params = model(left, right, coords)
        loss = -bimodal_log_prob(values, params).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    for _ in range(warmup):
        step()
    _sync()
    start = time.perf_counter()
    for _ in range(steps):
        loss = step()
    _sync()
    dt = time.perf_counter() - start
    return {
        "it_per_s": steps / dt,
        "s_per_it": dt / steps,
        "batch": b,
        "crop": f"{h}x{w}",
        "points": cfg.sampling.n_points,
        "loss": float(loss),
        "amp": str(dtype).replace("torch.", ""),
    }


def predict_4k(scales, repeats: int) -> list[dict]:
    """Time and peak GPU memory of ``SMDNet.predict`` from a 540x960 input at ``scales``."""
    import numpy as np
    import torch

    from smdnets.engine.builders import build_model
    from smdnets.engine.config import get_preset

    cfg = get_preset("psm-bimodal-dda10", "paper")
    dev = torch.device("cuda")
    torch.manual_seed(0)
    model = build_model(cfg).to(dev).eval()
    left = torch.rand(1, 3, 540, 960, device=dev)
    right = torch.roll(left, -8, dims=-1)
    model.predict(left, right, out_size=(8, 8), chunk_bytes=GPU_CHUNK_BYTES)
    rows = []
    with tempfile.TemporaryDirectory(prefix="smdnets-gpu-") as tmp:
        for s in scales:
            size = model.output_size((540, 960), None, float(s))
            mm = {
                k: np.lib.format.open_memmap(
                    Path(tmp) / f"{k}.npy", mode="w+", dtype=np.float32, shape=(1, *size)
                )
                for k in ("disparity", "entropy")
            }
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
            times = []
            for _ in range(repeats):
                _sync()
                start = time.perf_counter()
                model.predict(left, right, scale=float(s), outputs=mm, chunk_bytes=GPU_CHUNK_BYTES)
                _sync()
                times.append(time.perf_counter() - start)
            rows.append(
                {
                    "scale": s,
                    "out_size": f"{size[0]}x{size[1]}",
                    "median_s": statistics.median(times),
                    "peak_gib": torch.cuda.max_memory_allocated() / 2**30,
                }
            )
            del mm
    return rows


def run_to_run(folder: str | Path, steps: int = 30) -> dict:
    """Two deterministic-mode CUDA trainings (tiny profile): relative weight and loss differences.

    Args:
        folder: scratch folder (data and the two runs); steps: training steps per run.

    Returns:
        dict with ``weight_rel``, ``loss_rel``, ``deterministic`` (cuDNN flag of the runs) and
        ``held`` (both within :data:`CUDA_WEIGHT_RTOL` / :data:`CUDA_LOSS_RTOL`).
    """
    import os

    import torch

    from smdnets.engine import checkpoint as ck
    from smdnets.engine.config import get_preset, override
    from smdnets.engine.runtime import DETERMINISTIC_ENV
    from smdnets.engine.train import fit

    folder = Path(folder)
    old = os.environ.get(DETERMINISTIC_ENV)
    os.environ[DETERMINISTIC_ENV] = "1"
    try:
        cfg = override(
            get_preset("psm-bimodal-dda10", "tiny"),
            {"data.root": str(folder / "data"), "optim.steps": steps, "optim.ckpt_every": steps},
        )
        summaries = [fit(cfg, folder / f"run{i}", progress=False) for i in range(2)]
    finally:
        if old is None:
            os.environ.pop(DETERMINISTIC_ENV, None)
        else:
            os.environ[DETERMINISTIC_ENV] = old
    a, b = (ck.load_checkpoint(folder / f"run{i}" / "checkpoint.pt")["model"] for i in range(2))
    floats = [k for k in a if a[k].is_floating_point()]
    fa = torch.cat([a[k].double().flatten().cpu() for k in floats])
    fb = torch.cat([b[k].double().flatten().cpu() for k in floats])
    weight_rel = float((fa - fb).norm() / fb.norm().clamp_min(1e-12))
    la, lb = (s["final_loss"] for s in summaries)
    loss_rel = abs(la - lb) / max(abs(lb), 1e-12)
    return {
        "weight_rel": weight_rel,
        "loss_rel": loss_rel,
        "deterministic": bool(summaries[0]["cudnn"]["deterministic"]),
        "held": weight_rel <= CUDA_WEIGHT_RTOL and loss_rel <= CUDA_LOSS_RTOL,
    }


def main(quick: bool = False) -> int:
    """Run the GPU check and print its table; :data:`NO_CUDA_STATUS` at once without CUDA.

    Args:
        quick: fewer training iterations (30 instead of 300) and one prediction repeat.

    Returns:
        0 when measured (1 if the run-to-run tolerance did not hold), else NO_CUDA_STATUS.
    """
    reason = no_cuda_reason()
    if reason is not None:
        print(f"smdnets bench --gpu: skipped, {reason}; nothing measured", file=sys.stderr)
        return NO_CUDA_STATUS
    import pandas as pd
    import torch

    start = time.perf_counter()
    name = torch.cuda.get_device_name(0)
    rows = []
    steps, warm = (30, 5) if quick else (300, 20)
    tr = train_rate(steps, warm)
    rows.append(
        {
            "check": "train it/s (paper profile, AMP)",
            "setting": f"batch {tr['batch']}, crop {tr['crop']}, N {tr['points']:,}, {tr['amp']}, "
            f"{steps} it",
            "value": tr["it_per_s"],
            "unit": "it/s",
        }
    )
    torch.cuda.empty_cache()
    for r in predict_4k((1, 4, 16), 1 if quick else 2):
        rows.append(
            {
                "check": f"predict x{r['scale']} time",
                "setting": f"540x960 -> {r['out_size']}",
                "value": r["median_s"],
                "unit": "s",
            }
        )
        rows.append(
            {
                "check": f"predict x{r['scale']} peak memory",
                "setting": f"540x960 -> {r['out_size']}",
                "value": r["peak_gib"],
                "unit": "GiB",
            }
        )
    with tempfile.TemporaryDirectory(prefix="smdnets-gpu-r2r-") as tmp:
        rr = run_to_run(tmp)
    rows.append(
        {
            "check": "run-to-run weights (rel L2)",
            "setting": f"tiny, 30 steps, deterministic, tol {CUDA_WEIGHT_RTOL:g}",
            "value": rr["weight_rel"],
            "unit": "held" if rr["held"] else "NOT held",
        }
    )
    rows.append(
        {
            "check": "run-to-run final loss (rel)",
            "setting": f"tol {CUDA_LOSS_RTOL:g}",
            "value": rr["loss_rel"],
            "unit": "held" if rr["held"] else "NOT held",
        }
    )
    df = pd.DataFrame(rows)
    print(
        f"smdnets bench --gpu on {name}, torch {torch.__version__}, "
        f"{time.perf_counter() - start:.0f} s"
    )
    print(df.to_string(index=False, formatters={"value": lambda v: f"{v:.4g}"}))
    return 0 if rr["held"] else 1
