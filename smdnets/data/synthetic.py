"""The synthetic stereo benchmark: procedural layered scenes with exact two-view ground truth.

Scenes come from :func:`smdnets.data.textures.sample_scene` and are rendered by
:mod:`smdnets.data.rendering` (exact two-view compositing, half-pixel grids, GT resolution
box-downsampled by the integer ``gt_scale`` f into the network input). GT disparities stay at
GT resolution and are stored IN GT PIXELS (``Disp0|Disp1/<frame>.npy`` float32); loaders divide
by f = W_gt / w_in.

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
from .rendering import box_downsample, render_scene, sample_grid
from .sample import StereoSample
from .textures import dot_pattern, sample_scene
from .unrealstereo4k import UnrealStereo4K

__all__ = [
    "FORMAT_VERSION",
    "MARKER",
    "SPLIT_CODES",
    "SYNTHETIC_PROFILES",
    "SyntheticStereo",
    "UNITS",
    "check_owned",
    "generate_benchmark",
    "is_complete",
    "left_right_check",
    "make_frame",
    "resolve_config",
]

SPLIT_CODES = {"train": 0, "val": 1, "test": 2, "ood": 3}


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
    or on the worker that renders them. Returns
    :func:`~smdnets.data.rendering.render_scene`'s dict plus ``input0`` / ``input1`` uint8
    (h, w, C) = round(255 * box_downsample(image, gt_scale)).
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
        xs, ys = sample_grid(np.arange(H), W, ss)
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
