"""Benchmark of dense prediction vs output size: time and peak memory of ``SMDNet.predict``
against the original backbone's upsampling, each configuration in a fresh child process.

Part of ``smdnets bench`` (runner: :mod:`smdnets.bench.runner`; shared helpers:
:mod:`smdnets.bench.common`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from smdnets.bench.common import CPU_HIDDEN, close_outputs, median_of, scratch_dir, to_mib
from smdnets.bench.runner import interleave
from smdnets.engine.measure import PeakRSS, rss_anon_bytes, ru_maxrss_bytes, run_child

__all__ = [
    "bench_predict",
    "child_predict",
]

# =============================================================================================
# 2. dense prediction vs output size (children run in fresh processes)


def _predict_model(in_size, max_disp, hidden, seed=0):
    from smdnets.backbones import create_backbone
    from smdnets.head import SMDHead
    from smdnets.model import SMDNet

    torch.manual_seed(seed)
    bb = create_backbone("psm", width="tiny", max_disp=max_disp)
    head = SMDHead(bb.feature_dim, hidden=tuple(hidden), max_disp=float(max_disp))
    model = SMDNet(bb, head).eval()
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(1, 3, *in_size, generator=g)
    right = torch.roll(left, shifts=-4, dims=-1)
    return model, left, right


def child_predict(
    *,
    in_size,
    scale,
    max_disp,
    hidden,
    chunk,
    repeats,
    folder,
    method="smd",
    seed=0,
    chunk_bytes=None,
) -> dict:
    """One (method, scale) measurement in a fresh process: times and peak memory.

    ``method="smd"``: the SMD predictor (:mod:`smdnets.engine.predictors`, i.e.
    ``SMDNet.predict``) of every output into ``np.lib.format.open_memmap`` files.
    ``method="original"``: the backbone's cost logits upsampled (trilinear) to the output size
    and soft-argmin (PSMNet's own full-resolution regression, a baseline of this benchmark, not
    a registered predictor: the paper evaluates the original output nearest-upsampled), result
    copied into a memory-mapped file.
    """
    from smdnets.backbones.psm_blocks import soft_argmin, upsample_logits
    from smdnets.engine.predictors import build_predictor

    model, left, right = _predict_model(in_size, max_disp, hidden, seed)
    out_size = model.output_size(tuple(in_size), None, float(scale))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    keys = model.available_outputs() if method == "smd" else ["disparity"]
    mm = {
        k: np.lib.format.open_memmap(
            folder / f"{method}_{scale}_{k}.npy", mode="w+", dtype=np.float32, shape=(1, *out_size)
        )
        for k in keys
    }
    # chunk None: sized by chunk_bytes (None = the default budget), as SMDNet.predict does
    kw = {"chunk": chunk} if chunk is not None else {"chunk_bytes": chunk_bytes}
    points = model.chunk_size(**kw)
    predictor = build_predictor(method="smd", **kw)  # what evaluation and smdnets predict run
    # warm-up (lazy initialisation, oneDNN primitives of the backbone) on an 8x8 output, so
    # that the timed calls measure steady-state work; the memory baseline is taken after it
    predictor(model, left, right, out_size=(8, 8))
    base = rss_anon_bytes()
    times = []
    with PeakRSS() as peak:
        for _ in range(repeats):
            start = time.perf_counter()
            if method == "smd":
                predictor(model, left, right, out_size=out_size, outputs=mm)
            else:
                with torch.inference_mode():
                    cost = model.backbone(left, right).features[0]
                    disp = soft_argmin(upsample_logits(cost, max_disp, tuple(out_size)))
                    mm["disparity"][...] = disp.numpy()
                    del cost, disp
            times.append(time.perf_counter() - start)
    finite = close_outputs(mm, folder, f"{method}_{scale}_*.npy")
    return {
        "times": times,
        "peak_anon": peak.peak,
        "base_anon": base,
        "ru_maxrss": ru_maxrss_bytes(),
        "out_size": list(out_size),
        "finite": finite,
        "keys": keys,
        "chunk_points": points,
    }


def _plot_memory_time(df: pd.DataFrame, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    styles = {
        "smd": ("C0", "o", "SMD head, default chunk_bytes, memmap outputs"),
        "smd chunk=": ("C2", "^", "SMD head, chunk {chunk}, memmap outputs"),
        "original": ("C3", "s", "original: cost volume upsampled + soft-argmin"),
    }
    for method, (color, marker, label) in styles.items():
        if method.endswith("="):
            names = [m for m in df["method"].unique() if m.startswith(method)]
            if not names:
                continue
            method = names[0]
            label = label.format(chunk=method.split("=")[1])
        sel = df[(df["method"] == method) & df["median_s"].notna()].sort_values("out_mpx")
        if sel.empty:
            continue
        ax1.plot(sel["out_mpx"], sel["peak_anon_mib"], marker=marker, color=color, label=label)
        ax2.plot(sel["out_mpx"], sel["median_s"], marker=marker, color=color, label=label)
        if method == "smd":
            ax1.plot(
                sel["out_mpx"],
                sel["ru_maxrss_mib"],
                ls=":",
                color=color,
                label="SMD, ru_maxrss (incl. mapped output pages)",
            )
    ax1.set(
        xscale="log",
        xlabel="output pixels (Mpx)",
        ylabel="peak memory (MiB)",
        title="peak resident memory (fresh process)",
    )
    ax1.set_ylim(bottom=0)
    ax2.set(
        xscale="log",
        yscale="log",
        xlabel="output pixels (Mpx)",
        ylabel="time (s)",
        title="time (median)",
    )
    smd = df[(df["method"] == "smd")].sort_values("out_mpx")
    if len(smd):
        x = np.array([smd["out_mpx"].min(), smd["out_mpx"].max()])
        k = float(smd["s_per_mpx"].iloc[-1])
        ax2.plot(x, k * x, ls="--", color="grey", label="linear in output pixels")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    from smdnets.files import atomic_write

    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))  # whole or not at all
    plt.close(fig)


def _chunk_sweep(ctx, in_size, max_disp, hidden) -> list[dict]:
    """In-process, interleaved: SMDNet.predict time at x4 for fixed point counts (``chunk``)
    and byte budgets (``chunk_bytes``), relative to the default budget."""
    from smdnets.query import DEFAULT_CHUNK_BYTES

    model, left, right = _predict_model(in_size, max_disp, hidden)
    mib = 2**20
    configs = {f"chunk={c}": {"chunk": c} for c in ctx.pick((8192, 65536), (8192, 65536), (1024,))}
    for b in ctx.pick((16, 32, 64, 128, 256), (32, 64, 128), (64,)):
        configs[f"chunk_bytes={b} MiB"] = {"chunk_bytes": b * mib}
    model.predict(left, right, out_size=(8, 8))
    fns = {
        k: (lambda kw=kw: model.predict(left, right, scale=4.0, **kw)) for k, kw in configs.items()
    }
    times = interleave(fns, ctx.pick(3, 3, 1))
    ho, wo = 4 * in_size[0], 4 * in_size[1]
    default = f"chunk_bytes={DEFAULT_CHUNK_BYTES // mib} MiB"
    ref = median_of(times[default]) if default in times else math.nan
    rows = []
    for k, t in times.items():
        kw = configs[k]
        med = median_of(t)
        rows.append(
            {
                "method": f"sweep {k}",
                "chunk": model.chunk_size(**kw),
                "chunk_bytes": kw.get("chunk_bytes", math.nan),
                "scale": 4.0,
                "out_size": f"{ho}x{wo}",
                "out_mpx": ho * wo / 1e6,
                "median_s": med,
                "min_s": min(t),
                "repeats": len(t),
                "s_per_mpx": med / (ho * wo / 1e6),
                "vs_default": med / ref,
                "note": f"time / time({default}) = {med / ref:.2f}",
            }
        )
    return rows


def bench_predict(ctx):
    """Time and peak memory of SMDNet.predict vs output scale, against the original upsampling."""
    # quick: 128x256 = 32,768 points at x1, more than one default chunk of the cpu head (19,968)
    in_size = ctx.pick((540, 960), (128, 256), (32, 64))
    scales = ctx.pick((1, 2, 2.5, 4, 8, 16), (1, 2, 2.5, 4, 8), (1, 2))
    max_disp = 64
    hidden = ctx.pick(CPU_HIDDEN, CPU_HIDDEN, (32, 16))
    budget = ctx.pick(8, 3, 0.5) * 2**30  # largest estimated original volume to run (bytes)
    folder = scratch_dir(ctx, "predict")
    # "smd": chunks sized by the default byte budget (what SMDNet.predict does); second series:
    # a fixed chunk that the x1 output fills (16384 or the x1 size), full chunks at every scale
    small = min(16384, in_size[0] * in_size[1])
    series = [("smd", None), (f"smd chunk={small}", small), ("original", None)]
    rows = []
    for method, ck in series:
        # quick mode: the default-chunk series at 3 scales only (each scale = a fresh process)
        three = [x for x in scales if x in (1, 4, max(scales))]
        todo = three if method == "smd" and ctx.quick else scales
        for s in todo:
            rows.append(_predict_row(ctx, method, ck, s, in_size, max_disp, hidden, budget, folder))
    rows += _chunk_sweep(ctx, in_size, max_disp, hidden)
    df = _predict_frame(rows, [method for method, _ in series])
    plot = ctx.out_dir / "bench_memory_time.png"
    _plot_memory_time(
        df,
        plot,
        f"tiny PSM + SMD head {hidden}, input {in_size[0]}x{in_size[1]}, "
        f"{ctx.threads} threads ({ctx.mode} mode)",
    )
    return df, _predict_notes(df, in_size, scales, max_disp, hidden, small, budget, plot)


def _predict_row(ctx, method, ck, s, in_size, max_disp, hidden, budget, folder) -> dict:
    """One (series, scale) row: a fresh child's times (s) and memory (MiB), or why it is skipped."""
    from smdnets.query import DEFAULT_CHUNK_BYTES

    ho, wo = round(in_size[0] * s), round(in_size[1] * s)
    px = ho * wo
    row = {
        "method": method,
        "chunk": ck,
        "scale": float(s),
        "out_size": f"{ho}x{wo}",
        "out_mpx": px / 1e6,
        "chunk_bytes": DEFAULT_CHUNK_BYTES if method == "smd" else math.nan,
    }
    est = 3 * max_disp * px * 4  # logits + softmax + product, float32
    if method == "original" and est > budget:
        row.update(median_s=math.nan, note=f"skipped: est. {est / 2**30:.1f} GiB volume")
        return row
    reps = 1 if px > 2e6 or ctx.quick else 3
    res = run_child(
        "smdnets.bench.predict:child_predict",
        {
            "in_size": list(in_size),
            "scale": s,
            "max_disp": max_disp,
            "hidden": list(hidden),
            "chunk": ck,
            "repeats": reps,
            "folder": str(folder),
            "method": method.split()[0],
            "chunk_bytes": None,
        },
        threads=ctx.threads,
    )
    t = median_of(res["times"])
    row.update(
        median_s=t,
        min_s=min(res["times"]),
        repeats=len(res["times"]),
        s_per_mpx=t / (px / 1e6),
        peak_anon_mib=to_mib(res["peak_anon"]),
        base_anon_mib=to_mib(res["base_anon"]),
        delta_anon_mib=to_mib(res["peak_anon"] - res["base_anon"]),
        ru_maxrss_mib=to_mib(res["ru_maxrss"]),
        finite=res["finite"],
        chunk=res["chunk_points"] if method != "original" else math.nan,
        outputs="+".join(res["keys"]),
        note="",
    )
    return row


def _predict_frame(rows: list[dict], methods: list[str]) -> pd.DataFrame:
    """The rows as a frame, with ``vs_x1``: each series' peak_anon over its own at scale 1."""
    df = pd.DataFrame(rows)
    for method in methods:
        sel = (df["method"] == method) & (df["scale"] == 1.0)
        if sel.any() and "peak_anon_mib" in df:
            mine = df["method"] == method
            ref = df.loc[sel, "peak_anon_mib"].iloc[0]
            df.loc[mine, "vs_x1"] = df.loc[mine, "peak_anon_mib"] / ref
    return df


def _predict_notes(df, in_size, scales, max_disp, hidden, small, budget, plot) -> list[str]:
    """What the rows of :func:`bench_predict` measure, with its memory growth and linearity."""
    from smdnets.query import DEFAULT_CHUNK_BYTES

    smd = df[df["method"] == "smd"].set_index("scale")
    smd_small = df[df["method"] == f"smd chunk={small}"].set_index("scale")
    top = max(scales)

    def growth(frame, column) -> str:
        """Peak at the largest scale over scale 1 (the Fig. 5 claim is judged by the status
        page, with its tolerance; a benchmark only measures)."""
        return f"peak at x{top:g} / x1 = {frame.loc[top, column] / frame.loc[1.0, column]:.3f}"

    second = sorted(scales)[-2]
    lin = smd_small.loc[top, "s_per_mpx"] / smd_small.loc[second, "s_per_mpx"]
    return [
        f"input {in_size[0]}x{in_size[1]}, tiny PSMNet (max_disp {max_disp}) + SMDHead{hidden}, "
        f"chunks of the default {DEFAULT_CHUNK_BYTES // 2**20} MiB "
        f"({smd['chunk'].iloc[0]:.0f} points of this head), untrained weights; outputs "
        f"{smd['outputs'].iloc[0]} written into "
        "np.lib.format.open_memmap files; one FRESH process per (method, scale).",
        "peak_anon = peak anonymous RSS (heap+tensors, sampled every 2 ms) of the whole process "
        "(python + torch + model + prediction); delta_anon = peak minus the RSS before predict; "
        "ru_maxrss also counts the pages of the memory-mapped outputs it wrote.",
        f"memory growth on peak_anon: {growth(smd, 'peak_anon_mib')}; on delta_anon (working "
        f"memory of predict only): {growth(smd, 'delta_anon_mib')}; with chunk={small} (full "
        f"chunks at every scale): {growth(smd_small, 'peak_anon_mib')}",
        f"time linearity (chunk={small}): s/Mpx at x{top:g} / s/Mpx at x{second:g} = {lin:.2f}",
        "original = PSMNet's own full-resolution output computed at the output size "
        "(trilinear upsampling of the cost logits to (max_disp, H_out, W_out) + soft-argmin); "
        f"skipped where the estimated volume exceeds {budget / 2**30:.0f} GiB.",
        "rows 'sweep ...': SMDNet.predict at x4 with a fixed chunk (points) or a chunk_bytes "
        "budget, same process, interleaved; vs_default = time / time(default budget).",
        f"plot: {plot}",
    ]
