"""Benchmarks of the data side: sampling and metrics at 4K against their per-pixel reference
implementations, and data loading (conversion, loader) vs a training step.

Part of ``smdnets bench`` (runner: :mod:`smdnets.bench.runner`; shared helpers:
:mod:`smdnets.bench.common`).
"""

from __future__ import annotations

import importlib.util
import math
import random
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from smdnets.bench.common import median_of, piecewise_disparity, random_mixture, scratch_dir
from smdnets.bench.runner import interleave

__all__ = [
    "bench_config",
    "bench_data",
    "bench_sampling",
    "hand_step",
    "profile_data",
]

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


#: (H, W) of the SEE and entropy maps per mode (full, quick, smoke): 4K in a full run.
_MAP_4K = ((2160, 3840), (1080, 1920), (90, 160))


def bench_sampling(ctx):
    """dda_points at 2048x1536, SEE and entropy at 4K, vs per-pixel Python references."""
    repeats = ctx.pick(5, 3, 1)
    rng = random.Random(0)  # one stream, drawn by the three benchmarks in this order
    rows = [_bench_dda(ctx, rng, repeats), _bench_see(ctx, rng, repeats), _bench_entropy(ctx, rng)]
    sh, sw = ctx.pick(*_MAP_4K)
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


def _bench_dda(ctx, rng: random.Random, repeats: int) -> dict:
    """The ``dda_points`` row of :func:`bench_sampling`."""
    from smdnets.boundaries import boundary_mask, dilate
    from smdnets.sampling import dda_points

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
    return {
        "op": f"dda_points N={n} rho=10",
        "size": f"{dw}x{dh}",
        "impl": "vectorized",
        "median_s": median_of(t_dda),
        "ref_s": ref_total,
        "ref_measured_on": f"{m} px, extrapolated x{dh * dw / m:.0f} (+ Python draw)",
        "speedup": ref_total / median_of(t_dda),
        "max_abs_diff": 0.0 if agree else 1.0,
        "agree": f"band test equal on {m} px: {agree}; band fraction {frac:.3f} (target 0.5)",
    }


def _bench_see(ctx, rng: random.Random, repeats: int) -> dict:
    """The ``soft_edge_error`` row of :func:`bench_sampling` (SEE_3 on a 4K map)."""
    from smdnets.boundaries import boundary_mask
    from smdnets.metrics import soft_edge_error

    sh, sw = ctx.pick(*_MAP_4K)
    gt = piecewise_disparity(sh, sw, objects=32, seed=2)
    valid = np.ones_like(gt, dtype=bool)
    valid[: sh // 20, : sw // 20] = False  # an invalid corner
    prng = np.random.default_rng(3)
    pred = (gt + prng.normal(0, 0.5, gt.shape)).astype(np.float32)
    gt_t, pred_t, valid_t = (torch.from_numpy(a) for a in (gt, pred, valid))
    t_see = interleave(
        {"see": lambda: soft_edge_error(pred_t, gt_t, k=3, valid_mask=valid_t)}, repeats
    )["see"]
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
    return {
        "op": "soft_edge_error k=3",
        "size": f"{sw}x{sh}",
        "impl": "vectorized",
        "median_s": median_of(t_see),
        "ref_s": ref_total,
        "ref_measured_on": f"edge test {m_px} px + window {m_e} of {len(edge_idx)} "
        "edge px, extrapolated",
        "speedup": ref_total / median_of(t_see),
        "max_abs_diff": diff,
        "agree": f"edge test equal: {edge_ok}; SEE values max diff {diff:.1e}",
    }


def _bench_entropy(ctx, rng: random.Random) -> dict:
    """The ``mixture.entropy`` row of :func:`bench_sampling` (bimodal, 4K map)."""
    from smdnets.mixture import entropy

    eh, ew = ctx.pick(*_MAP_4K)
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
    return {
        "op": "mixture.entropy (bimodal)",
        "size": f"{ew}x{eh}",
        "impl": "vectorized",
        "median_s": median_of(t_ent),
        "ref_s": ref_total,
        "ref_measured_on": f"{m_ent} px, extrapolated x{eh * ew / m_ent:.0f}",
        "speedup": ref_total / median_of(t_ent),
        "max_abs_diff": diff,
        "agree": f"max |h - h_ref| {diff:.1e} nats on {m_ent} px",
    }


# =============================================================================================
# 5. data loading


def _convert_one():
    """``convert_one`` of data_scripts/convert_unrealstereo4k.py (fallback: same code here)."""
    path = Path(__file__).resolve().parents[2] / "data_scripts" / "convert_unrealstereo4k.py"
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
            cv2.imwrite(
                str(root / "00000" / f"Image{view}" / f"{k:05d}.png"), (img * 255).astype(np.uint8)
            )
            (root / "00000" / f"Disp{view}").mkdir(parents=True, exist_ok=True)
            np.save(root / "00000" / f"Disp{view}" / f"{k:05d}.npy", disp)
        frames.append(f"00000/{k:05d}")
    (root / "splits").mkdir(exist_ok=True)
    (root / "splits" / "train.txt").write_text("\n".join(frames) + "\n")


def profile_data(ctx, profile: str, train: int = 8, test: int = 2) -> Path:
    """A small synthetic benchmark of ``profile`` (``train`` / ``test`` pairs), cached per run."""
    from smdnets.data.synthetic import generate_benchmark

    # the counts are part of the benchmark's config: one folder per (profile, counts)
    root = scratch_dir(ctx, f"synthetic-{profile}-{train}-{test}")
    counts = {"train": train, "val": 0, "test": test, "ood": 0}
    return generate_benchmark(root, profile=profile, counts=counts, workers=1, progress=False)


def bench_config(ctx, preset: str, profile: str, **changes):
    """``get_preset(preset, profile)`` reading the per-run synthetic data through the loader."""
    from smdnets.engine.config import get_preset, override

    root = profile_data(ctx, profile)
    return override(
        get_preset(preset, profile),
        {"data.dataset": "unrealstereo4k", "data.root": str(root), "optim.amp": False, **changes},
    )


def hand_step(model, batch, optimizer):
    from smdnets.mixture import log_prob

    params = model(batch["left"], batch.get("right"), batch["coords"])
    loss = -log_prob(batch["values"], params).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item()


def _data_vs_step(ctx, profile: str) -> dict:
    """Time to build one training batch of ``profile`` vs one training step on it."""
    from smdnets.data import collate
    from smdnets.engine.builders import build_model
    from smdnets.engine.training_data import build_dataset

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
    t = interleave(
        {"data": get_batch, "step": lambda: hand_step(model, batch, opt)}, ctx.pick(5, 3, 1)
    )
    td, ts = median_of(t["data"]), median_of(t["step"])
    return {
        "what": f"training batch (B={bs}, N={config.sampling.n_points})",
        "format": "png",
        "profile": profile,
        "shape": f"crop {config.data.crop[0]}x{config.data.crop[1]}, GT x4",
        "median_s": td,
        "pairs_per_s": bs / td,
        "step_s": ts,
        "data_over_step": td / ts,
    }


def bench_data(ctx):
    """UnrealStereo4K loader pairs/s at paper size (PNG vs NPY) and data vs step time."""
    from smdnets.data import create_dataset

    repeats = ctx.pick(3, 2, 1)
    count = ctx.pick(4, 2, 1)
    size = ctx.pick((2160, 3840), (2160, 3840), (216, 384))
    root = scratch_dir(ctx, "paper-size")
    _write_paper_pairs(root, count, size)
    convert = _convert_one()
    for png in sorted(root.glob("*/Image*/*.png")):
        convert(png)
    rows = []
    loaders = {
        fmt: create_dataset("unrealstereo4k", root, "train", image_format=fmt, input_scale=0.25)
        for fmt in ("png", "npy")
    }

    def load_all(ds):
        return lambda: [ds[i] for i in range(len(ds))]

    times = interleave({fmt: load_all(ds) for fmt, ds in loaders.items()}, repeats)
    s0 = loaders["npy"][0]
    shape = f"img {s0.left.shape[-1]}x{s0.left.shape[-2]}, "
    shape += f"GT {s0.disp.shape[-1]}x{s0.disp.shape[-2]}"
    for fmt in loaders:
        t = median_of(times[fmt]) / count
        rows.append(
            {
                "what": "UnrealStereo4K loader, paper size",
                "format": fmt,
                "profile": "paper",
                "shape": shape,
                "median_s": t,
                "pairs_per_s": 1 / t,
                "speedup_vs_png": median_of(times["png"]) / median_of(times[fmt]),
            }
        )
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
