"""Parameter counts and CPU forward times of every registered backbone (full and tiny widths).

Run as ``smdnets bench --only backbones`` (:func:`bench_backbones`) or on its own::

    python -m smdnets.bench.backbones [--repeats 3] [--threads 2] [--quick]
        [--full-size 256x512] [--tiny-size 64x128] [--out bench_results/backbones.csv]

For each backbone and width it reports the parameter count, the median (and min) over ``repeats``
timed runs after one warm-up of:

- ``fwd``: eval-mode forward under ``torch.inference_mode`` producing the head features only
  (what ``SMDNet.predict`` runs once per image);
- ``fwd_orig``: the same with ``original=True`` (the backbone's own full-resolution disparity);
- ``fwd_bwd`` (tiny width only): training-mode forward + backward of the features and original
  outputs, the per-step backbone cost of the CPU test profile.

Input batches are 1 x C x H x W random images, ``max_disp=192``. The machine is shared: medians of
repeated runs, no conclusions from single timings.
"""

from __future__ import annotations

import argparse
import csv
import platform
import statistics
import time
from pathlib import Path

import pandas as pd
import torch

from smdnets.backbones import count_parameters, create_backbone, list_backbones

__all__ = [
    "bench_backbones",
    "bench_one",
    "main",
]


def _size(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def _round_up(size: tuple[int, int], stride: int) -> tuple[int, int]:
    return tuple(-(-v // stride) * stride for v in size)


def _time(fn, repeats: int) -> tuple[float, float, float]:
    """(median wall s, min wall s, median process CPU s) over ``repeats`` runs after a warm-up.

    CPU seconds (all threads) are less sensitive than wall time to other jobs on a shared machine.
    """
    fn()  # warm-up (allocator, oneDNN primitive caches)
    walls, cpus = [], []
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), min(walls), statistics.median(cpus)


def bench_one(name: str, width: str, size: tuple[int, int], repeats: int, max_disp: int) -> dict:
    """Time one backbone/width; returns a CSV row (times in seconds)."""
    torch.manual_seed(0)
    net = create_backbone(name, width=width, max_disp=max_disp)
    h, w = _round_up(size, net.stride)
    left = torch.rand(1, net.in_channels, h, w)
    right = None if net.mode == "monocular" else torch.rand_like(left)
    row = dict(
        backbone=name,
        width=width,
        params=count_parameters(net),
        feature_dim=net.feature_dim,
        stride=net.stride,
        input=f"1x{net.in_channels}x{h}x{w}",
        max_disp=max_disp,
    )

    net.eval()

    def fwd(original: bool):
        with torch.inference_mode():
            net(left, right, original=original)

    for key, fn in (("fwd", lambda: fwd(False)), ("fwd_orig", lambda: fwd(True))):
        row[f"{key}_median_s"], row[f"{key}_min_s"], row[f"{key}_cpu_s"] = _time(fn, repeats)

    row["fwd_bwd_median_s"] = row["fwd_bwd_min_s"] = row["fwd_bwd_cpu_s"] = float("nan")
    if width == "tiny":
        net.train()

        def step():
            out = net(left, right, original=True)
            tensors = list(out.features) + list(out.disparity or [])
            sum(t.mean() for t in tensors).backward()
            net.zero_grad(set_to_none=True)

        row["fwd_bwd_median_s"], row["fwd_bwd_min_s"], row["fwd_bwd_cpu_s"] = _time(step, repeats)
    return row


def bench_backbones(ctx) -> tuple[pd.DataFrame, list[str]]:
    """``smdnets bench`` entry: every registered backbone, tiny width (quick) or both widths."""
    repeats = ctx.pick(3, 2, smoke=1)
    widths = ("tiny",) if ctx.quick else ("full", "tiny")
    sizes = {"full": (256, 512), "tiny": ctx.pick((64, 128), (64, 128), smoke=(32, 64))}
    rows = [
        bench_one(name, width, sizes[width], repeats, ctx.pick(192, 192, smoke=32))
        for name in list_backbones()
        for width in widths
    ]
    notes = [
        f"median of {repeats} runs after 1 warm-up, {ctx.threads} threads, random 1x3xHxW inputs",
        "fwd: eval forward (features only); fwd_orig: with the backbone's own disparity; "
        "fwd_bwd: training forward + backward (tiny width)",
    ]
    return pd.DataFrame(rows), notes


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--full-size", type=_size, default=(256, 512))
    parser.add_argument("--tiny-size", type=_size, default=(64, 128))
    parser.add_argument("--max-disp", type=int, default=192)
    parser.add_argument("--quick", action="store_true", help="tiny widths only")
    parser.add_argument(
        "--backbones",
        nargs="+",
        action="extend",
        default=None,
        help="default: all registered (repeatable)",
    )
    parser.add_argument("--out", type=Path, default=Path("bench_results/backbones.csv"))
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    names = args.backbones or list_backbones()
    widths = ("tiny",) if args.quick else ("full", "tiny")
    print(
        f"# torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{args.threads} threads, median of {args.repeats} after 1 warm-up"
    )
    header = (
        f"{'backbone':8} {'width':5} {'params':>11} {'fdim':>5} {'input':>14} "
        f"{'fwd s':>8} {'fwd+orig s':>10} {'fwd+bwd s':>9}  (wall median / CPU s)"
    )
    print(header)
    rows = []
    for name in names:
        for width in widths:
            size = args.full_size if width == "full" else args.tiny_size
            row = bench_one(name, width, size, args.repeats, args.max_disp)
            rows.append(row)
            print(
                f"{name:8} {width:5} {row['params']:>11,} {row['feature_dim']:>5} "
                f"{row['input']:>14} {row['fwd_median_s']:>8.3f} "
                f"{row['fwd_orig_median_s']:>10.3f} {row['fwd_bwd_median_s']:>9.3f}  "
                f"cpu {row['fwd_cpu_s']:.3f} / {row['fwd_orig_cpu_s']:.3f} / "
                f"{row['fwd_bwd_cpu_s']:.3f}",
                flush=True,
            )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"# wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
