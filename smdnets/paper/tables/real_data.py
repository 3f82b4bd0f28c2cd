"""The real data of Tables 5-7: where it is, the KITTI 2015 split and training preparation,
the sparse-GT edges of SEE, and the Middlebury resolution per profile.

Used by the table plans of :mod:`smdnets.paper.tables.real` (which re-exports every name here);
the module docstring there explains the protocol. Data (:func:`resolve_data_root`):
``data_root``, else ``$SMDNETS_DATA_ROOT``, else the real samples shipped in the repository
under ``data_scripts/samples``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "MIDDLEBURY_INPUT_OF_Q",
    "MIDDLEBURY_SPLITS",
    "KittiSplit",
    "SparseJumpEdges",
    "dataset_root",
    "jump_edges",
    "kitti_crop_box",
    "kitti_edge_source",
    "kitti_frames",
    "kitti_split",
    "middlebury_setup",
    "prepare_kitti_root",
    "resolve_data_root",
]

#: Middlebury input size per profile, as a factor of the quarter-resolution (Q) images: the
#: tiny/cpu models (max_disp 64, 64x128 training inputs) read Q/4 (~180x120, disparities
#: < 20 px); the paper profile reads Q-size inputs (F GT at x0.25, like 960x540 for 4K GT).
MIDDLEBURY_INPUT_OF_Q = {"tiny": 0.25, "cpu": 0.25, "paper": 1.0}
#: Middlebury resolution preferred per profile (first present is used).
MIDDLEBURY_SPLITS = {
    "tiny": ("trainingQ", "trainingH", "trainingF"),
    "cpu": ("trainingQ", "trainingH", "trainingF"),
    "paper": ("trainingF", "trainingH", "trainingQ"),
}
_OF_Q = {"trainingQ": 1.0, "trainingH": 0.5, "trainingF": 0.25}


def resolve_data_root(data_root=None) -> tuple[Path, str]:
    """The real-data folder and a sentence saying where it came from.

    ``data_root``, else ``$SMDNETS_DATA_ROOT`` (ignored when empty), else the real samples
    shipped in the source repository (``data_scripts/samples``, see ``SOURCES.md`` there).
    """
    from smdnets.paper.book.repository import SAMPLES, samples_root

    if data_root:
        source = "data_root parameter"
        root = Path(data_root)
    elif os.environ.get("SMDNETS_DATA_ROOT"):
        source = "$SMDNETS_DATA_ROOT"
        root = Path(os.environ["SMDNETS_DATA_ROOT"])
    elif (samples := samples_root()) is not None:
        return samples, f"the real samples shipped in the repository ({SAMPLES})"
    else:
        raise FileNotFoundError(
            "no real data: neither data_root nor $SMDNETS_DATA_ROOT is set, and this smdnets "
            f"has no source repository with its samples ({SAMPLES}); pass data_root=<folder "
            "with kitti2015/ and middlebury2014/ in their official layouts> "
            "(data_scripts/download_kitti.py, download_middlebury.py)"
        )
    if not root.is_dir():
        raise FileNotFoundError(f"{source} {root} is not a directory")
    return root.resolve(), f"{source} {root.resolve()}"


_LOOKS_LIKE = {
    "kitti2015": lambda p: (p / "training" / "image_2").is_dir(),
    "middlebury": lambda p: p.name == "MiddEval3" or (p / "MiddEval3").is_dir(),
}
_SUBDIRS = {
    "kitti2015": ("kitti2015", "KITTI2015", "kitti"),
    "middlebury": ("middlebury2014", "middlebury", "MiddEval3"),
}


def dataset_root(data_root, name: str) -> Path:
    """The folder of dataset ``name`` (``kitti2015`` | ``middlebury``) inside ``data_root``.

    ``data_root/<name folder>`` (``kitti2015``; ``middlebury2014``, ``middlebury`` or
    ``MiddEval3``) when it exists, else ``data_root`` itself if it has the dataset's layout.
    """
    if name not in _LOOKS_LIKE:
        raise ValueError(f"unknown dataset {name!r}; valid: {sorted(_LOOKS_LIKE)}")
    root = Path(data_root)
    candidates = [root / sub for sub in _SUBDIRS[name]] + [root]
    for c in candidates:
        if c.is_dir() and _LOOKS_LIKE[name](c):
            return c
    raise FileNotFoundError(
        f"no {name} data under {root}: looked for {', '.join(str(c) for c in candidates)} "
        f"({'training/image_2' if name == 'kitti2015' else 'MiddEval3/training{Q,H,F}'})"
    )


# ---------------------------------------------------------------------------------------------
# KITTI 2015


def kitti_frames(root) -> list[str]:
    """Frames of ``root/training`` with left, right and ``disp_occ_0`` files, sorted."""
    t = Path(root) / "training"
    return sorted(
        p.name[: -len("_10.png")]
        for p in (t / "disp_occ_0").glob("*_10.png")
        if (t / "image_2" / p.name).is_file() and (t / "image_3" / p.name).is_file()
    )


@dataclass(frozen=True)
class KittiSplit:
    """Training and validation frames of a KITTI root and how they were chosen."""

    train: list[str]
    val: list[str]
    how: str
    shipped: bool  # the shipped 160/40 lists (else a hold-out of the available frames)


def kitti_split(root) -> KittiSplit:
    """The shipped 160/40 split restricted to the frames present; if that leaves no training
    or no validation frame (e.g. the 2 samples, both in the train list), the last available
    frame is held out for validation and the others fine-tune."""
    from smdnets.data.kitti import shipped_split

    frames = kitti_frames(root)
    if len(frames) < 2:
        raise ValueError(f"KITTI 2015 at {root}: need >= 2 frames (train + val), got {frames}")
    train_list, val_list = (
        set(shipped_split("kitti2015_train")),
        set(shipped_split("kitti2015_val")),
    )
    train = [f for f in frames if f in train_list]
    val = [f for f in frames if f in val_list]
    if train and val:
        return KittiSplit(
            train, val, f"shipped 160/40 split: {len(train)} train / {len(val)} val frames", True
        )
    train, val = frames[:-1], frames[-1:]
    how = (
        f"{len(frames)} frames, none (or not both parts) of the shipped 160/40 lists: "
        f"fine-tuned on {', '.join(train)}, validated on the held-out {', '.join(val)}"
    )
    return KittiSplit(train, val, how, False)


def kitti_edge_source(root, frames) -> str:
    """Which boundaries SEE uses on ``frames``: instance maps or GT disparity jumps."""
    inst = Path(root) / "training" / "instance"
    have = [f for f in frames if (inst / f"{f}_10.png").is_file()]
    if len(have) == len(frames):
        return f"instance boundaries ({inst}, all {len(frames)} frames)"
    if have:
        return (
            f"instance boundaries on {len(have)} of {len(frames)} frames, disparity jumps "
            "of the sparse GT (jump_edges) on the others"
        )
    return (
        f"disparity jumps of the sparse LiDAR GT (> 1 input px within a 7x7 full-resolution "
        f"window, real_data.jump_edges): no instance maps under {inst} (the KITTI semantics "
        "release provides them)"
    )


def jump_edges(disp, valid, *, threshold: float = 1.0, window: int = 7):
    """Depth-discontinuity pixels of a SPARSE GT map, bool (H, W).

    A valid pixel is an edge if some valid pixel of its ``window`` x ``window`` neighbourhood
    differs by more than ``threshold`` (both sides are marked). The 4-neighbour rule of
    :func:`smdnets.boundaries.boundary_mask` finds nothing on KITTI's LiDAR GT, whose valid
    pixels do not touch across a discontinuity (the occluded gap lies between them); a 7 x 7
    window at full resolution bridges the gap.

    Args:
        disp: (H, W) disparity (input px, the package unit); valid: (H, W) bool.
        threshold: jump that makes an edge, in the units of ``disp``.
        window: odd neighbourhood size in pixels of ``disp``'s grid.
    """
    import torch
    import torch.nn.functional as F

    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd number of pixels, got {window}")
    d = torch.as_tensor(disp, dtype=torch.float32)
    v = torch.as_tensor(valid, dtype=torch.bool)
    big = torch.tensor(torch.finfo(torch.float32).max / 4)
    hi = F.max_pool2d(torch.where(v, d, -big)[None, None], window, 1, window // 2)[0, 0]
    lo = -F.max_pool2d(torch.where(v, -d, -big)[None, None], window, 1, window // 2)[0, 0]
    return v & (((hi - d) > threshold) | ((d - lo) > threshold))


class SparseJumpEdges:
    """Dataset transform: ``edges`` = :func:`jump_edges` of the GT where no instance edges
    exist (KITTI without the semantics release's instance maps); instance edges are kept."""

    def __init__(self, threshold: float = 1.0, window: int = 7) -> None:
        self.threshold = float(threshold)
        self.window = int(window)

    def __call__(self, sample):
        import dataclasses

        if sample.edges is not None:
            return sample
        edges = jump_edges(sample.disp, sample.valid, threshold=self.threshold, window=self.window)
        return dataclasses.replace(sample, edges=edges)

    def __repr__(self) -> str:
        return f"SparseJumpEdges(threshold={self.threshold:g}, window={self.window})"


def kitti_crop_box(valid: np.ndarray, *, multiple: int, min_height: int) -> tuple[int, int]:
    """(top, width) of the prepared crop of one KITTI frame (rows top.., columns ..width).

    The sparse LiDAR GT leaves the top ~35 % of a KITTI frame (sky) without GT; a small random
    training crop there has no point to sample. Rows above the first one with >= 5 % valid GT
    are dropped, keeping at least ``min_height`` rows (the training crop at GT resolution);
    the kept height and the width are multiples of ``multiple``.
    """
    H, W = valid.shape
    rows = np.flatnonzero(valid.mean(axis=1) >= 0.05)
    first = int(rows[0]) if rows.size else 0
    top = min(first, max(0, H - min_height))
    keep = min(-(-(H - top) // multiple) * multiple, (H // multiple) * multiple)
    top = H - keep  # the kept height rounded up to a multiple (a few more sky rows)
    return top, W - W % multiple


def prepare_kitti_root(src, frames, dst=None, *, multiple: int = 4, min_height: int = 0) -> Path:
    """A KITTI 2015 root holding only ``frames``, cropped for the training pipeline.

    Training crops need GT = input x an integer factor; 1242x375 at ``input_scale`` 0.25 is not
    (310x94, factor 4.006). Each image, GT (and instance map) is cropped to the box of
    :func:`kitti_crop_box`: the sky rows without LiDAR GT on top (keeping >= ``min_height``
    rows) and the ``W % multiple`` right columns are dropped, so the size is a multiple of
    ``multiple`` (rectified pairs: a crop keeps the disparities).

    Args:
        src: a KITTI 2015 root (with ``training/``).
        frames: frame ids to include.
        dst: destination (default ``$SMDNETS_DATA/kitti2015-prep-<hash>``); reused if complete.
        multiple: the factor (``round(1 / input_scale)``).
        min_height: rows to keep at least (the training crop height at GT resolution).

    Returns:
        The prepared root (written atomically: a temporary folder renamed at the end).
    """
    import cv2

    from smdnets.data.io import read_disparity

    src = Path(src).resolve()
    frames = sorted(frames)
    spec = {"src": str(src), "frames": frames, "multiple": multiple, "min_height": min_height}
    if dst is None:
        tag = hashlib.sha256(json.dumps(spec).encode()).hexdigest()[:10]
        store = Path(os.environ.get("SMDNETS_DATA") or "data")
        dst = store / f"kitti2015-prep-{len(frames)}f-m{multiple}-{tag}"
    dst = Path(dst)
    if (dst / ".complete").is_file():
        return dst
    tmp = dst.with_name(dst.name + f".tmp{os.getpid()}")
    boxes = {}
    for frame in frames:
        name = f"{frame}_10.png"
        for sub in ("image_2", "image_3", "disp_occ_0"):
            if not (src / "training" / sub / name).is_file():
                raise FileNotFoundError(f"KITTI frame {frame}: {src / 'training' / sub / name}")
        _, valid = read_disparity(src / "training" / "disp_occ_0" / name)
        top, width = kitti_crop_box(valid, multiple=multiple, min_height=min_height)
        boxes[frame] = [top, width]
        for sub in ("image_2", "image_3", "disp_occ_0", "disp_noc_0", "instance"):
            path = src / "training" / sub / name
            if not path.is_file():
                continue
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # uint16 GT stays uint16
            if img is None:
                raise ValueError(f"{path}: cannot decode")
            out = tmp / "training" / sub / name
            out.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(out), np.ascontiguousarray(img[top:, :width])):
                raise OSError(f"could not write {out}")
    (tmp / ".complete").write_text(json.dumps({**spec, "boxes": boxes}, indent=1) + "\n")
    if dst.exists():  # a concurrent process finished first
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        return dst
    os.replace(tmp, dst)
    return dst


def middlebury_setup(root, profile: str) -> tuple[str, float]:
    """(split, input_scale) of Middlebury for ``profile``: the first resolution present of
    :data:`MIDDLEBURY_SPLITS` and the input factor giving :data:`MIDDLEBURY_INPUT_OF_Q`."""
    base = Path(root) if Path(root).name == "MiddEval3" else Path(root) / "MiddEval3"
    for split in MIDDLEBURY_SPLITS[profile]:
        if any((base / split).glob("*/im0.png")):
            return split, min(1.0, MIDDLEBURY_INPUT_OF_Q[profile] / _OF_Q[split])
    raise FileNotFoundError(f"no MiddEval3 training{{Q,H,F}}/<scene>/im0.png under {base}")
