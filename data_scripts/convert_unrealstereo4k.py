"""Convert UnrealStereo4K PNG images to the fast ``.npy`` format, and measure the gain.

Decoding a 3840x2160 PNG costs far more than reading the same pixels uncompressed (the
official README recommends converting offline). This script writes, next to every
``<root>/<scene>/Image0|Image1/<frame>.png``, a ``<frame>.npy`` holding the uint8 RGB array
(H, W, 3) (alpha dropped), atomically (temporary file + rename). The loader
(:class:`smdnets.data.UnrealStereo4K`, ``image_format="auto"``) prefers ``.npy`` when present.
The ``.npy`` is larger on disk (24.9 MB per 4K image vs ~10-15 MB PNG).

``--benchmark`` times :func:`smdnets.data.io.read_image` on one paper-size image in both
formats (a given PNG, or a synthetic 3840x2160 textured image when ``--root`` is not given)
and prints the median over ``--repeats`` loads. Examples::

    python data_scripts/convert_unrealstereo4k.py --root data/UnrealStereo4K --workers 8
    python data_scripts/convert_unrealstereo4k.py --benchmark
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from smdnets.data.io import read_image


def convert_one(png: Path, delete_png: bool = False) -> Path:
    """Write ``png`` as a uint8 RGB ``.npy`` beside it (atomic); return the new path."""
    out = png.with_suffix(".npy")
    img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{png}: cannot decode PNG")
    if img.dtype != np.uint8:
        raise ValueError(f"{png}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 2:
        img = img[..., None]
    elif img.shape[2] == 4:
        img = img[..., :3]
    if img.shape[2] == 3:
        img = img[..., ::-1]  # BGR -> RGB
    fd, tmp = tempfile.mkstemp(suffix=".npy", dir=out.parent)
    with os.fdopen(fd, "wb") as f:
        np.save(f, np.ascontiguousarray(img))
    os.replace(tmp, out)
    if delete_png:
        png.unlink()
    return out


def find_pngs(root: Path) -> list[Path]:
    """All ``<scene>/Image0|Image1/*.png`` under ``root``."""
    return sorted(p for v in ("Image0", "Image1") for p in root.glob(f"*/{v}/*.png"))


def paper_size_png(folder: Path, seed: int = 0) -> Path:
    """A 3840x2160 RGB PNG with natural-image-like content (smooth shading + texture + noise)."""
    rng = np.random.default_rng(seed)
    h, w = 2160, 3840
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = 0.5 + 0.25 * np.sin(xx / 97.0) * np.cos(yy / 61.0)
    tex = cv2.resize(rng.random((h // 8, w // 8, 3), dtype=np.float32), (w, h))
    img = np.clip(base[..., None] * 0.6 + tex * 0.35 + rng.normal(0, 0.02, (h, w, 3)), 0, 1)
    path = folder / "paper_size.png"
    cv2.imwrite(str(path), (img * 255).astype(np.uint8))
    return path


def benchmark(png: Path | None, repeats: int = 5) -> dict:
    """Median seconds to load the PNG and its ``.npy`` copy.

    ``png_s`` / ``npy_s``: :func:`read_image` (decode + float32 [0, 1] RGB); ``*_decode_s``: the
    uint8 decode alone (``cv2.imread`` / ``np.load``).
    """
    with tempfile.TemporaryDirectory() as tmp:
        if png is None:
            png = paper_size_png(Path(tmp))
        else:  # work on a copy so that no .npy is left in the dataset
            src, png = Path(png), Path(tmp) / "img.png"
            png.write_bytes(src.read_bytes())
        npy = convert_one(png)
        out = {
            "shape": read_image(png).shape,
            "png_mb": png.stat().st_size / 1e6,
            "npy_mb": npy.stat().st_size / 1e6,
        }
        loaders = {
            "png_s": lambda: read_image(png),
            "npy_s": lambda: read_image(npy),
            "png_decode_s": lambda: cv2.imread(str(png), cv2.IMREAD_UNCHANGED),
            "npy_decode_s": lambda: np.load(npy),
        }
        for key, load in loaders.items():
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                load()
                times.append(time.perf_counter() - t0)
            out[key] = statistics.median(times)
        out["speedup"] = out["png_s"] / out["npy_s"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--root", type=Path, default=None, help="UnrealStereo4K root")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--delete-png", action="store_true", help="remove each PNG after converting")
    ap.add_argument("--benchmark", action="store_true", help="time PNG vs NPY loading")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.benchmark:
        pngs = find_pngs(args.root) if args.root else []
        r = benchmark(pngs[0] if pngs else None, args.repeats)
        print(
            f"read_image on {r['shape']}: PNG {r['png_s'] * 1e3:.0f} ms ({r['png_mb']:.1f} MB), "
            f"NPY {r['npy_s'] * 1e3:.0f} ms ({r['npy_mb']:.1f} MB), speed-up x{r['speedup']:.1f}; "
            f"uint8 decode only: PNG {r['png_decode_s'] * 1e3:.0f} ms, "
            f"NPY {r['npy_decode_s'] * 1e3:.0f} ms"
        )
        return 0
    if args.root is None:
        ap.error("--root is required unless --benchmark")
    pngs = [p for p in find_pngs(args.root) if not p.with_suffix(".npy").exists()]
    if not pngs:
        print("nothing to convert")
        return 0
    with ProcessPoolExecutor(max_workers=args.workers) as ex:
        jobs = ex.map(convert_one, pngs, [args.delete_png] * len(pngs), chunksize=4)
        for _ in tqdm(jobs, total=len(pngs), desc="png->npy"):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
