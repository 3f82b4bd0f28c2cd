"""Full-width benchmarks against the official code: dense prediction and one training step of
the published network (full-width PSMNet + the paper's SMD head, random weights).

The official SMD-Nets code was measured on a 2-core CPU of the kind ``smdnets bench`` runs on,
one thread (figures in :data:`OFFICIAL_PREDICT` and :data:`OFFICIAL_TRAIN_S`); each row here
carries the official figure and the ratio to it. Both benchmarks run every configuration in a
FRESH child process (``smdnets.engine.measure.run_child``), so peak memory is the child's
own. Part of ``smdnets bench`` (runner: :mod:`smdnets.bench.runner`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from smdnets.bench.common import (
    PAPER_HIDDEN,
    close_outputs,
    median_of,
    piecewise_disparity,
    scratch_dir,
)
from smdnets.engine.measure import PeakRSS, rss_anon_bytes, ru_maxrss_bytes, run_child

__all__ = [
    "BF16_LABEL",
    "OFFICIAL_PREDICT",
    "OFFICIAL_TRAIN_S",
    "PREVIOUS_CHUNK",
    "bench_full_predict",
    "bench_full_train",
    "child_full_predict",
    "child_full_train",
]

#: Official code, dense predict of a 256x512 input, 1 thread: scale -> (seconds, peak RSS GiB).
OFFICIAL_PREDICT = {1: (10.9, 2.04), 2: (24.8, 2.81), 4: (103.0, 2.91), 8: (470.0, 3.19)}
#: Official code, one training step: 256x512 input, GT 1024x2048, N = 50,000, batch 1 (s).
OFFICIAL_TRAIN_S = 31.6
#: The query chunk of the previous code (a fixed point count), for the "previous" rows.
PREVIOUS_CHUNK = 8192
#: Label of the dense-predict rows in bfloat16 (backbone autocast, head hidden layers).
BF16_LABEL = "SMDNet.predict(precision='bfloat16')"

_IN_SIZE = (256, 512)
_MAX_DISP = 256  # the paper profile (UnrealStereo4K): 64 cost levels + 32 features = 96-d


def _full_model(max_disp: int, hidden, seed: int = 0, *, width: str = "full"):
    """Full-width PSMNet + SMD head (random weights) and a random pair of ``_IN_SIZE``."""
    from smdnets.backbones import create_backbone
    from smdnets.head import SMDHead
    from smdnets.model import SMDNet

    torch.manual_seed(seed)
    bb = create_backbone("psm", width=width, max_disp=max_disp)
    return SMDNet(bb, SMDHead(bb.feature_dim, hidden=tuple(hidden), max_disp=float(max_disp)))


def _pair(in_size, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(1, 3, *in_size, generator=g)
    return left, torch.roll(left, shifts=-4, dims=-1)


def child_full_predict(
    *,
    in_size,
    scale,
    max_disp,
    hidden,
    chunk,
    chunk_bytes,
    repeats,
    folder,
    width="full",
    precision="float32",
) -> dict:
    """One dense prediction configuration in a fresh process: times and peak memory.

    ``SMDNet.predict`` of ``disparity`` and ``entropy`` (what ``smdnets predict`` writes) into
    ``np.lib.format.open_memmap`` files, at ``scale`` x the input size.

    Args:
        in_size: (h, w) input px; scale: output / input factor.
        max_disp, hidden, width: the model (random weights, seed 0).
        chunk: points per head call, or None to size chunks by ``chunk_bytes`` (bytes; None =
            the default budget).
        repeats: timed calls after a warm-up on an 8x8 output; folder: memmap folder.
        precision: ``SMDNet.predict``'s ``precision``.

    Returns:
        dict: ``times`` (s), ``peak_anon`` / ``base_anon`` / ``ru_maxrss`` (bytes),
        ``chunk_points`` (points per call used), ``out_size``, ``finite``, ``max_abs_diff``
        (bfloat16: the largest abs(mu1 - float32 mu1), input px, on a 64x128 output; mu1 and
        not the mode, which jumps between mu1 and mu2 where the two modes weigh the same).
    """
    model = _full_model(max_disp, hidden, width=width).eval()
    left, right = _pair(in_size)
    diff = None
    if precision != "float32":
        small = {"out_size": (64, 128), "keys": ["mu1"]}
        ref = model.predict(left, right, **small)["mu1"]
        got = model.predict(left, right, precision=precision, **small)["mu1"]
        diff = float((got - ref).abs().max())
    out_size = model.output_size(tuple(in_size), None, float(scale))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"{scale}_{chunk}_{chunk_bytes}_{precision}"
    mm = {
        k: np.lib.format.open_memmap(
            folder / f"full_{tag}_{k}.npy", mode="w+", dtype=np.float32, shape=(1, *out_size)
        )
        for k in ("disparity", "entropy")
    }
    kw = {"chunk": chunk} if chunk is not None else {"chunk_bytes": chunk_bytes}
    kw["precision"] = precision
    points = model.chunk_size(**kw)
    model.predict(left, right, out_size=(8, 8), keys=["disparity"], **kw)  # warm-up
    base = rss_anon_bytes()
    times = []
    with PeakRSS() as peak:
        for _ in range(repeats):
            start = time.perf_counter()
            model.predict(left, right, scale=float(scale), outputs=mm, **kw)
            times.append(time.perf_counter() - start)
    finite = close_outputs(mm, folder, f"full_{tag}_*.npy")
    return {
        "times": times,
        "peak_anon": peak.peak,
        "base_anon": base,
        "ru_maxrss": ru_maxrss_bytes(),
        "out_size": list(out_size),
        "finite": finite,
        "chunk_points": points,
        "max_abs_diff": diff,
    }


def bench_full_predict(ctx):
    """Full-width dense predict at 256x512 input, scales 1/2/4/8, against the official code."""
    from smdnets.query import DEFAULT_CHUNK_BYTES

    in_size = ctx.pick(_IN_SIZE, _IN_SIZE, (64, 128))
    scales = ctx.pick((1, 2, 4, 8), (1, 2), (1,))
    # the previous code's fixed chunk at the small scales (x4/x8 take minutes each)
    previous_scales = ctx.pick((1, 2), (1, 2), ())
    hidden = ctx.pick(PAPER_HIDDEN, PAPER_HIDDEN, (64, 32))
    folder = scratch_dir(ctx, "full_predict")
    series = [
        ("SMDNet.predict (chunk_bytes default)", None, DEFAULT_CHUNK_BYTES, scales, "float32"),
        (
            f"previous: chunk={PREVIOUS_CHUNK} points",
            PREVIOUS_CHUNK,
            None,
            previous_scales,
            "float32",
        ),
        (BF16_LABEL, None, DEFAULT_CHUNK_BYTES, scales, "bfloat16"),
    ]
    rows = []
    for label, chunk, chunk_bytes, todo, precision in series:
        for s in todo:
            rows.append(
                _full_predict_row(
                    ctx, label, chunk, chunk_bytes, precision, s, in_size, hidden, folder
                )
            )
    df = _full_predict_frame(rows, [label for label, *_ in series])
    notes = _full_predict_notes(ctx, df, [series[0][0], series[2][0]], max(scales), in_size, hidden)
    return df, notes


def _full_predict_row(ctx, label, chunk, chunk_bytes, precision, s, in_size, hidden, folder):
    """One (series, scale) row from a fresh child: times (s), peak memory (GiB), vs official."""
    gib = 2**30
    ho, wo = in_size[0] * s, in_size[1] * s
    reps = 1 if ho * wo > 2e6 or ctx.quick else 2
    res = run_child(
        "smdnets.bench.fullwidth:child_full_predict",
        {
            "in_size": list(in_size),
            "scale": s,
            "max_disp": _MAX_DISP,
            "hidden": list(hidden),
            "chunk": chunk,
            "chunk_bytes": chunk_bytes,
            "repeats": reps,
            "folder": str(folder),
            "precision": precision,
        },
        threads=ctx.threads,
    )
    same = tuple(in_size) == _IN_SIZE and tuple(hidden) == PAPER_HIDDEN
    off_s, off_gib = OFFICIAL_PREDICT.get(s, (math.nan,) * 2) if same else (math.nan,) * 2
    t = median_of(res["times"])
    return {
        "impl": label,
        "scale": float(s),
        "input": f"{in_size[0]}x{in_size[1]}",
        "out_size": f"{ho}x{wo}",
        "out_mpx": ho * wo / 1e6,
        "chunk": res["chunk_points"],
        "chunk_bytes": chunk_bytes,
        "median_s": t,
        "min_s": min(res["times"]),
        "repeats": len(res["times"]),
        "peak_rss_gib": res["ru_maxrss"] / gib,
        "peak_anon_gib": res["peak_anon"] / gib,
        "official_s": off_s,
        "official_peak_gib": off_gib,
        "time_vs_official": t / off_s,
        "peak_vs_official": res["ru_maxrss"] / gib / off_gib,
        "finite": res["finite"],
        "max_abs_diff_px": res["max_abs_diff"],
    }


def _full_predict_frame(rows: list[dict], labels: list[str]) -> pd.DataFrame:
    """The rows as a frame, with ``peak_vs_x1`` per series and ``time_vs_previous``."""
    df = pd.DataFrame(rows)
    for label in labels:
        mine = df["impl"] == label
        ref = df[mine & (df["scale"] == 1.0)]
        if len(ref):
            df.loc[mine, "peak_vs_x1"] = df.loc[mine, "peak_rss_gib"] / ref["peak_rss_gib"].iloc[0]
    new, old = df[df["impl"] == labels[0]], df[df["impl"] == labels[1]]
    for s in old["scale"]:
        t_new = new.loc[new["scale"] == s, "median_s"]
        t_old = old.loc[old["scale"] == s, "median_s"]
        if len(t_new) and len(t_old):
            df.loc[(df["impl"] == labels[0]) & (df["scale"] == s), "time_vs_previous"] = float(
                t_new.iloc[0]
            ) / float(t_old.iloc[0])
    return df


def _full_predict_notes(ctx, df, judged, top, in_size, hidden) -> list[str]:
    """What the rows of :func:`bench_full_predict` measure, with a verdict per ``judged`` label."""
    verdicts = []
    for label in judged:
        mine = df[df["impl"] == label]
        grow = mine.loc[mine["scale"] == top, "peak_rss_gib"].iloc[0] / mine["peak_rss_gib"].iloc[0]
        ratios = mine["time_vs_official"].dropna()
        half = bool((ratios <= 0.5).all()) if len(ratios) else "n/a (not the official size)"
        verdicts.append(
            f"{label}: peak at x{top} / x1 = {grow:.3f} (target <= 1.15 at x8); time <= half "
            f"the official at every measured scale: {half}."
        )
    notes = [
        f"input {in_size[0]}x{in_size[1]} (random pair), full-width PSMNet (max_disp "
        f"{_MAX_DISP}: 96-d features) + SMDHead{hidden} bimodal, random weights, "
        f"{ctx.threads} thread(s); SMDNet.predict of disparity + entropy into memory-mapped "
        ".npy files (as smdnets predict); one FRESH process per row.",
        "peak_rss_gib = ru_maxrss of the child (all resident pages: python, torch, model, "
        "backbone activations, the mapped output pages); peak_anon_gib = sampled anonymous RSS "
        "(heap and tensors only).",
        "official_s / official_peak_gib: the official code (float32), same model and input, 1 "
        "thread, on a 2-core CPU of this kind (scales 1/2/4/8: 10.9/24.8/103/470 s, "
        "2.04/2.81/2.91/3.19 GiB); time_vs_official = median_s / official_s (target <= 0.5).",
        f"previous rows: the previous code's fixed chunk of {PREVIOUS_CHUNK} points (same "
        "model, same process layout); time_vs_previous = default / previous at that scale "
        "(separate processes, run one after the other, so load changes between them count).",
        *verdicts,
        f"{BF16_LABEL} rows: the opt-in bfloat16 path (smdnets.precision: backbone under "
        "torch.autocast, oneDNN AMX kernels on this CPU; the head's hidden layers in bfloat16, "
        "its last layer, the sigmoid and the outputs in float32); max_abs_diff_px = max |mu1 - "
        "float32 mu1| on a 64x128 output with these random weights (an upper-bound-ish figure: "
        "untrained batch-norm statistics leave the activations unnormalised; for trained "
        "models see the performance page).",
        "Load average at the start and end: see the .json file.",
    ]
    if ctx.quick:
        notes.append(
            "quick mode: scales 1 and 2 only; `smdnets bench --only full_predict` "
            "measures 1/2/4/8 (x8 takes minutes)."
        )
    return notes


# ---------------------------------------------------------------------------------------------
# one training step


def child_full_train(
    *, in_size, gt_scale, n_points, max_disp, hidden, repeats, width="full", cpu_amp=False
):
    """Training steps of the full-width model in a fresh process: times and peak memory.

    A step is what ``smdnets train`` does per batch of 1: DDA point sampling (rho = 10) on the
    GT, SMDNet forward at the N points, bimodal NLL (Eq. 8), backward and an Adam update.

    Args:
        in_size: (h, w) input px; gt_scale: GT / input size factor (the GT is a
            piecewise-planar disparity map with depth discontinuities, input px).
        n_points: N points per step; max_disp, hidden, width: the model (random weights).
        repeats: timed steps after one warm-up step.
        cpu_amp: ``optim.cpu_amp`` of ``smdnets train``: the forward under the same autocast
            context and float32 head (:mod:`smdnets.engine.runtime`) as the training loop.

    Returns:
        dict: ``times`` (s), ``peak_anon`` and ``ru_maxrss`` (bytes), ``loss`` (last step).
    """
    from smdnets.engine.runtime import autocast_context, fp32_head
    from smdnets.fusion import channels_last_3d
    from smdnets.mixture import bimodal_log_prob
    from smdnets.sampling import dda_points

    model = _full_model(max_disp, hidden, width=width).train()
    channels_last_3d(model)  # as smdnets train does on CPU
    autocast, amp_dtype = autocast_context(torch.device("cpu"), False, cpu_bf16=cpu_amp)
    if amp_dtype is not None:
        fp32_head(model, "cpu")
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    left, right = _pair(in_size)
    gh, gw = in_size[0] * gt_scale, in_size[1] * gt_scale
    disp = torch.from_numpy(piecewise_disparity(gh, gw)) * (max_disp / 256.0)
    valid = torch.ones_like(disp, dtype=torch.bool)
    gen = torch.Generator().manual_seed(0)

    def step() -> float:
        coords, values = dda_points(disp, n_points, rho=10, valid=valid, generator=gen)
        with autocast:
            params = model(left, right, (coords / gt_scale).unsqueeze(0))
            loss = -bimodal_log_prob(values.unsqueeze(0), params).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss)

    step()
    times = []
    with PeakRSS() as peak:
        for _ in range(repeats):
            start = time.perf_counter()
            loss = step()
            times.append(time.perf_counter() - start)
    return {"times": times, "peak_anon": peak.peak, "ru_maxrss": ru_maxrss_bytes(), "loss": loss}


def bench_full_train(ctx):
    """One full-width training step (256x512 input, GT 1024x2048, N = 50,000, batch 1)."""
    in_size = ctx.pick(_IN_SIZE, _IN_SIZE, (64, 128))
    n_points = ctx.pick(50_000, 50_000, 2048)
    hidden = ctx.pick(PAPER_HIDDEN, PAPER_HIDDEN, (64, 32))
    repeats = ctx.pick(3, 1, 1)
    gt_scale = 4
    full = tuple(in_size) == _IN_SIZE and n_points == 50_000 and tuple(hidden) == PAPER_HIDDEN
    official = OFFICIAL_TRAIN_S if full else math.nan
    rows = []
    for impl, cpu_amp in (
        ("SMDNet train step (DDA + forward + NLL + backward + Adam)", False),
        ("same step, optim.cpu_amp=true (bf16 autocast backbone, fp32 head)", True),
    ):
        res = run_child(
            "smdnets.bench.fullwidth:child_full_train",
            {
                "in_size": list(in_size),
                "gt_scale": gt_scale,
                "n_points": n_points,
                "max_disp": _MAX_DISP,
                "hidden": list(hidden),
                "repeats": repeats,
                "cpu_amp": cpu_amp,
            },
            threads=ctx.threads,
        )
        t = median_of(res["times"])
        rows.append(
            {
                "impl": impl,
                "input": f"{in_size[0]}x{in_size[1]}",
                "gt_size": f"{in_size[0] * gt_scale}x{in_size[1] * gt_scale}",
                "points": n_points,
                "batch": 1,
                "median_s": t,
                "min_s": min(res["times"]),
                "repeats": len(res["times"]),
                "peak_rss_gib": res["ru_maxrss"] / 2**30,
                "peak_anon_gib": res["peak_anon"] / 2**30,
                "official_s": official,
                "time_vs_official": t / official,
                "target_s": 20.0,
                "loss": res["loss"],
            }
        )
    row = rows[0]
    notes = [
        f"one training step of full-width PSMNet (max_disp {_MAX_DISP}) + SMDHead{hidden} "
        f"bimodal, random weights, batch 1, input {row['input']}, GT {row['gt_size']} "
        f"(piecewise-planar disparity with discontinuities), N = {n_points:,} DDA points "
        f"(rho 10); Adam update included; 3D convolution weights in channels_last_3d (as "
        f"smdnets train does on CPU); {ctx.threads} thread(s); fresh process, "
        f"median of {repeats} step(s) after one warm-up step.",
        f"official code: {OFFICIAL_TRAIN_S} s for the same step (1 thread, 2-core CPU of this "
        "kind); target <= 20 s.",
        "second row: the opt-in optim.cpu_amp of smdnets train: the backbone under "
        "torch.autocast('cpu', bfloat16) (oneDNN AMX), head, sampling and loss in float32, with "
        "the training loop's own autocast context and float32 head (off by default: it "
        "changes the trained weights).",
    ]
    return pd.DataFrame(rows), notes
