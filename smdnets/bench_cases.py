"""The benchmarks of ``smdnets bench`` (runner and helpers in :mod:`smdnets.bench`).

Each ``bench_<name>(ctx)`` returns ``(table, notes)``: a pandas DataFrame (one row per measured
configuration, times in seconds) and a list of lines saying how it was measured. Reference
implementations ("straightforward" formulations used as baselines) are defined here, next to
the benchmark that uses them, and are checked for numeric agreement in the same run.
"""

from __future__ import annotations

import importlib.util
import math
import random
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import nn

from smdnets.bench import PeakRSS, interleave, rss_anon_bytes, ru_maxrss_bytes, run_child

#: Columns printed per benchmark (the CSV files hold all columns).
DISPLAY = {
    "head": ["impl", "pass", "points", "median_s", "points_per_s", "gflops",
             "frac_of_matmul", "ratio_ref_over_smd", "max_abs_diff"],
    "predict": ["method", "chunk", "scale", "out_size", "out_mpx", "median_s", "s_per_mpx",
                "peak_anon_mib", "delta_anon_mib", "ru_maxrss_mib", "vs_x1", "note"],
    "train_gt": ["gt_scale", "gt_size", "points", "step_median_s", "sampling_median_s",
                 "ratio_vs_x1"],
    "sampling": ["op", "size", "impl", "median_s", "ref_s", "ref_measured_on", "speedup",
                 "max_abs_diff", "agree"],
    "data": ["what", "format", "profile", "median_s", "pairs_per_s", "step_s", "data_over_step"],
    "e2e": ["backbone", "profile", "via", "it_per_s", "s_per_it", "infer_ms_x1", "infer_ms_x4",
            "infer_ms_original"],
}  # fmt: skip

_PAPER_HIDDEN = (1024, 512, 256, 128)
_CPU_HIDDEN = (256, 128, 64)


def _mib(b: float) -> float:
    return b / 2**20


def _med(ts) -> float:
    return statistics.median(ts)


def _scratch(ctx, name: str) -> Path:
    """A per-run temporary folder (removed by the runner)."""
    root = getattr(ctx, "_scratch", None)
    if root is None:
        root = Path(tempfile.mkdtemp(prefix="smdnets-bench-"))
        ctx._scratch = root
    path = root / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def cleanup(ctx) -> None:
    """Remove the temporary folder of a run."""
    root = getattr(ctx, "_scratch", None)
    if root is not None:
        shutil.rmtree(root, ignore_errors=True)
        ctx._scratch = None


def piecewise_disparity(h: int, w: int, *, objects: int = 24, seed: int = 0) -> np.ndarray:
    """A float32 (h, w) disparity map with depth discontinuities (input px, 2..190).

    Slanted background plane plus rectangles, discs and thin bars, each a slanted plane (the
    structure of the synthetic benchmark, without rendering images).
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = xx / w, yy / h
    disp = (20 + 30 * u + 10 * v).astype(np.float32)
    for k in range(objects):
        base, gx, gy = rng.uniform(30, 170), rng.uniform(-10, 10), rng.uniform(-10, 10)
        plane = base + gx * u + gy * v
        cx, cy = rng.uniform(0, 1), rng.uniform(0, 1)
        kind = k % 3
        if kind == 0:
            rw, rh = rng.uniform(0.03, 0.2), rng.uniform(0.03, 0.2)
            m = (np.abs(u - cx) < rw) & (np.abs(v - cy) < rh)
        elif kind == 1:
            r = rng.uniform(0.02, 0.12)
            m = (u - cx) ** 2 + ((v - cy) * h / w) ** 2 < r**2
        else:  # thin bar, 2-6 px wide
            m = (np.abs(u - cx) < rng.uniform(1, 3) / w) & (np.abs(v - cy) < 0.3)
        disp = np.where(m & (plane > disp), plane, disp)
    return np.minimum(disp, 190.0).astype(np.float32)


# =============================================================================================
# 1. head


class ConvCatReference(nn.Module):
    """The SMD head as commonly written (PIFu ``SurfaceClassifier`` / official ``Regressor``).

    Points are the LENGTH axis of a ``Conv1d(kernel_size=1)`` over (B, C, N) features, and the
    input features are concatenated to the hidden state with ``torch.cat`` at every layer after
    the first. Weights are copied from an :class:`~smdnets.head.SMDHead`, so both compute the
    same function (the raw sigmoid outputs, channels in the official order).
    """

    def __init__(self, head) -> None:
        super().__init__()
        self.convs = nn.ModuleList()
        for lin in head.layers:
            conv = nn.Conv1d(lin.in_features, lin.out_features, kernel_size=1)
            with torch.no_grad():
                conv.weight.copy_(lin.weight.unsqueeze(-1))
                conv.bias.copy_(lin.bias)
            self.convs.append(conv)
        self.w0 = head.w0

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        """(B, C, N) features -> (B, out_dim, N) sigmoid outputs."""
        y = feature
        last = len(self.convs) - 1
        for i, conv in enumerate(self.convs):
            y = conv(y if i == 0 else torch.cat([y, feature], dim=1))
            if i != last:
                y = torch.sin(self.w0 * y)
        return torch.sigmoid(y)


def bench_head(ctx):
    """SMDHead points/s (forward, forward+backward) vs matmul FLOP/s and the Conv1d reference."""
    from smdnets.head import SMDHead

    n = ctx.pick(50_000, 10_000, 1_000)
    in_dim = 96  # PSMNet features: max_disp/4 = 64 cost logits + 32 image features
    hidden = ctx.pick(_PAPER_HIDDEN, _PAPER_HIDDEN, (64, 32))
    repeats = ctx.pick(5, 3, 1)
    torch.manual_seed(0)
    head = SMDHead(in_dim, hidden=hidden, max_disp=256.0)
    ref = ConvCatReference(head)
    x = torch.randn(1, n, in_dim) * 0.5
    xt = x.transpose(1, 2).contiguous()  # the reference's natural (B, C, N) layout, untimed
    fpp = head.flops_per_point()
    big = max(head.layers, key=lambda lay: lay.in_features * lay.out_features)
    a, b = torch.randn(n, big.in_features), torch.randn(big.in_features, big.out_features)
    mm_flops = 2.0 * n * big.in_features * big.out_features

    def fwd_smd():
        with torch.inference_mode():
            head(x)

    def fwd_ref():
        with torch.inference_mode():
            ref(xt)

    def fb_smd():
        head.zero_grad(set_to_none=True)
        head.raw(x).sum().backward()

    def fb_ref():
        ref.zero_grad(set_to_none=True)
        ref(xt).sum().backward()

    def matmul():
        torch.matmul(a, b)

    times = interleave({"matmul": matmul, "fwd_smd": fwd_smd, "fwd_ref": fwd_ref,
                        "fb_smd": fb_smd, "fb_ref": fb_ref}, repeats)  # fmt: skip
    # numeric agreement (same weights): outputs, and gradients of the first layer
    with torch.no_grad():
        out_smd = head.raw(x)
        out_ref = ref(xt).transpose(1, 2)
    diff_fwd = float((out_smd - out_ref).abs().max())
    fb_smd()
    fb_ref()
    g_smd, g_ref = head.layers[0].weight.grad, ref.convs[0].weight.grad.squeeze(-1)
    diff_grad = float((g_smd - g_ref).abs().max() / g_ref.abs().max().clamp_min(1e-30))
    mm_rate = mm_flops / _med(times["matmul"])
    rows = [{
        "impl": "torch.matmul", "pass": f"({n}x{big.in_features})@({big.in_features}x"
        f"{big.out_features})", "points": n, "median_s": _med(times["matmul"]),
        "min_s": min(times["matmul"]), "points_per_s": math.nan, "gflops": mm_rate / 1e9,
        "frac_of_matmul": 1.0, "ratio_ref_over_smd": math.nan, "max_abs_diff": math.nan,
    }]  # fmt: skip
    for pas, factor in (("fwd", 1.0), ("fwd+bwd", 3.0)):
        key = "fwd" if pas == "fwd" else "fb"
        t_smd = _med(times[f"{key}_smd"])
        for impl, k in (("SMDHead (Linear, rows)", f"{key}_smd"),
                        ("reference (Conv1d + cat)", f"{key}_ref")):  # fmt: skip
            t = _med(times[k])
            rate = factor * fpp * n / t
            rows.append({
                "impl": impl, "pass": pas, "points": n, "median_s": t, "min_s": min(times[k]),
                "points_per_s": n / t, "gflops": rate / 1e9, "frac_of_matmul": rate / mm_rate,
                "ratio_ref_over_smd": t / t_smd,
                "max_abs_diff": diff_fwd if pas == "fwd" else diff_grad,
            })  # fmt: skip
    df = pd.DataFrame(rows)
    df["in_dim"], df["hidden"], df["flops_per_point"] = in_dim, str(hidden), fpp
    notes = [
        f"SMDHead(in_dim={in_dim}, hidden={hidden}, bimodal): {fpp:,} FLOPs per point forward "
        f"(2 x multiply-adds of the linear layers); forward+backward counted as 3x.",
        f"matmul reference: the head's largest layer as one GEMM; {mm_rate / 1e9:.1f} GFLOP/s.",
        "frac_of_matmul = achieved FLOP/s / matmul FLOP/s (sine, sigmoid, cat are not counted).",
        f"agreement (same weights copied): max |out diff| {diff_fwd:.2e} (sigmoid outputs); "
        f"first-layer weight gradient max rel diff {diff_grad:.2e}.",
        f"medians of {repeats} interleaved repeats after one warm-up; {ctx.threads} threads.",
    ]
    return df, notes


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
    *, in_size, scale, max_disp, hidden, chunk, repeats, folder, method="smd", seed=0
) -> dict:
    """One (method, scale) measurement in a fresh process: times and peak memory.

    ``method="smd"``: ``SMDNet.predict`` of every output into ``np.lib.format.open_memmap``
    files. ``method="original"``: the backbone's cost logits upsampled (trilinear) to the
    output size and soft-argmin (PSMNet's own full-resolution regression), result copied into
    a memory-mapped file.
    """
    from smdnets.backbones.psm_blocks import soft_argmin, upsample_logits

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
    # warm-up (lazy initialisation, oneDNN primitives of the backbone) on an 8x8 output, so
    # that the timed calls measure steady-state work; the memory baseline is taken after it
    model.predict(left, right, out_size=(8, 8), chunk=chunk, keys=["disparity"])
    base = rss_anon_bytes()
    times = []
    with PeakRSS() as peak:
        for _ in range(repeats):
            start = time.perf_counter()
            if method == "smd":
                model.predict(left, right, scale=float(scale), chunk=chunk, outputs=mm)
            else:
                with torch.inference_mode():
                    cost = model.backbone(left, right).features[0]
                    disp = soft_argmin(upsample_logits(cost, max_disp, tuple(out_size)))
                    mm["disparity"][...] = disp.numpy()
                    del cost, disp
            times.append(time.perf_counter() - start)
    finite = bool(np.isfinite(mm["disparity"][0, :: max(1, out_size[0] // 64)]).all())
    for k in list(mm):
        mm[k].flush()
        del mm[k]
    for p in folder.glob(f"{method}_{scale}_*.npy"):
        p.unlink()
    return {"times": times, "peak_anon": peak.peak, "base_anon": base,
            "ru_maxrss": ru_maxrss_bytes(), "out_size": list(out_size), "finite": finite,
            "keys": keys}  # fmt: skip


def _plot_memory_time(df: pd.DataFrame, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    styles = {"smd": ("C0", "o", "SMD head, chunk 65536, memmap outputs"),
              "smd chunk=": ("C2", "^", "SMD head, chunk {chunk}, memmap outputs"),
              "original": ("C3", "s", "original: cost volume upsampled + soft-argmin")}  # fmt: skip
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
            ax1.plot(sel["out_mpx"], sel["ru_maxrss_mib"], ls=":", color=color,
                     label="SMD, ru_maxrss (incl. mapped output pages)")  # fmt: skip
    ax1.set(xscale="log", xlabel="output pixels (Mpx)", ylabel="peak memory (MiB)",
            title="peak resident memory (fresh process)")  # fmt: skip
    ax1.set_ylim(bottom=0)
    ax2.set(xscale="log", yscale="log", xlabel="output pixels (Mpx)", ylabel="time (s)",
            title="time (median)")  # fmt: skip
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
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _chunk_sweep(ctx, in_size, max_disp, hidden) -> list[dict]:
    """In-process, interleaved: SMDNet.predict time at x4 for several ``chunk`` sizes."""
    model, left, right = _predict_model(in_size, max_disp, hidden)
    chunks = ctx.pick((4096, 8192, 16384, 65536), (8192, 16384, 65536), (1024, 65536))
    model.predict(left, right, out_size=(8, 8))
    fns = {c: (lambda c=c: model.predict(left, right, scale=4.0, chunk=c)) for c in chunks}
    times = interleave(fns, ctx.pick(3, 3, 1))
    ho, wo = 4 * in_size[0], 4 * in_size[1]
    ref = _med(times[65536])
    rows = []
    for c, t in times.items():
        rows.append({"method": f"sweep chunk={c}", "chunk": c, "scale": 4.0,
                     "out_size": f"{ho}x{wo}", "out_mpx": ho * wo / 1e6, "median_s": _med(t),
                     "min_s": min(t), "repeats": len(t), "s_per_mpx": _med(t) / (ho * wo / 1e6),
                     "note": f"time / time(chunk 65536) = {_med(t) / ref:.2f}"})  # fmt: skip
    return rows


def bench_predict(ctx):
    """Time and peak memory of SMDNet.predict vs output scale, against the original upsampling."""
    from smdnets.report import claim_constant_memory

    in_size = ctx.pick((540, 960), (64, 128), (32, 64))
    scales = ctx.pick((1, 2, 2.5, 4, 8, 16), (1, 2, 2.5, 4, 8, 16), (1, 2))
    max_disp = 64
    hidden = ctx.pick(_CPU_HIDDEN, _CPU_HIDDEN, (32, 16))
    chunk = 65536
    budget = ctx.pick(8, 3, 0.5) * 2**30  # largest estimated original volume to run (bytes)
    folder = _scratch(ctx, "predict")
    # second SMD series: a chunk that the x1 output fills exactly (quick mode) or 16384, so
    # that every scale runs full chunks (the default 65536 is not filled by a small x1 output)
    small = min(16384, in_size[0] * in_size[1])
    series = [("smd", chunk), (f"smd chunk={small}", small), ("original", chunk)]
    rows = []
    for method, ck in series:
        # quick mode: the default-chunk series at 3 scales only (each scale = a fresh process)
        three = [x for x in scales if x in (1, 4, max(scales))]
        todo = three if method == "smd" and ctx.quick else scales
        for s in todo:
            ho, wo = round(in_size[0] * s), round(in_size[1] * s)
            px = ho * wo
            row = {"method": method, "chunk": ck, "scale": float(s), "out_size": f"{ho}x{wo}",
                   "out_mpx": px / 1e6}  # fmt: skip
            est = 3 * max_disp * px * 4  # logits + softmax + product, float32
            if method == "original" and est > budget:
                row.update(median_s=math.nan, note=f"skipped: est. {est / 2**30:.1f} GiB volume")
                rows.append(row)
                continue
            reps = 1 if px > 2e6 or ctx.quick else 3
            res = run_child("smdnets.bench_cases:child_predict", {
                "in_size": list(in_size), "scale": s, "max_disp": max_disp,
                "hidden": list(hidden), "chunk": ck, "repeats": reps, "folder": str(folder),
                "method": method.split()[0]}, threads=ctx.threads)  # fmt: skip
            t = _med(res["times"])
            row.update(
                median_s=t, min_s=min(res["times"]), repeats=len(res["times"]),
                s_per_mpx=t / (px / 1e6), peak_anon_mib=_mib(res["peak_anon"]),
                base_anon_mib=_mib(res["base_anon"]),
                delta_anon_mib=_mib(res["peak_anon"] - res["base_anon"]),
                ru_maxrss_mib=_mib(res["ru_maxrss"]), finite=res["finite"],
                outputs="+".join(res["keys"]), note="",
            )  # fmt: skip
            rows.append(row)
    rows += _chunk_sweep(ctx, in_size, max_disp, hidden)
    df = pd.DataFrame(rows)
    for method, _ in series:
        sel = (df["method"] == method) & (df["scale"] == 1.0)
        if sel.any() and "peak_anon_mib" in df:
            mine = df["method"] == method
            ref = df.loc[sel, "peak_anon_mib"].iloc[0]
            df.loc[mine, "vs_x1"] = df.loc[mine, "peak_anon_mib"] / ref
    smd = df[df["method"] == "smd"].set_index("scale")
    smd_small = df[df["method"] == f"smd chunk={small}"].set_index("scale")

    def claim_of(frame, column):
        return claim_constant_memory({float(k): float(v) for k, v in frame[column].items()})

    claim, claim_delta = claim_of(smd, "peak_anon_mib"), claim_of(smd, "delta_anon_mib")
    claim_small = claim_of(smd_small, "peak_anon_mib")
    top = max(scales)
    second = sorted(scales)[-2]
    lin = smd_small.loc[top, "s_per_mpx"] / smd_small.loc[second, "s_per_mpx"]
    plot = ctx.out_dir / "bench_memory_time.png"
    _plot_memory_time(df, plot, f"tiny PSM + SMD head {hidden}, input {in_size[0]}x{in_size[1]}, "
                      f"{ctx.threads} threads ({ctx.mode} mode)")  # fmt: skip
    notes = [
        f"input {in_size[0]}x{in_size[1]}, tiny PSMNet (max_disp {max_disp}) + SMDHead{hidden}, "
        f"chunk {chunk} points, untrained weights; outputs {smd['outputs'].iloc[0]} written into "
        "np.lib.format.open_memmap files; one FRESH process per (method, scale).",
        "peak_anon = peak anonymous RSS (heap+tensors, sampled every 2 ms) of the whole process "
        "(python + torch + model + prediction); delta_anon = peak minus the RSS before predict; "
        "ru_maxrss also counts the pages of the memory-mapped outputs it wrote.",
        f"constant-memory claim (report.claim_constant_memory on peak_anon): held={claim.held}; "
        f"{claim.evidence}",
        f"  on delta_anon (working memory of predict only): held={claim_delta.held}; "
        f"{claim_delta.evidence}",
        f"  with chunk={small} (full chunks at every scale): held={claim_small.held}; "
        f"{claim_small.evidence}",
        f"time linearity (chunk={small}): s/Mpx at x{top:g} / s/Mpx at x{second:g} = {lin:.2f}",
        "original = PSMNet's own full-resolution output computed at the output size "
        "(trilinear upsampling of the cost logits to (max_disp, H_out, W_out) + soft-argmin); "
        f"skipped where the estimated volume exceeds {budget / 2**30:.0f} GiB.",
        "rows 'sweep chunk=C': SMDNet.predict at x4 with chunk C, same process, interleaved "
        "(the default chunk of SMDNet.predict is 65536).",
        f"plot: {plot}",
    ]
    ctx.claim_memory = {"chunk": chunk, "claim": claim, f"chunk={small}": claim_small}
    return df, notes


# =============================================================================================
# 3. training cost vs GT resolution


def _cpu_frame(in_size, seed=0):
    """A rendered synthetic frame (cpu profile look) at input size ``in_size``, GT x4."""
    from smdnets.data.synthetic import make_frame, resolve_config

    cfg = resolve_config("cpu", input_size=tuple(in_size), seed=seed)
    fr = make_frame(cfg, "train", 0)
    left = torch.from_numpy(fr["input0"]).permute(2, 0, 1).float().div(255).unsqueeze(0)
    right = torch.from_numpy(fr["input1"]).permute(2, 0, 1).float().div(255).unsqueeze(0)
    disp4 = torch.from_numpy(np.ascontiguousarray(fr["disp0"], dtype=np.float32)) / cfg["gt_scale"]
    return left, right, disp4, cfg["gt_scale"]


def _train_gt_rows(left, right, gts, in_size, n, hidden, repeats) -> list[dict]:
    """Interleaved step and sampling times for each GT scale of ``gts`` (one head config)."""
    from smdnets.backbones import create_backbone
    from smdnets.head import SMDHead
    from smdnets.mixture import bimodal_log_prob
    from smdnets.model import SMDNet
    from smdnets.sampling import dda_points

    torch.manual_seed(0)
    bb = create_backbone("psm", width="tiny", max_disp=64)
    model = SMDNet(bb, SMDHead(bb.feature_dim, hidden=hidden, max_disp=64.0)).train()
    gen = torch.Generator().manual_seed(0)

    def sample(scale):
        disp, valid = gts[scale]
        coords, values = dda_points(disp, n, rho=10, valid=valid, generator=gen)
        return coords / scale, values

    def step(scale):
        coords, values = sample(scale)
        params = model(left, right, coords.unsqueeze(0))
        loss = -bimodal_log_prob(values.unsqueeze(0), params).mean()
        model.zero_grad(set_to_none=True)
        loss.backward()

    fns = {f"step{s}": (lambda s=s: step(s)) for s in gts}
    fns.update({f"sample{s}": (lambda s=s: sample(s)) for s in gts})
    times = interleave(fns, repeats)
    rows = []
    for s, (disp, _) in gts.items():
        rows.append({
            "gt_scale": s, "gt_size": f"{disp.shape[0]}x{disp.shape[1]}",
            "input": f"{in_size[0]}x{in_size[1]}", "points": n, "hidden": str(hidden),
            "step_median_s": _med(times[f"step{s}"]), "step_min_s": min(times[f"step{s}"]),
            "sampling_median_s": _med(times[f"sample{s}"]),
            "ratio_vs_x1": _med(times[f"step{s}"]) / _med(times["step1"]),
        })  # fmt: skip
    return rows


def bench_train_gt(ctx):
    """One training step (DDA sampling + forward + backward + NLL) with GT at x1 and x4."""
    from smdnets.builders import gt_at_input

    in_size = ctx.pick((128, 256), (64, 128), (32, 64))
    configs = ctx.pick([(2048, _CPU_HIDDEN), (50_000, _PAPER_HIDDEN)], [(2048, _CPU_HIDDEN)],
                       [(256, (32, 16))])  # fmt: skip
    repeats = ctx.pick(7, 5, 1)
    left, right, disp4, f = _cpu_frame(in_size)
    valid4 = torch.isfinite(disp4) & (disp4 > 0)
    disp1, valid1 = gt_at_input(disp4, valid4, in_size)
    gts = {1: (disp1, valid1), f: (disp4, valid4)}
    rows = []
    for n, hidden in configs:
        rows += _train_gt_rows(left, right, gts, in_size, n, hidden, repeats)
    notes = [
        "step = dda_points(GT, N, rho=10) + SMDNet forward at the N points + bimodal NLL "
        "(Eq. 8 via mixture.bimodal_log_prob) + backward; tiny PSMNet (max_disp 64), batch 1, "
        "a rendered synthetic frame (cpu-profile look); GT x1 = x4 GT nearest-sampled at the "
        "input pixel centres (builders.gt_at_input, as the low-res GT of Table 3).",
        f"medians of {repeats} interleaved repeats (x1, x4, x1, x4, ...) after a warm-up.",
        "ratio_vs_x1 ~ 1: only the point sampling sees the GT size; the network sees N points.",
    ]
    return pd.DataFrame(rows), notes


# =============================================================================================
# 4. sampling and metrics at 4K vs per-pixel reference implementations


def _ref_band(gt: np.ndarray, valid: np.ndarray, pixels, rho: int, thr: float) -> list[bool]:
    """Per-pixel reference of DDA's region test: is a boundary pixel in the rho x rho window?"""
    h, w = gt.shape
    lo = rho // 2

    def is_boundary(i, j):
        if not valid[i, j]:
            return False
        for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            y, x = i + di, j + dj
            if 0 <= y < h and 0 <= x < w and valid[y, x] and abs(gt[y, x] - gt[i, j]) > thr:
                return True
        return False

    out = []
    for i, j in pixels:
        hit = False
        if valid[i, j]:
            for y in range(max(0, i - lo), min(h, i - lo + rho)):
                for x in range(max(0, j - lo), min(w, j - lo + rho)):
                    if is_boundary(y, x):
                        hit = True
                        break
                if hit:
                    break
        out.append(hit)
    return out


def _ref_is_edge(gt, valid, pixels, thr):
    """Per-pixel reference of boundary_mask at the given pixels (4-connected jumps)."""
    h, w = gt.shape
    out = []
    for i, j in pixels:
        e = False
        if valid[i, j]:
            for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                y, x = i + di, j + dj
                if 0 <= y < h and 0 <= x < w and valid[y, x] and abs(gt[y, x] - gt[i, j]) > thr:
                    e = True
                    break
        out.append(e)
    return out


def _ref_see(pred, gt, valid, pixels, k):
    """Per-edge-pixel reference of SEE_k: min over the valid k x k GT window of |gt(q)-pred(p)|."""
    h, w = gt.shape
    r = k // 2
    out = []
    for i, j in pixels:
        best = math.inf
        for y in range(i - r, i + r + 1):
            for x in range(j - r, j + r + 1):
                if 0 <= y < h and 0 <= x < w and valid[y, x]:
                    best = min(best, abs(float(gt[y, x]) - float(pred[i, j])))
        out.append(best)
    return out


def _ref_entropy(mu1, b1, mu2, b2, pi, step_frac=0.01) -> float:
    """Per-pixel reference entropy: trapezoid of -p log p on a fine grid (step min(b)/100)."""
    lo = min(mu1 - 40 * b1, mu2 - 40 * b2)
    hi = max(mu1 + 40 * b1, mu2 + 40 * b2)
    d = np.arange(lo, hi, step_frac * min(b1, b2), dtype=np.float64)
    p = pi / (2 * b1) * np.exp(-np.abs(d - mu1) / b1) + (1 - pi) / (2 * b2) * np.exp(
        -np.abs(d - mu2) / b2
    )
    f = -p * np.log(np.maximum(p, 1e-300))
    trapezoid = getattr(np, "trapezoid", None) or np.trapz  # noqa: NPY201 (numpy < 2)
    return float(trapezoid(f, d))


def random_mixture(h: int, w: int, seed: int = 0):
    """Bimodal MixtureParams (h, w) like a network's output: most pixels have overlapping modes.

    mu1 ~ U(0, 192) px; 60 % of pixels mu2 = mu1 + N(0, 2), 40 % mu2 ~ U(0, 192);
    b1, b2 ~ U(0.5, 5) px; pi ~ U(0.05, 0.95).
    """
    from smdnets.mixture import MixtureParams

    g = torch.Generator().manual_seed(seed)
    n = h * w
    mu1 = torch.rand(n, generator=g) * 192
    far = torch.rand(n, generator=g) < 0.4
    mu2 = torch.where(far, torch.rand(n, generator=g) * 192, mu1 + 2 * torch.randn(n, generator=g))
    b1 = 0.5 + 4.5 * torch.rand(n, generator=g)
    b2 = 0.5 + 4.5 * torch.rand(n, generator=g)
    pi = 0.05 + 0.9 * torch.rand(n, generator=g)
    return MixtureParams(*(t.view(h, w) for t in (mu1, b1, mu2, b2, pi)))


def bench_sampling(ctx):
    """dda_points at 2048x1536, SEE and entropy at 4K, vs per-pixel Python references."""
    from smdnets.metrics import soft_edge_error
    from smdnets.mixture import entropy
    from smdnets.sampling import boundary_mask, dda_points, dilate

    repeats = ctx.pick(5, 3, 1)
    rows = []
    rng = random.Random(0)
    # --- dda_points
    dh, dw = ctx.pick((1536, 2048), (1536, 2048), (96, 128))
    n = ctx.pick(50_000, 50_000, 1000)
    gt = piecewise_disparity(dh, dw, seed=1)
    gt_t = torch.from_numpy(gt)
    gen = torch.Generator().manual_seed(0)
    t_dda = interleave({"dda": lambda: dda_points(gt_t, n, rho=10, generator=gen)}, repeats)["dda"]
    coords, _ = dda_points(gt_t, n, rho=10, generator=gen)
    valid = np.isfinite(gt)
    band = (dilate(boundary_mask(gt_t, 1.0), 10) & torch.from_numpy(valid)).numpy()
    cols, rws = coords[:, 0].long().numpy(), coords[:, 1].long().numpy()
    frac = float(band[rws, cols].mean())
    m = ctx.pick(2000, 1000, 100)
    pix = [(rng.randrange(dh), rng.randrange(dw)) for _ in range(m)]
    pix[: m // 4] = [tuple(p) for p in np.argwhere(band)[: m // 4]]  # include band pixels
    start = time.perf_counter()
    ref = _ref_band(gt, valid, pix, 10, 1.0)
    t_px = (time.perf_counter() - start) / m
    t_draw = time.perf_counter()
    flat_band = np.flatnonzero(band).tolist()
    flat_rest = np.flatnonzero(~band & valid).tolist()
    _ = [rng.choice(flat_band) for _ in range(n // 2)]
    _ += [rng.choice(flat_rest) for _ in range(n - n // 2)]
    t_draw = time.perf_counter() - t_draw
    agree = all(bool(band[i, j]) == r for (i, j), r in zip(pix, ref))
    ref_total = t_px * dh * dw + t_draw
    rows.append({"op": f"dda_points N={n} rho=10", "size": f"{dw}x{dh}", "impl": "vectorized",
                 "median_s": _med(t_dda), "ref_s": ref_total,
                 "ref_measured_on": f"{m} px, extrapolated x{dh * dw / m:.0f} (+ Python draw)",
                 "speedup": ref_total / _med(t_dda), "max_abs_diff": 0.0 if agree else 1.0,
                 "agree": f"band test equal on {m} px: {agree}; band fraction {frac:.3f} "
                 "(target 0.5)"})  # fmt: skip
    # --- SEE_3 on a 4K map
    sh, sw = ctx.pick((2160, 3840), (1080, 1920), (90, 160))
    gt = piecewise_disparity(sh, sw, objects=32, seed=2)
    valid = np.ones_like(gt, dtype=bool)
    valid[: sh // 20, : sw // 20] = False  # an invalid corner
    prng = np.random.default_rng(3)
    pred = (gt + prng.normal(0, 0.5, gt.shape)).astype(np.float32)
    gt_t, pred_t, valid_t = (torch.from_numpy(a) for a in (gt, pred, valid))
    t_see = interleave({"see": lambda: soft_edge_error(pred_t, gt_t, k=3, valid_mask=valid_t)},
                       repeats)["see"]  # fmt: skip
    per_edge = soft_edge_error(pred_t, gt_t, k=3, valid_mask=valid_t, reduction="none").numpy()
    edges = (boundary_mask(gt_t, 1.0, valid_t) & valid_t).numpy()
    edge_idx = np.argwhere(edges)
    m_px = ctx.pick(20_000, 10_000, 500)
    pix = [(rng.randrange(sh), rng.randrange(sw)) for _ in range(m_px)]
    start = time.perf_counter()
    ref_edges = _ref_is_edge(gt, valid, pix, 1.0)
    t_edge_px = (time.perf_counter() - start) / m_px
    m_e = min(len(edge_idx), ctx.pick(5000, 2000, 200))
    sel = np.sort(np.random.default_rng(4).choice(len(edge_idx), m_e, replace=False))
    start = time.perf_counter()
    ref_vals = _ref_see(pred, gt, valid, [tuple(p) for p in edge_idx[sel]], 3)
    t_see_px = (time.perf_counter() - start) / max(1, m_e)
    diff = float(np.max(np.abs(np.asarray(ref_vals) - per_edge[sel]))) if m_e else 0.0
    edge_ok = all(bool(edges[i, j]) == e for (i, j), e in zip(pix, ref_edges))
    ref_total = t_edge_px * sh * sw + t_see_px * len(edge_idx)
    rows.append({"op": "soft_edge_error k=3", "size": f"{sw}x{sh}", "impl": "vectorized",
                 "median_s": _med(t_see), "ref_s": ref_total,
                 "ref_measured_on": f"edge test {m_px} px + window {m_e} of {len(edge_idx)} "
                 "edge px, extrapolated", "speedup": ref_total / _med(t_see),
                 "max_abs_diff": diff, "agree": f"edge test equal: {edge_ok}; SEE values "
                 f"max diff {diff:.1e}"})  # fmt: skip
    # --- entropy on a 4K map
    eh, ew = ctx.pick((2160, 3840), (1080, 1920), (90, 160))
    params = random_mixture(eh, ew)
    t_ent = interleave({"ent": lambda: entropy(params)}, ctx.pick(3, 1, 1), warmup=0)["ent"]
    h_map = entropy(params) if ctx.smoke else None
    m_ent = ctx.pick(200, 100, 10)
    flat = [rng.randrange(eh * ew) for _ in range(m_ent)]
    fields = [t.reshape(-1) for t in (params.mu1, params.b1, params.mu2, params.b2, params.pi)]
    start = time.perf_counter()
    ref_h = [_ref_entropy(*(float(f[i]) for f in fields)) for i in flat]
    t_ent_px = (time.perf_counter() - start) / m_ent
    if h_map is None:
        from smdnets.mixture import MixtureParams

        sub = MixtureParams(*(f[flat] for f in fields))
        ours = entropy(sub).numpy()
    else:
        ours = h_map.reshape(-1)[flat].numpy()
    diff = float(np.max(np.abs(np.asarray(ref_h) - ours)))
    ref_total = t_ent_px * eh * ew
    rows.append({"op": "mixture.entropy (bimodal)", "size": f"{ew}x{eh}", "impl": "vectorized",
                 "median_s": _med(t_ent), "ref_s": ref_total,
                 "ref_measured_on": f"{m_ent} px, extrapolated x{eh * ew / m_ent:.0f}",
                 "speedup": ref_total / _med(t_ent), "max_abs_diff": diff,
                 "agree": f"max |h - h_ref| {diff:.1e} nats on {m_ent} px"})  # fmt: skip
    notes = [
        "vectorized = the package function (median of repeats); ref_s = straightforward Python "
        "per-pixel loop timed on a random subset and EXTRAPOLATED per pixel (not run in full).",
        "dda reference: per-pixel band test (any 4-connected GT jump > 1 px inside the rho x "
        "rho window) + Python random.choice draws; SEE reference: per-pixel edge test on all "
        "pixels (extrapolated) + per-edge-pixel window minimum over the edge pixels "
        "(extrapolated); entropy reference: per-pixel numpy trapezoid of -p log p on a grid of "
        "step min(b)/100 over mu +- 40 b.",
        "maps: procedural piecewise-planar disparities (rectangles, discs, thin bars); entropy "
        "on random bimodal parameters with mostly overlapping modes (random_mixture: the "
        "quadrature is needed for most pixels, the slow case).",
    ]
    if ctx.quick:
        notes.append(f"quick mode: SEE and entropy at {sw}x{sh} (not 3840x2160).")
    return pd.DataFrame(rows), notes


# =============================================================================================
# 5. data loading


def _convert_one():
    """``convert_one`` of data_scripts/convert_unrealstereo4k.py (fallback: same code here)."""
    path = Path(__file__).resolve().parents[1] / "data_scripts" / "convert_unrealstereo4k.py"
    if path.is_file():
        spec = importlib.util.spec_from_file_location("_convert_us4k", path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod.convert_one
    import cv2

    def convert_one(png: Path) -> Path:
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)[..., :3][..., ::-1]
        np.save(png.with_suffix(".npy"), np.ascontiguousarray(img))
        return png.with_suffix(".npy")

    return convert_one


def _write_paper_pairs(root: Path, count: int, size: tuple[int, int]) -> None:
    """``count`` UnrealStereo4K-layout pairs with images AND GT at ``size`` (paper: 2160x3840)."""
    import cv2

    h, w = size
    rng = np.random.default_rng(0)
    frames = []
    for k in range(count):
        disp = piecewise_disparity(h, w, seed=10 + k) * 4  # GT px (x4 of input px)
        for view in (0, 1):
            low = rng.random((h // 8, w // 8, 3), dtype=np.float32)
            img = cv2.resize(low, (w, h)) * 0.7 + rng.random((h, w, 3), dtype=np.float32) * 0.3
            (root / "00000" / f"Image{view}").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "00000" / f"Image{view}" / f"{k:05d}.png"),
                        (img * 255).astype(np.uint8))  # fmt: skip
            (root / "00000" / f"Disp{view}").mkdir(parents=True, exist_ok=True)
            np.save(root / "00000" / f"Disp{view}" / f"{k:05d}.npy", disp)
        frames.append(f"00000/{k:05d}")
    (root / "splits").mkdir(exist_ok=True)
    (root / "splits" / "train.txt").write_text("\n".join(frames) + "\n")


def profile_data(ctx, profile: str, train: int = 8) -> Path:
    """A small synthetic benchmark of ``profile`` (``train`` training pairs), cached per run."""
    from smdnets.data.synthetic import generate_benchmark

    root = _scratch(ctx, f"synthetic-{profile}")
    counts = {"train": train, "val": 0, "test": 2, "ood": 0}
    return generate_benchmark(root, profile=profile, counts=counts, workers=1, progress=False)


def bench_config(ctx, preset: str, profile: str, **changes):
    """``get_preset(preset, profile)`` reading the per-run synthetic data through the loader."""
    from smdnets.config import get_preset, override

    root = profile_data(ctx, profile)
    return override(get_preset(preset, profile), {
        "data.dataset": "unrealstereo4k", "data.root": str(root), "optim.amp": False,
        **changes})  # fmt: skip


def _hand_step(model, batch, optimizer):
    from smdnets.mixture import log_prob

    params = model(batch["left"], batch.get("right"), batch["coords"])
    loss = -log_prob(batch["values"], params).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item()


def _data_vs_step(ctx, profile: str) -> dict:
    """Time to build one training batch of ``profile`` vs one training step on it."""
    from smdnets.builders import build_dataset, build_model
    from smdnets.data import collate

    config = bench_config(ctx, "psm-bimodal-dda10", profile)
    items = build_dataset(config, train=True)
    bs = config.optim.batch_size
    torch.manual_seed(0)
    model = build_model(config).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    draw = iter(range(10**6))

    def get_batch():
        return collate([items[(i % len(items), next(draw))] for i in range(bs)])

    batch = get_batch()
    t = interleave({"data": get_batch, "step": lambda: _hand_step(model, batch, opt)},
                   ctx.pick(5, 3, 1))  # fmt: skip
    td, ts = _med(t["data"]), _med(t["step"])
    return {"what": f"training batch (B={bs}, N={config.sampling.n_points})",
            "format": "png", "profile": profile,
            "shape": f"crop {config.data.crop[0]}x{config.data.crop[1]}, GT x4",
            "median_s": td, "pairs_per_s": bs / td, "step_s": ts,
            "data_over_step": td / ts}  # fmt: skip


def bench_data(ctx):
    """UnrealStereo4K loader pairs/s at paper size (PNG vs NPY) and data vs step time."""
    from smdnets.data import create_dataset

    repeats = ctx.pick(3, 2, 1)
    count = ctx.pick(4, 2, 1)
    size = ctx.pick((2160, 3840), (2160, 3840), (216, 384))
    root = _scratch(ctx, "paper-size")
    _write_paper_pairs(root, count, size)
    convert = _convert_one()
    for png in sorted(root.glob("*/Image*/*.png")):
        convert(png)
    rows = []
    loaders = {fmt: create_dataset("unrealstereo4k", root, "train", image_format=fmt,
                                   input_scale=0.25) for fmt in ("png", "npy")}  # fmt: skip

    def load_all(ds):
        return lambda: [ds[i] for i in range(len(ds))]

    times = interleave({fmt: load_all(ds) for fmt, ds in loaders.items()}, repeats)
    s0 = loaders["npy"][0]
    shape = f"img {s0.left.shape[-1]}x{s0.left.shape[-2]}, "
    shape += f"GT {s0.disp.shape[-1]}x{s0.disp.shape[-2]}"
    for fmt in loaders:
        t = _med(times[fmt]) / count
        rows.append({"what": "UnrealStereo4K loader, paper size", "format": fmt,
                     "profile": "paper", "shape": shape, "median_s": t, "pairs_per_s": 1 / t,
                     "speedup_vs_png": _med(times["png"]) / _med(times[fmt])})  # fmt: skip
    # tiny / cpu: training items (crop, augment, flips, point sampling) vs one training step
    for profile in ctx.pick(("tiny", "cpu"), ("tiny", "cpu"), ("tiny",)):
        rows.append(_data_vs_step(ctx, profile))
    notes = [
        f"paper size: {count} pairs written in the UnrealStereo4K layout, images AND GT at "
        f"{size[1]}x{size[0]} (PNG), read with input_scale=0.25 (area resize to "
        f"{size[1] // 4}x{size[0] // 4}), Disp0+Disp1 .npy; npy = "
        "data_scripts/convert_unrealstereo4k.py format (uint8 RGB .npy). Warm page cache.",
        "training batch = TrainItems of the preset psm-bimodal-dda10 (crop, chromatic aug, "
        "flips, DDA points) on synthetic data of the profile, collated; step_s = forward + "
        "backward + Adam step of the same preset (hand loop, batch reused), interleaved.",
        "data_over_step > 1 would mean input-bound with num_workers=0 (the tiny/cpu default).",
    ]
    return pd.DataFrame(rows), notes


# =============================================================================================
# 6. end-to-end training and inference


def _e2e_row(ctx, config, run_dir, warm: int, steps: int, reps: int) -> dict:
    """Training it/s (fit, else a hand loop) and inference ms of one preset/profile."""
    from smdnets.builders import build_dataset, build_model
    from smdnets.data import collate

    row: dict = {}
    try:
        from smdnets.train import fit

        fit(config, run_dir, progress=False, max_steps=warm)
        summary = fit(config, run_dir, progress=False, max_steps=warm + steps)
        row.update(via="train.fit", it_per_s=summary["steps_per_second"],
                   s_per_it=1 / summary["steps_per_second"])  # fmt: skip
    except Exception as exc:  # fit not usable (yet): hand loop over the builders
        torch.manual_seed(0)
        model = build_model(config).train()
        opt = torch.optim.Adam(model.parameters(), lr=config.optim.lr)
        items = build_dataset(config, train=True)
        bs = config.optim.batch_size
        draw = iter(range(10**6))

        def one_step():
            b = collate([items[(i % len(items), next(draw))] for i in range(bs)])
            _hand_step(model, b, opt)

        t = interleave({"s": one_step}, steps, warmup=warm)["s"]
        row.update(via=f"hand loop (fit: {type(exc).__name__}: {str(exc)[:60]})",
                   it_per_s=1 / _med(t), s_per_it=_med(t))  # fmt: skip
    # inference at the profile's input size (one pair), x1 and x4 (GT resolution)
    torch.manual_seed(0)
    model = build_model(config).eval()
    sample = build_dataset(config, split="test")[0]
    left, right = sample.left.unsqueeze(0), sample.right.unsqueeze(0)
    t = interleave({
        "x1": lambda: model.predict(left, right, scale=1.0),
        "x4": lambda: model.predict(left, right, scale=4.0),
        "orig": lambda: model.predict_original(left, right),
    }, reps)  # fmt: skip
    row.update(input=f"{left.shape[-2]}x{left.shape[-1]}",
               infer_ms_x1=1e3 * _med(t["x1"]), infer_ms_x4=1e3 * _med(t["x4"]),
               infer_ms_original=1e3 * _med(t["orig"]))  # fmt: skip
    return row


def bench_e2e(ctx):
    """Training iterations/s per backbone and profile (smdnets.train.fit), inference ms/pair."""
    backbones = {"unet": "unet-bimodal-random", "psm": "psm-bimodal-dda10",
                 "hsm": "hsm-bimodal-dda10"}  # fmt: skip
    profiles = ctx.pick(("tiny", "cpu"), ("tiny", "cpu"), ("tiny",))
    warm, steps = ctx.pick(2, 1, 1), ctx.pick(10, 3, 1)
    reps = ctx.pick(5, 3, 1)
    rows = []
    for profile in profiles:
        for name, preset in backbones.items():
            if ctx.smoke and name != "psm":
                continue
            config = bench_config(ctx, preset, profile, **{"optim.ckpt_every": 10**6,
                                                           "optim.log_every": 10**6})  # fmt: skip
            run_dir = _scratch(ctx, f"run-{preset}-{profile}")
            row = {"backbone": name, "profile": profile, "preset": preset,
                   "batch": config.optim.batch_size, "points": config.sampling.n_points,
                   "crop": f"{config.data.crop[0]}x{config.data.crop[1]}"}  # fmt: skip
            try:
                row.update(_e2e_row(ctx, config, run_dir, warm, steps, reps))
            except Exception as exc:  # report the failure in the table, keep going
                row.update(via=f"error: {type(exc).__name__}: {str(exc)[:120]}")
            rows.append(row)
    notes = [
        f"training: smdnets.train.fit(max_steps) on per-run synthetic data of the profile "
        f"(8 training pairs), {warm} warm-up step(s) in a first call, then {steps} timed steps "
        "in a resumed call (its steps_per_second; data loading with num_workers=0 included); "
        "a hand loop over the builders is used if fit fails (column via).",
        "inference: SMDNet.predict at the test pair's input size, all outputs incl. entropy, x1 "
        "and x4 (the GT resolution); original = predict_original (backbone regression). "
        f"Medians of {reps} interleaved repeats.",
    ]
    return pd.DataFrame(rows), notes
