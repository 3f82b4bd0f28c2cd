"""Benchmark ``kernels``: metrics, DDA sampling and entropy vs the official approach and the
previous implementation of this package.

Part of ``smdnets bench`` (runner: :mod:`smdnets.bench.runner`; references:
:mod:`smdnets.bench.official` and :mod:`smdnets.bench.reference`). For every kernel three
variants are timed back to back in one process, interleaved (official, previous, new,
official, ...) so that a burst of load from another process hits all of them:

- ``official``: a re-implementation of the official SMD-Nets approach (numpy / OpenCV, see
  :mod:`smdnets.bench.official`);
- ``previous``: this package's code before the rewrite (verbatim copy);
- ``new``: the package's current function.

``ratio_vs_official`` = official seconds / variant seconds (> 1: faster than the official
approach), ``ratio_vs_previous`` likewise; ``target`` is the goal of the issue for the ``new``
row and ``target_met`` says whether this run reached it. Accuracy columns compare the values
(``max_abs_diff_vs_previous``) and, for the entropy, the error against a fine float64
quadrature on sampled pixels. Timings are medians; nothing here asserts a timing.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pandas as pd
import torch

from smdnets.bench import official as off
from smdnets.bench import reference as ref
from smdnets.bench import reference_entropy as ref_h
from smdnets.bench.common import median_of, piecewise_disparity, random_mixture
from smdnets.bench.runner import interleave

__all__ = [
    "bench_kernels",
]

#: maxdisp of the normalised units the official entropy works in (d / maxdisp)
_MAXDISP = 192.0


def _rows(name, size, times, targets, checks, kind="ratio"):
    """Table rows of one kernel from ``{variant: [seconds]}``; ``targets``: new-row goal."""
    med = {k: median_of(v) for k, v in times.items()}
    rows = []
    for variant, sec in med.items():
        row = {
            "name": name,
            "variant": variant,
            "size": size,
            "seconds": sec,
            "min_s": min(times[variant]),
            "repeats": len(times[variant]),
            "ratio_vs_official": med["official"] / sec if "official" in med else math.nan,
            "ratio_vs_previous": med["previous"] / sec if "previous" in med else math.nan,
            "target": "",
            "target_met": "",
        }
        if variant == "new":
            row["target"] = targets
            if kind == "ratio":
                goal = float(targets.split()[-1])
                row["target_met"] = bool(row["ratio_vs_official"] >= goal)
            else:  # "seconds <= x"
                goal = float(targets.split()[-1])
                row["target_met"] = bool(sec <= goal)
        row.update(checks.get(variant, {}))
        rows.append(row)
    return rows


def _metric_inputs(h, w):
    """4K-like GT with an invalid corner, prediction = GT + N(0, 0.5) (float32)."""
    gt = piecewise_disparity(h, w, objects=32, seed=2)
    valid = np.ones_like(gt, dtype=bool)
    valid[: h // 20, : w // 20] = False
    pred = (gt + np.random.default_rng(3).normal(0, 0.5, gt.shape)).astype(np.float32)
    gt0 = np.where(valid, gt, 0).astype(np.float32)  # official convention: GT 0 = invalid
    return gt, pred, valid, gt0


def _bench_epe_bad(ctx, repeats):
    from smdnets import metrics

    h, w = ctx.pick((2160, 3840), (1080, 1920), (90, 160))
    gt, pred, valid, gt0 = _metric_inputs(h, w)
    g, p, v = (torch.from_numpy(a) for a in (gt, pred, valid))

    def official():  # validation(): mask from the GT range, then eval_disp
        mask = np.logical_and(gt0 > 0, gt0 < 1e4)
        return off.official_eval_disp(pred, gt0, mask)

    def previous():
        return [ref.epe(p, g, v)] + [ref.bad(p, g, t, v) for t in (1.0, 2.0, 3.0)]

    def new():  # the package's call for this row: one pass over the maps
        mean, rates = metrics.epe_and_bad(p, g, (1.0, 2.0, 3.0), v)
        return [mean, *rates]

    def four_calls():
        return [metrics.epe(p, g, v)] + [metrics.bad(p, g, t, v) for t in (1.0, 2.0, 3.0)]

    variants = {
        "official": official,
        "previous": previous,
        "new": new,
        "new, 4 calls (epe + 3x bad)": four_calls,
    }
    times = interleave(variants, repeats)
    vo = np.array(official())
    vp, vn, v4 = (np.array([t.item() for t in f()]) for f in (previous, new, four_calls))
    checks = {
        "new": {
            "max_abs_diff_vs_previous": float(np.abs(vn - vp).max()),
            "check": f"EPE {vn[0]:.6f} px, bad1/2/3 {vn[1]:.4f}/{vn[2]:.4f}/{vn[3]:.4f} % "
            "(metrics.epe_and_bad)",
        },
        "new, 4 calls (epe + 3x bad)": {
            "max_abs_diff_vs_previous": float(np.abs(v4 - vp).max()),
            "check": "epe + 3x bad, each streaming the maps",
        },
        "official": {
            "check": f"EPE {vo[0]:.6f} px, bad1/2/3 {vo[1]:.4f}/{vo[2]:.4f}/"
            f"{vo[3]:.4f} % (max |diff| vs new {np.abs(vo - vn).max():.1e})"
        },
    }
    return _rows("epe + bad-1/2/3", f"{w}x{h}", times, "ratio >= 3", checks)


def _bench_paper_metrics(ctx, repeats):
    from smdnets import metrics

    h, w = ctx.pick((2160, 3840), (1080, 1920), (90, 160))
    gt, pred, valid, gt0 = _metric_inputs(h, w)
    g, p, v = (torch.from_numpy(a) for a in (gt, pred, valid))

    def official():  # one image of validation(): eval_disp + eval_edges for SEE3 and SEE5
        mask = np.logical_and(gt0 > 0, gt0 < 1e4)
        out = off.official_eval_disp(pred, gt0, mask)
        return out, [off.official_soft_edge_error(pred, gt0, mask, k) for k in (3, 5)]

    times = interleave(
        {
            "official": official,
            "previous": lambda: ref.paper_metrics(p, g, v),
            "new": lambda: metrics.paper_metrics(p, g, v),
        },
        repeats,
    )
    rn, rp = metrics.paper_metrics(p, g, v), ref.paper_metrics(p, g, v)
    diff = max(abs(rn[k] - rp[k]) for k in rn)
    checks = {
        "new": {
            "max_abs_diff_vs_previous": diff,
            "check": f"EPE {rn['EPE_avg']:.6f}, SEE3 {rn['SEE3_avg']:.6f}, SEE5 "
            f"{rn['SEE5_avg']:.6f}; keys equal: {list(rn) == list(rp)}",
        },
        "official": {
            "check": "eval_disp + 2x eval_edges (SEE3, SEE5) of the official "
            "approach; no sigma columns for SEE"
        },
    }
    return _rows("paper_metrics", f"{w}x{h}", times, "seconds <= 0.4", checks, kind="s")


def _bench_see(ctx, repeats):
    from smdnets import metrics

    h, w = ctx.pick((2160, 3840), (1080, 1920), (90, 160))
    gt, pred, valid, gt0 = _metric_inputs(h, w)
    g, p, v = (torch.from_numpy(a) for a in (gt, pred, valid))

    def official():
        return off.official_soft_edge_error(pred, gt0, np.logical_and(gt0 > 0, gt0 < 1e4), 3)

    times = interleave(
        {
            "official": official,
            "previous": lambda: ref.soft_edge_error(p, g, 3, v),
            "new": lambda: metrics.soft_edge_error(p, g, 3, v),
        },
        repeats,
    )
    en = metrics.soft_edge_error(p, g, 3, v, reduction="none")
    ep = ref.soft_edge_error(p, g, 3, v, reduction="none")
    same = en.shape == ep.shape
    diff = float((en - ep).abs().max()) if same and en.numel() else (0.0 if same else math.inf)
    checks = {
        "new": {
            "max_abs_diff_vs_previous": diff,
            "check": f"SEE3 {en.mean().item():.6f} over {en.numel()} edge px",
        },
        "official": {
            "check": f"SEE3 {official():.6f} (zero-filled border, no validity "
            "test in its edge detector)"
        },
    }
    return _rows("see3 (incl. edges)", f"{w}x{h}", times, "ratio >= 6", checks)


def _bench_dda(ctx, repeats):
    from smdnets.sampling import dda_points

    h, w = ctx.pick((1536, 2048), (1536, 2048), (96, 128))
    n = ctx.pick(50_000, 50_000, 1000)
    gt = piecewise_disparity(h, w, seed=1)
    g = torch.from_numpy(gt)
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    times = interleave(
        {
            "official": lambda: off.official_dda(gt, n, 10, rng=rng),
            "previous": lambda: ref.dda_points(g, n, rho=10, generator=gen),
            "new": lambda: dda_points(g, n, rho=10, generator=gen),
        },
        repeats,
    )
    band = (ref.dilate(ref.boundary_mask(g, 1.0), 10)).numpy()

    def frac(coords):
        return float(band[coords[:, 1].long().numpy(), coords[:, 0].long().numpy()].mean())

    fn = frac(dda_points(g, n, rho=10, generator=gen)[0])
    fp = frac(ref.dda_points(g, n, rho=10, generator=gen)[0])
    pts = off.official_dda(gt, n, 10, rng=rng)
    obands = off.official_boundaries(gt, 1.0, 10)
    fo = float(
        obands[
            np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1),
            np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1),
        ].mean()
    )
    checks = {
        "new": {
            "max_abs_diff_vs_previous": abs(fn - fp),
            "check": f"band fraction {fn:.3f} (previous {fp:.3f}; random draws, "
            "so the diff is of the statistic)",
        },
        "previous": {"check": f"band fraction {fp:.3f}"},
        "official": {"check": f"band fraction {fo:.3f} (own band, rint lookup)"},
    }
    return _rows(f"dda N={n} rho=10", f"{w}x{h}", times, "ratio >= 12", checks)


def _bench_entropy(ctx, repeats):
    from smdnets.mixture import entropy

    h, w = ctx.pick((540, 960), (135, 240), (18, 32))
    params = random_mixture(h, w)
    fields = [t.numpy() for t in (params.mu1, params.b1, params.mu2, params.b2, params.pi)]
    norm = [f / _MAXDISP for f in fields[:4]] + [fields[4]]

    # The official pass over the whole map takes ~30 s: it is split into row blocks that are
    # interleaved with full previous/new runs (block i, previous, new, block i+1, ...), so
    # load bursts hit all three alike; the official time is the SUM of its blocks (one full
    # map, nothing extrapolated), the others are medians over the rounds.
    blocks = np.array_split(np.arange(h), max(1, min(h, repeats)))
    h_off = np.empty((h, w), np.float64)
    times = {"official": [0.0], "previous": [], "new": []}
    with torch.no_grad():
        ref_h.entropy(params), entropy(params)  # warm-up
        for rows in blocks:
            sl = slice(int(rows[0]), int(rows[-1]) + 1)
            start = time.perf_counter()  # normalised units as the official network outputs
            h_off[sl] = off.official_entropy(*(f[sl] for f in norm)) + math.log(_MAXDISP)
            times["official"][0] += time.perf_counter() - start
            for name, fn in (("previous", ref_h.entropy), ("new", entropy)):
                start = time.perf_counter()
                fn(params)
                times[name].append(time.perf_counter() - start)
        h_new, h_prev = entropy(params).numpy(), ref_h.entropy(params).numpy()
    m = ctx.pick(200, 40, 5)
    pick = np.random.default_rng(5).choice(h * w, m, replace=False)
    flat = [f.reshape(-1)[pick].astype(np.float64) for f in fields]
    fine = np.array([off.fine_entropy(*(float(f[i]) for f in flat)) for i in range(m)])
    err = {
        k: float(np.abs(v.reshape(-1)[pick] - fine).max())
        for k, v in (("official", h_off), ("previous", h_prev), ("new", h_new))
    }
    checks = {
        k: {"max_err_vs_fine_nats": e, "check": f"max error {e:.1e} nats on {m} px"}
        for k, e in err.items()
    }
    checks["official"]["check"] += f" (time: sum of {len(blocks)} interleaved row blocks)"
    checks["new"]["max_abs_diff_vs_previous"] = float(np.abs(h_new - h_prev).max())
    checks["new"]["check"] += " (target <= 1e-4)"
    rows = _rows("entropy (bimodal)", f"{w}x{h}", times, "ratio >= 60", checks)
    for row in rows:
        if row["variant"] == "new":
            row["target_met"] = bool(row["target_met"] and err["new"] <= 1e-4)
    return rows


def bench_kernels(ctx):
    """Metrics, DDA and entropy kernels: official approach vs previous vs new, one table."""
    import cv2

    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(ctx.threads)  # OpenCV (official dilation, new CPU dilation) like torch
    repeats = ctx.pick(5, 3, 1)
    load0 = os.getloadavg()
    try:
        rows = []
        for part in (_bench_epe_bad, _bench_paper_metrics, _bench_see, _bench_dda):
            rows += part(ctx, repeats)
        rows += _bench_entropy(ctx, ctx.pick(8, 4, 1))
    finally:
        cv2.setNumThreads(cv_threads)
    load1 = os.getloadavg()
    notes = [
        "variants per kernel timed interleaved in one process (medians); official = "
        "re-implementation of the official SMD-Nets approach (smdnets.bench.official), "
        "previous = this package before the rewrite (verbatim copy), new = current code.",
        f"threads: torch {ctx.threads}, OpenCV {ctx.threads}; numpy elementwise is "
        "single-threaded. Load average before/after: "
        f"{[round(x, 2) for x in load0]} / {[round(x, 2) for x in load1]} (shared machine: "
        "ratios are robust, absolute seconds are not).",
        "official EPE/bad includes building its validity mask from the GT range (as its "
        "validation loop does before eval_disp); new/previous compute validity inside each "
        "call (isfinite(GT) & valid_mask).",
        "entropy: the official pass is split into row blocks interleaved with full previous/new "
        "runs; official seconds = sum of its blocks (the whole map once), previous/new = "
        "medians over the rounds; errors vs a float64 trapezoid with >= 400 nodes per scale on "
        "sampled pixels.",
    ]
    if ctx.quick:
        notes.append("quick mode: metrics at 1920x1080, entropy at 240x135 (not the full sizes).")
    return pd.DataFrame(rows), notes
