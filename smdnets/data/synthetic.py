"""The synthetic stereo benchmark: procedural layered scenes with exact two-view ground truth.

A scene is a list of layers, each a plane in LEFT-view disparity ``d(x, y) = a x + b y + c``
(GT pixels) with a shape (coverage test) and a texture, both evaluated at left-view coordinates
(see :mod:`smdnets.data.textures`): the texture moves with its surface. The left view sees, at
each point, the covering layer of largest disparity (nearer wins). A right-view pixel (x_r, y)
sees layer k at the left abscissa solving ``x_l - d_k(x_l, y) = x_r``, i.e. in closed form
``x_l = (x_r + b y + c) / (1 - a)``; compositing by largest disparity there gives an exact
right view, right GT ``disp1 = d_k(x_l, y) > 0`` and exact occlusions.

Grids and units (half-pixel convention): GT pixel (i, j) covers [j, j+1) x [i, i+1). Images
are rendered at GT resolution (``supersample`` x ``supersample`` samples per GT pixel) and
box-downsampled by the integer ``gt_scale`` f into the network input, so input pixel j covers
GT pixels [f j, f j + f) and ``x_in = x_gt / f``. GT disparities stay at GT resolution and are
stored IN GT PIXELS (``Disp0|Disp1/<frame>.npy`` float32); loaders divide by f = W_gt / w_in.

Variants: ``binocular``; ``monocular`` (the same files; models ignore the right view);
``active`` (grey camera image of a seeded dot pattern projected from the right-camera position,
warped by disparity, modulated by albedo, shadowed where the projector is occluded; ``Image1``
holds the reference pattern, also saved once as ``pattern.png`` / ``pattern_gt.png``).
The ``ood`` split uses other shape/texture families and another disparity range.

On disk: the UnrealStereo4K layout, read by :class:`smdnets.data.UnrealStereo4K`, but images
at the INPUT resolution (the loader infers ``scale = W_gt / w_in = meta.json["gt_scale"]``)::

    <root>/meta.json  manifest.json  splits/{train,val,test,ood}.txt  ("<split>/<frame>" lines)
    <root>/<split>/Image0/<frame>.png   8-bit input-resolution image (RGB; grey for active)
    <root>/<split>/Image1/<frame>.png   right image (active: the reference pattern)
    <root>/<split>/Disp0|Disp1/<frame>.npy  float32 (H, W) GT-resolution disparity, GT px
    <root>/pattern.png  pattern_gt.png  (active only: reference at input / GT resolution)
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import multiprocessing
import os
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm  # text bars everywhere: tqdm.auto warns in kernels without ipywidgets

from smdnets.backbones.base import MODES
from smdnets.files import atomic_write_bytes, atomic_write_json, atomic_write_text

from . import register_dataset
from .sample import StereoSample
from .textures import dot_pattern, sample_scene, shape_inside, texture_rgb
from .unrealstereo4k import UnrealStereo4K

__all__ = [
    "FORMAT_VERSION",
    "MARKER",
    "SPLIT_CODES",
    "SYNTHETIC_PROFILES",
    "SyntheticStereo",
    "UNITS",
    "box_downsample",
    "check_owned",
    "composite",
    "generate_benchmark",
    "is_complete",
    "left_right_check",
    "make_frame",
    "render_scene",
    "resolve_config",
    "shade",
]

SPLIT_CODES = {"train": 0, "val": 1, "test": 2, "ood": 3}


def composite(scene: dict, x: np.ndarray, y: np.ndarray, view: str = "left"):
    """Visible surface at view coordinates (x, y) in GT px (nearer = larger disparity wins).

    Returns: (disp, layer, x_left) with the shape of x: float64 disparity of the visible
    surface (GT px, > 0), int16 layer index, LEFT-view abscissa of the visible point.
    """
    shape = np.shape(x)
    x = np.asarray(x, np.float64).ravel()
    y = np.broadcast_to(np.asarray(y, np.float64), shape).ravel()
    best_d = np.full(x.shape, -np.inf)
    best_k = np.full(x.shape, -1, dtype=np.int16)
    best_xl = x.copy()
    for k, layer in enumerate(scene["layers"]):
        a, b, c = layer["plane"]
        spec = layer["shape"]
        xl = x if view == "left" else (x + b * y + c) / (1.0 - a)
        idx = np.arange(x.size)
        if "bound" in spec:  # only points inside the bounding box can be covered
            (cx, cy), r = spec["center"], spec["bound"]
            idx = np.flatnonzero((np.abs(xl - cx) <= r) & (np.abs(y - cy) <= r))
        xl, yy = xl[idx], y[idx]
        d = a * xl + b * yy + c
        hit = shape_inside(spec, xl, yy) & (d > best_d[idx])
        best_d[idx[hit]], best_k[idx[hit]], best_xl[idx[hit]] = d[hit], k, xl[hit]
    return best_d.reshape(shape), best_k.reshape(shape), best_xl.reshape(shape)


def shade(scene: dict, x, y, view="left", active=None, surface=None):
    """Colour of the visible surface: RGB (..., 3), or grey (..., 1) for the active mode.

    ``active`` = (pattern_seed, cell, width): the camera (left) sees albedo x (ambient + dots),
    dots = pattern at projector abscissa x - d, dark where the projector (right position) is
    occluded or out of its field of view [0, width). ``surface``: composite(...) at (x, y) if
    already computed.
    """
    d, k, xl = composite(scene, x, y, view) if surface is None else surface
    rgb = np.zeros(x.shape + (3,), np.float32)
    order = np.argsort(k, axis=None, kind="stable")
    ends = np.cumsum(np.bincount(k.ravel(), minlength=len(scene["layers"])))
    flat_rgb, flat_xl, flat_y = rgb.reshape(-1, 3), xl.ravel(), y.ravel()
    for i, layer in enumerate(scene["layers"]):  # texture each visible surface once
        idx = order[(ends[i - 1] if i else 0) : ends[i]]
        if len(idx):
            flat_rgb[idx] = texture_rgb(layer["texture"], flat_xl[idx], flat_y[idx])
    if active is None:
        return rgb
    seed, cell, width = active
    albedo = 0.4 + 0.6 * (rgb @ np.array([0.299, 0.587, 0.114], np.float32))
    kp = composite(scene, xp := x - d, y, "right")[1]  # surface the projector lights
    lit = (kp == k) & (xp >= 0) & (xp < width)
    dots = np.where(lit, dot_pattern(xp, y, seed, cell), 0.0)
    return (albedo * (0.25 + 0.75 * dots))[..., None]


def _grid(rows, W, ss):
    """Sample coordinates (rows*ss, W*ss) in GT px: centres of an ss x ss split of each pixel."""
    off = (np.arange(ss) + 0.5) / ss
    ys = (rows[:, None] + off[None, :]).reshape(-1)
    xs = (np.arange(W)[:, None] + off[None, :]).reshape(-1)
    return np.meshgrid(xs, ys)


def render_scene(scene: dict, supersample: int = 2, active=None, max_samples: int = 1 << 20):
    """Render both views and their GT at GT resolution (H, W), row band by row band.

    Args:
        scene: from :func:`smdnets.data.textures.sample_scene`. supersample: samples per GT
            pixel per axis (images).
        active: None, or (pattern_seed, cell GT px, projector width GT px) for the active
            mode. max_samples: bound on the samples held at once (memory).
    Returns: dict: ``image0``/``image1`` float32 (H, W, C) in [0, 1] (active: C = 1, image1 = the
        reference pattern), ``disp0``/``disp1`` float32 (H, W) GT px at pixel centres,
        ``layer0``/``layer1`` int16 (H, W) visible layer ids.
    """
    H, W = scene["size"]
    ss = int(supersample)
    C = 1 if active else 3
    blank = {
        "image": ((H, W, C), np.float32),
        "disp": ((H, W), np.float32),
        "layer": ((H, W), np.int16),
    }
    out = {f"{k}{v}": np.zeros(*spec) for k, spec in blank.items() for v in (0, 1)}
    band = max(1, max_samples // (W * ss * ss))
    for r0 in range(0, H, band):
        rows = np.arange(r0, min(H, r0 + band))
        xc, yc = np.meshgrid(np.arange(W) + 0.5, rows + 0.5)
        xs, ys = _grid(rows, W, ss)
        for v, view in enumerate(("left", "right")):
            surface = composite(scene, xc, yc, view)
            out[f"disp{v}"][rows], out[f"layer{v}"][rows] = surface[:2]
            if active and view == "right":
                img = dot_pattern(xs, ys, active[0], active[1])[..., None]
            else:  # with one sample per pixel the samples are the centres: reuse the composite
                img = shade(scene, xs, ys, view, active, surface if ss == 1 else None)
            out[f"image{v}"][rows] = img.reshape(len(rows), ss, W, ss, C).mean((1, 3))
    return out


def box_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks: (H, W, ...) -> (H/f, W/f, ...); H, W multiples of f."""
    H, W = img.shape[:2]
    if H % factor or W % factor:
        raise ValueError(f"image {H}x{W} is not a multiple of the factor {factor}")
    return img.reshape(H // factor, factor, W // factor, factor, *img.shape[2:]).mean((1, 3))


# ------------------------------------------------------------------ profiles and generation
# fmt: off
SYNTHETIC_PROFILES: dict[str, dict] = {
    "tiny": {"input_size": (32, 64), "gt_scale": 4, "objects": (3, 5), "supersample": 2,
             "counts": {"train": 8, "val": 2, "test": 4, "ood": 4},
             "disp_range": (1.0, 10.0), "ood_disp_range": (4.0, 14.0)},
    "cpu": {"input_size": (64, 128), "gt_scale": 4, "objects": (4, 8), "supersample": 1,
            "counts": {"train": 400, "val": 40, "test": 190, "ood": 190},
            "disp_range": (1.0, 24.0), "ood_disp_range": (6.0, 36.0)},
    "paper": {"input_size": (540, 960), "gt_scale": 4, "objects": (6, 12), "supersample": 1,
              "counts": {"train": 200, "val": 20, "test": 20, "ood": 20},
              "disp_range": (2.0, 160.0), "ood_disp_range": (20.0, 240.0)},
}
# fmt: on
"""Sizes (input (h, w); GT = input * gt_scale), frame counts per split, disparity ranges in
INPUT px, foreground object count range, image samples per GT pixel and axis (the input
pixel averages ``gt_scale**2 * supersample**2`` samples in any case)."""
UNITS = (
    "Disp0/Disp1 .npy: float32 disparity in GT pixels (divide by gt_scale for input "
    "pixels); images: 8-bit PNG at input resolution"
)
FORMAT_VERSION = 1


def resolve_config(profile="cpu", mode="binocular", seed=0, **overrides) -> dict:
    """The full, JSON-serialisable generation config (saved as ``meta.json``).

    Overrides replace profile keys (e.g. ``counts={"train": 20, ...}``, ``input_size=(48, 96)``,
    ``gt_scale=2``, ``pattern_cell`` in input px); unknown keys raise ValueError.
    """
    if profile not in SYNTHETIC_PROFILES:
        raise ValueError(
            f"unknown synthetic profile {profile!r}; valid: {list(SYNTHETIC_PROFILES)}"
        )
    if mode not in MODES:
        raise ValueError(f"unknown synthetic mode {mode!r}; valid: {list(MODES)}")
    cfg = {**SYNTHETIC_PROFILES[profile], "pattern_cell": 2.0}
    bad = sorted(set(overrides) - set(cfg))
    if bad:
        raise ValueError(f"unknown synthetic config keys {bad}; valid: {sorted(cfg)}")
    cfg.update(overrides)
    cfg["counts"] = {k: int(cfg["counts"].get(k, 0)) for k in SPLIT_CODES}
    h, w = cfg["input_size"]
    f = int(cfg["gt_scale"])
    cfg.update(
        profile=profile,
        mode=mode,
        seed=int(seed),
        gt_scale=f,
        gt_size=(h * f, w * f),
        version=FORMAT_VERSION,
        units=UNITS,
    )
    return json.loads(json.dumps(cfg))  # tuples -> lists, as read back from meta.json


def _active_args(cfg):
    f, W = cfg["gt_scale"], cfg["gt_size"][1]
    seed = int(np.random.default_rng([cfg["seed"], 1000]).integers(1 << 30))
    return (seed, cfg["pattern_cell"] * f, W) if cfg["mode"] == "active" else None


def make_frame(cfg: dict, split: str, index: int) -> dict:
    """Render frame ``index`` of ``split``: GT-resolution rendering plus 8-bit input images.

    The scene RNG is seeded by (seed, split, index), so frames do not depend on each other
    or on the worker that renders them. Returns :func:`render_scene`'s dict plus ``input0`` /
    ``input1`` uint8 (h, w, C) = round(255 * box_downsample(image, gt_scale)).
    """
    rng = np.random.default_rng([cfg["seed"], SPLIT_CODES[split], index])
    scene = sample_scene(rng, cfg, "ood" if split == "ood" else "in")
    out = render_scene(scene, cfg["supersample"], _active_args(cfg))
    for v in (0, 1):
        small = box_downsample(out[f"image{v}"], cfg["gt_scale"])
        out[f"input{v}"] = np.round(255 * np.clip(small, 0, 1)).astype(np.uint8)
    out["scene"] = scene
    return out


def _png(img: np.ndarray) -> bytes:
    img = img[..., 0] if img.shape[-1] == 1 else img[..., ::-1]  # RGB -> OpenCV's BGR
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _npy(arr: np.ndarray) -> bytes:
    np.save(buf := io.BytesIO(), np.ascontiguousarray(arr, dtype=np.float32))
    return buf.getvalue()


def _frame_files(split: str, index: int) -> dict[str, str]:
    n = f"{index:05d}"
    ext = {"Image0": "png", "Image1": "png", "Disp0": "npy", "Disp1": "npy"}
    return {k: f"{split}/{k}/{n}.{e}" for k, e in ext.items()}


def _job(args) -> None:
    root, cfg, split, index = args
    out = make_frame(cfg, split, index)
    files = _frame_files(split, index)
    # images first, GT last: a frame counts as present once all four files exist
    atomic_write_bytes(root / files["Image0"], _png(out["input0"]))
    atomic_write_bytes(root / files["Image1"], _png(out["input1"]))
    atomic_write_bytes(root / files["Disp1"], _npy(out["disp1"]))
    atomic_write_bytes(root / files["Disp0"], _npy(out["disp0"]))


def is_complete(root, cfg: dict) -> bool:
    """True if ``root`` holds a finished benchmark for ``cfg`` (manifest: config, file sizes)."""
    try:
        manifest = json.loads((Path(root) / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    files = manifest.get("files", {}) if manifest.get("config") == cfg else None
    return files is not None and all(
        (Path(root) / p).is_file() and (Path(root) / p).stat().st_size == n
        for p, (n, _) in files.items()
    )


#: The file that marks a folder as a synthetic benchmark smdnets writes (and may write into).
MARKER = ".smdnets-data"


def _own_meta(root: Path) -> dict | None:
    """``meta.json`` of ``root`` when it is a synthetic benchmark's (None otherwise)."""
    try:
        meta = json.loads((root / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("units") == UNITS else None


def check_owned(root: Path) -> None:
    """Refuse to generate into ``root`` unless it is new, empty or already ours.

    A folder that is not empty and holds neither :data:`MARKER` nor a synthetic benchmark's
    ``meta.json`` belongs to someone else (``--set data.root=DIR`` pointed at it): writing the
    benchmark there would mix 1000s of files into it and overwrite a ``manifest.json``.
    """
    root = Path(root)
    if not root.exists():
        return
    if not root.is_dir():
        raise ValueError(f"data root {root} is a file, not a folder")
    if (root / MARKER).is_file() or _own_meta(root) is not None or not any(root.iterdir()):
        return
    raise ValueError(
        f"refusing to write the synthetic benchmark into {root}: the folder is not "
        f"empty and smdnets did not create it (no {MARKER} or meta.json of a "
        "benchmark); give data.root a new or empty folder, or leave it unset "
        "for the default store"
    )


def generate_benchmark(
    root, profile="cpu", mode="binocular", seed=0, workers=None, progress=True, **overrides
) -> Path:
    """Write the synthetic benchmark to ``root`` (layout in the module docstring).

    Resumable and idempotent: a complete root (``manifest.json`` matching the config) returns at
    once; otherwise only frames with a missing file are rendered (every file is written
    atomically). Output is byte-identical for equal (profile, mode, seed, overrides).

    Args:
        root: output folder. profile: key of SYNTHETIC_PROFILES. mode: one of MODES.
        seed: dataset seed. workers: processes (None = all CPUs, 1 = in-process).
        progress: tqdm bar. overrides: see :func:`resolve_config`.
    Raises:
        ValueError: ``root`` already holds a benchmark generated with another config.
    """
    root = Path(root)
    cfg = resolve_config(profile, mode, seed, **overrides)
    if is_complete(root, cfg):
        return root
    check_owned(root)
    atomic_write_text(root / MARKER, "a synthetic benchmark written by smdnets\n")
    meta_path = root / "meta.json"
    old = _own_meta(root)
    # frames are seeded by (seed, split, index): other counts only add or drop frames
    if old is not None and {**old, "counts": None} != {**cfg, "counts": None}:
        raise ValueError(
            f"{root} holds a synthetic benchmark with another config (see "
            f"{meta_path}); choose another root or delete it"
        )
    atomic_write_json(meta_path, cfg, indent=1)
    active = _active_args(cfg)
    if active:  # the reference pattern, at GT and at input resolution
        (H, W), ss, f = cfg["gt_size"], cfg["supersample"], cfg["gt_scale"]
        xs, ys = _grid(np.arange(H), W, ss)
        pat = dot_pattern(xs, ys, active[0], active[1]).reshape(H, ss, W, ss).mean((1, 3))
        for name, img in (("pattern_gt.png", pat), ("pattern.png", box_downsample(pat, f))):
            atomic_write_bytes(root / name, _png(np.round(255 * img).astype(np.uint8)[..., None]))
    jobs = [
        (root, cfg, s, i)
        for s, n in cfg["counts"].items()
        for i in range(n)
        if not all((root / p).is_file() for p in _frame_files(s, i).values())
    ]
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    parallel = workers > 1 and len(jobs) > 1
    pool = multiprocessing.get_context().Pool(min(workers, len(jobs))) if parallel else None
    with (
        pool or contextlib.nullcontext(),
        tqdm(total=len(jobs), disable=not progress, desc=f"synthetic {profile}/{mode}") as bar,
    ):
        for _ in pool.imap_unordered(_job, jobs, chunksize=2) if parallel else map(_job, jobs):
            bar.update()
    for s, n in cfg["counts"].items():
        atomic_write_text(root / "splits" / f"{s}.txt", "".join(f"{s}/{i:05d}\n" for i in range(n)))
    files = sorted(
        str(p.relative_to(root))
        for p in root.rglob("*")
        if p.is_file() and p.name != "manifest.json" and not p.name.startswith(".")
    )
    sha = {p: hashlib.sha256((root / p).read_bytes()).hexdigest() for p in files}
    manifest = {"config": cfg, "files": {p: [(root / p).stat().st_size, sha[p]] for p in files}}
    atomic_write_json(root / "manifest.json", manifest, indent=1)
    return root


@register_dataset("synthetic")
class SyntheticStereo(UnrealStereo4K):
    """The synthetic benchmark through the UnrealStereo4K loader (samples in INPUT px).

    Args:
        root: benchmark root. split: train | val | test | ood.
        profile, mode, seed, overrides: generation config; each None = the value recorded
            in ``<root>/meta.json`` if present, else ``cpu`` / ``binocular`` / 0 / none.
            ``monocular`` returns ``right=None``; ``active`` reads grey images (C = 1) with the
            reference pattern as the right view.
        ensure: generate the data if ``root`` is missing or incomplete (else it must exist).
        workers: processes for generation. transform: applied to each returned sample.
        nocc: compute ``nocc`` (False: leave it None; training reads no nocc, and the check
            costs ~15 % of building a cpu-profile training item).
        **kw: keyword arguments of UnrealStereo4K (e.g. ``right_disparity``).

    Samples carry ``nocc`` (left pixels whose surface is visible in the right view: left-right
    check ``|disp_right(x - disp) - disp| <= 1 GT px``) when the right GT is loaded.
    """

    def __init__(
        self,
        root,
        split="train",
        *,
        profile=None,
        mode=None,
        seed=None,
        overrides=None,
        ensure=True,
        workers=None,
        transform=None,
        nocc=True,
        **kw,
    ):
        root = Path(root)
        meta = root / "meta.json"
        old = json.loads(meta.read_text()) if meta.is_file() else {}
        profile = profile or old.get("profile", "cpu")
        mode = mode or old.get("mode", old.get("variant", "binocular"))  # "variant": older data
        seed = old.get("seed", 0) if seed is None else seed
        if overrides is None:  # reproduce the recorded config exactly
            keys = [*SYNTHETIC_PROFILES[profile], "pattern_cell"]
            overrides = {k: old[k] for k in keys if k in old and old.get("profile") == profile}
        if ensure:
            generate_benchmark(root, profile, mode, seed, workers, False, **overrides)
        elif not meta.is_file():
            raise FileNotFoundError(
                f"synthetic benchmark not found at {root}; generate it with `python "
                f"data_scripts/make_synthetic.py --profile {profile} --out {root}` or pass "
                "ensure=True"
            )
        self.mode = mode
        self.meta = json.loads(meta.read_text())
        self.final_transform = transform
        self.with_nocc = bool(nocc)
        super().__init__(root, split, grey=mode == "active", **kw)

    def __getitem__(self, index: int) -> StereoSample:
        sample = super().__getitem__(index)
        if self.mode == "monocular":
            sample.right = None
        if self.with_nocc and sample.disp_right is not None:
            sample.nocc = left_right_check(sample.disp, sample.disp_right, sample.scale)
            sample.nocc &= sample.valid
        return sample if self.final_transform is None else self.final_transform(sample)


def left_right_check(disp, disp_right, scale: float = 1.0, tol: float | None = None):
    """bool (H, W): left pixels whose match in the right view has the same disparity.

    Args:
        disp, disp_right: (H, W) tensors, left/right disparity in INPUT px on the GT grid.
        scale: GT px per input px (the match of GT pixel centre x is x - disp * scale).
        tol: allowed ``|disp_right(match) - disp|`` in input px (default: 1 GT px = 1 / scale).
    Returns: True where the nearest right pixel agrees; False where the match leaves the image.
    """
    W = disp.shape[1]
    tol = 1.0 / scale if tol is None else tol
    x = torch.arange(W, dtype=disp.dtype, device=disp.device) + 0.5
    j = torch.floor(x[None, :] - disp * scale).long()
    inside = (j >= 0) & (j < W)
    matched = torch.gather(disp_right, 1, j.clamp(0, W - 1))
    return inside & ((matched - disp).abs() <= tol)
