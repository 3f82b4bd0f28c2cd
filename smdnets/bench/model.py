"""Benchmarks of the model: SMD head throughput (with its Conv1d reference formulation),
training cost vs GT resolution, and end-to-end training and inference per backbone.

Part of ``smdnets bench`` (runner: :mod:`smdnets.bench.runner`; shared helpers:
:mod:`smdnets.bench.common`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import torch
from torch import nn

from smdnets.bench.common import CPU_HIDDEN, PAPER_HIDDEN, median_of, scratch_dir
from smdnets.bench.data import bench_config, hand_step
from smdnets.bench.runner import interleave

__all__ = [
    "ConvCatReference",
    "bench_e2e",
    "bench_head",
    "bench_train_gt",
]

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
    hidden = ctx.pick(PAPER_HIDDEN, PAPER_HIDDEN, (64, 32))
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

    times = interleave(
        {
            "matmul": matmul,
            "fwd_smd": fwd_smd,
            "fwd_ref": fwd_ref,
            "fb_smd": fb_smd,
            "fb_ref": fb_ref,
        },
        repeats,
    )
    # numeric agreement (same weights): outputs, and gradients of the first layer
    with torch.no_grad():
        out_smd = head.raw(x)
        out_ref = ref(xt).transpose(1, 2)
    diff_fwd = float((out_smd - out_ref).abs().max())
    fb_smd()
    fb_ref()
    g_smd, g_ref = head.layers[0].weight.grad, ref.convs[0].weight.grad.squeeze(-1)
    diff_grad = float((g_smd - g_ref).abs().max() / g_ref.abs().max().clamp_min(1e-30))
    mm_rate = mm_flops / median_of(times["matmul"])
    rows = [
        {
            "impl": "torch.matmul",
            "pass": f"({n}x{big.in_features})@({big.in_features}x{big.out_features})",
            "points": n,
            "median_s": median_of(times["matmul"]),
            "min_s": min(times["matmul"]),
            "points_per_s": math.nan,
            "gflops": mm_rate / 1e9,
            "frac_of_matmul": 1.0,
            "ratio_ref_over_smd": math.nan,
            "max_abs_diff": math.nan,
        }
    ]
    for pas, factor in (("fwd", 1.0), ("fwd+bwd", 3.0)):
        key = "fwd" if pas == "fwd" else "fb"
        t_smd = median_of(times[f"{key}_smd"])
        for impl, k in (
            ("SMDHead (Linear, rows)", f"{key}_smd"),
            ("reference (Conv1d + cat)", f"{key}_ref"),
        ):
            t = median_of(times[k])
            rate = factor * fpp * n / t
            rows.append(
                {
                    "impl": impl,
                    "pass": pas,
                    "points": n,
                    "median_s": t,
                    "min_s": min(times[k]),
                    "points_per_s": n / t,
                    "gflops": rate / 1e9,
                    "frac_of_matmul": rate / mm_rate,
                    "ratio_ref_over_smd": t / t_smd,
                    "max_abs_diff": diff_fwd if pas == "fwd" else diff_grad,
                }
            )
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
        rows.append(
            {
                "gt_scale": s,
                "gt_size": f"{disp.shape[0]}x{disp.shape[1]}",
                "input": f"{in_size[0]}x{in_size[1]}",
                "points": n,
                "hidden": str(hidden),
                "step_median_s": median_of(times[f"step{s}"]),
                "step_min_s": min(times[f"step{s}"]),
                "sampling_median_s": median_of(times[f"sample{s}"]),
                "ratio_vs_x1": median_of(times[f"step{s}"]) / median_of(times["step1"]),
            }
        )
    return rows


def bench_train_gt(ctx):
    """One training step (DDA sampling + forward + backward + NLL) with GT at x1 and x4."""
    from smdnets.engine.training_data import gt_at_input

    in_size = ctx.pick((128, 256), (64, 128), (32, 64))
    configs = ctx.pick(
        [(2048, CPU_HIDDEN), (50_000, PAPER_HIDDEN)], [(2048, CPU_HIDDEN)], [(256, (32, 16))]
    )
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
# 6. end-to-end training and inference


def _e2e_row(ctx, config, run_dir, warm: int, steps: int, reps: int) -> dict:
    """Training it/s (fit, else a hand loop) and inference ms of one preset/profile."""
    from smdnets.data import collate
    from smdnets.engine.builders import build_model
    from smdnets.engine.training_data import build_dataset

    row: dict = {}
    try:
        from smdnets.engine.train import fit

        fit(config, run_dir, progress=False, max_steps=warm)
        summary = fit(config, run_dir, progress=False, max_steps=warm + steps)
        row.update(
            via="train.fit",
            it_per_s=summary["steps_per_second"],
            s_per_it=1 / summary["steps_per_second"],
        )
    except Exception as exc:  # fit not usable (yet): hand loop over the builders
        torch.manual_seed(0)
        model = build_model(config).train()
        opt = torch.optim.Adam(model.parameters(), lr=config.optim.lr)
        items = build_dataset(config, train=True)
        bs = config.optim.batch_size
        draw = iter(range(10**6))

        def one_step():
            b = collate([items[(i % len(items), next(draw))] for i in range(bs)])
            hand_step(model, b, opt)

        t = interleave({"s": one_step}, steps, warmup=warm)["s"]
        row.update(
            via=f"hand loop (fit: {type(exc).__name__}: {str(exc)[:60]})",
            it_per_s=1 / median_of(t),
            s_per_it=median_of(t),
        )
    # inference at the profile's input size (one pair), x1 and x4 (GT resolution)
    torch.manual_seed(0)
    model = build_model(config).eval()
    sample = build_dataset(config, split="test")[0]
    left, right = sample.left.unsqueeze(0), sample.right.unsqueeze(0)
    t = interleave(
        {
            "x1": lambda: model.predict(left, right, scale=1.0),
            "x4": lambda: model.predict(left, right, scale=4.0),
            "orig": lambda: model.predict_original(left, right),
        },
        reps,
    )
    row.update(
        input=f"{left.shape[-2]}x{left.shape[-1]}",
        infer_ms_x1=1e3 * median_of(t["x1"]),
        infer_ms_x4=1e3 * median_of(t["x4"]),
        infer_ms_original=1e3 * median_of(t["orig"]),
    )
    return row


def bench_e2e(ctx):
    """Training iterations/s per backbone and profile (``engine.train.fit``), inference ms/pair."""
    backbones = {
        "unet": "unet-bimodal-random",
        "psm": "psm-bimodal-dda10",
        "hsm": "hsm-bimodal-dda10",
    }
    profiles = ctx.pick(("tiny", "cpu"), ("tiny", "cpu"), ("tiny",))
    warm, steps = ctx.pick(2, 1, 1), ctx.pick(10, 3, 1)
    reps = ctx.pick(5, 3, 1)
    rows = []
    for profile in profiles:
        for name, preset in backbones.items():
            if ctx.smoke and name != "psm":
                continue
            config = bench_config(
                ctx, preset, profile, **{"optim.ckpt_every": 10**6, "optim.log_every": 10**6}
            )
            run_dir = scratch_dir(ctx, f"run-{preset}-{profile}")
            row = {
                "backbone": name,
                "profile": profile,
                "preset": preset,
                "batch": config.optim.batch_size,
                "points": config.sampling.n_points,
                "crop": f"{config.data.crop[0]}x{config.data.crop[1]}",
            }
            try:
                row.update(_e2e_row(ctx, config, run_dir, warm, steps, reps))
            except Exception as exc:  # report the failure in the table, keep going
                row.update(via=f"error: {type(exc).__name__}: {str(exc)[:120]}")
            rows.append(row)
    notes = [
        f"training: smdnets.engine.train.fit(max_steps) on per-run synthetic data of the profile "
        f"(8 training pairs), {warm} warm-up step(s) in a first call, then {steps} timed steps "
        "in a resumed call (its steps_per_second; data loading with num_workers=0 included); "
        "a hand loop over the builders is used if fit fails (column via).",
        "inference: SMDNet.predict at the test pair's input size, all outputs incl. entropy, x1 "
        "and x4 (the GT resolution); original = predict_original (backbone regression). "
        f"Medians of {reps} interleaved repeats.",
    ]
    return pd.DataFrame(rows), notes
