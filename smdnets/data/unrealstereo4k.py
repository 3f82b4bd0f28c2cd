"""UnrealStereo4K (Tosi et al., CVPR 2021) and every dataset written in its layout.

Layout (official release, mirrored by the synthetic benchmark)::

    <root>/<scene>/Image0/<frame>.png   left image  (3840x2160 RGBA/RGB PNG in the release)
    <root>/<scene>/Image1/<frame>.png   right image
    <root>/<scene>/Disp0/<frame>.npy    left-view disparity, float32, GT pixels
    <root>/<scene>/Disp1/<frame>.npy    right-view disparity (optional here)
    <root>/splits/<split>.txt           split file

Scenes are ``00000`` ... ``00008`` and frames ``00000`` ... in the release. Split file format:
one frame per line, ``<scene>/<frame>`` (e.g. ``00000/00012``); blank lines and lines starting
with ``#`` are ignored. The official SMD-Nets list files (``filenames/train.txt``: four paths per
line, ``00000/Image0/00000.png 00000/Image1/00000.png 00000/Disp0/00000.npy ...``) are accepted
too: the scene and frame are taken from the first path. ``split`` may also be a path to such a
file.

Images may be stored smaller than the GT (the official 960x540 copy, or the synthetic benchmark's
box-downsampled inputs): the factor ``scale = GT width / input width`` is found per sample and
the GT disparities (stored in GT pixels) are divided by it, so ``sample.disp`` is in INPUT
pixels (the paper's units: 960-px-wide input even when evaluated on the 4K grid). With 4K images
on disk, ``input_scale=0.25`` makes the 960x540 input on the fly (area filter), as the official
code's ``aspect_ratio`` does.

Fast formats for the images (see ``data_scripts/convert_unrealstereo4k.py``): ``.npy`` (uint8
RGB array) is preferred over ``.png`` when both exist (``image_format="auto"``); the official
README's ``.raw`` (headerless uint8 BGR) is read too, its shape inferred from the GT shape.
Ground truth: non-finite values and values <= 0 are invalid (the official loader drops
zero disparities).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from smdnets.files import check_name

from . import register_dataset
from .io import read_disparity, read_image
from .sample import StereoSample, make_sample, require_paths

__all__ = [
    "IMAGE_FORMATS",
    "UnrealStereo4K",
    "read_split_file",
]

IMAGE_FORMATS = ("npy", "png", "raw")


def read_split_file(path: str | os.PathLike) -> list[tuple[str, str]]:
    """Parse a split file into ``(scene, frame)`` pairs (format in the module docstring)."""
    path = Path(path)
    items = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        token = Path(line.split()[0])
        parts = token.parts
        if len(parts) >= 3 and parts[1] in ("Image0", "Image1", "Disp0", "Disp1"):
            items.append((parts[0], token.stem))  # official SMD-Nets list format
        elif len(parts) == 2:
            items.append((parts[0], Path(parts[1]).stem))
        else:
            raise ValueError(
                f"{path}:{n}: expected '<scene>/<frame>' or an official list line "
                f"('<scene>/Image0/<frame>.png ...'), got {line!r}"
            )
        if token.is_absolute() or ".." in parts:  # a frame outside the dataset's root
            raise ValueError(
                f"{path}:{n}: {line!r} leaves the dataset folder (an absolute "
                "path or '..'); list frames as '<scene>/<frame>'"
            )
    if not items:
        raise ValueError(f"{path}: split file lists no frames")
    return items


def _raw_shape(path: Path, gt_shape: tuple[int, int]) -> tuple[int, int]:
    """Shape of a headerless uint8 image: GT shape divided by 1, 2, 4 or 8 that fits its size."""
    size = path.stat().st_size
    for f in (1, 2, 4, 8):
        h, w = gt_shape[0] // f, gt_shape[1] // f
        if size in (h * w * 3, h * w):
            return h, w
    raise ValueError(f"{path}: {size} bytes fit no image size GT/{{1,2,4,8}} of GT {gt_shape}")


@register_dataset("unrealstereo4k")
class UnrealStereo4K(Dataset):
    """Stereo pairs in the UnrealStereo4K layout; ``__getitem__`` returns a StereoSample.

    Args:
        root: dataset root (contains the scene folders and ``splits/``).
        split: split name (``<root>/splits/<split>.txt``) or path to a split file.
        image_dir: optional other root for the images (same ``<scene>/Image0|Image1`` layout),
            e.g. the official 960x540 copy; ground truth is still read from ``root``.
        image_format: ``"auto"`` (first of npy, png, raw that exists), or one of them.
        input_scale: extra downscaling of the images relative to the GT size (1.0 = as stored).
        right_disparity: also load ``Disp1`` (when present) into ``disp_right``.
        require_right: if False, a missing ``Image1`` gives ``right=None`` (monocular data).
        grey: load images as one channel (active variant).
        check_files: verify in the constructor that every listed frame has its files.
        transform: optional callable ``StereoSample -> StereoSample`` applied last.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        *,
        image_dir: str | os.PathLike | None = None,
        image_format: str = "auto",
        input_scale: float = 1.0,
        right_disparity: bool = True,
        require_right: bool = True,
        grey: bool = False,
        check_files: bool = True,
        transform=None,
    ) -> None:
        self.root = Path(root)
        self.image_root = Path(image_dir) if image_dir is not None else self.root
        if image_format not in ("auto", *IMAGE_FORMATS):
            raise ValueError(f"image_format must be 'auto' or one of {IMAGE_FORMATS}")
        self.image_format = image_format
        self.input_scale = float(input_scale)
        self.right_disparity = right_disparity
        self.require_right = require_right
        self.grey = grey
        self.transform = transform
        split_path = Path(split)
        if not (split_path.suffix == ".txt" and split_path.is_file()):
            check_name(str(split), "split")  # a name under <root>/splits/, not a path
            split_path = self.root / "splits" / f"{split}.txt"
        require_paths("UnrealStereo4K", self.root, {"root folder": self.root})
        if not split_path.is_file():
            avail = sorted(p.stem for p in (self.root / "splits").glob("*.txt"))
            raise FileNotFoundError(
                f"UnrealStereo4K: split file not found: {split_path} (expected one "
                f"'<scene>/<frame>' per line; available splits: {avail or 'none'})"
            )
        self.split = split
        self.frames = read_split_file(split_path)
        if check_files:
            self._check_files()

    def __len__(self) -> int:
        return len(self.frames)

    def _image_path(self, scene: str, frame: str, view: int) -> Path | None:
        folder = self.image_root / scene / f"Image{view}"
        formats = IMAGE_FORMATS if self.image_format == "auto" else (self.image_format,)
        for ext in formats:
            p = folder / f"{frame}.{ext}"
            if p.is_file():
                return p
        return None

    def _check_files(self) -> None:
        missing = []
        for scene, frame in self.frames:
            want = [("Image0", self._image_path(scene, frame, 0))]
            if self.require_right:
                want.append(("Image1", self._image_path(scene, frame, 1)))
            disp = self.root / scene / "Disp0" / f"{frame}.npy"
            want.append(("Disp0", disp if disp.is_file() else None))
            for label, p in want:
                if p is None:
                    ext = "npy" if label == "Disp0" else f"{{{','.join(IMAGE_FORMATS)}}}"
                    base = self.root if label == "Disp0" else self.image_root
                    missing.append(f"{base / scene / label / frame}.{ext}")
        if missing:
            shown = "\n".join(f"  - {m}" for m in missing[:10])
            more = f"\n  ... and {len(missing) - 10} more" if len(missing) > 10 else ""
            raise FileNotFoundError(
                f"UnrealStereo4K: {len(missing)} files listed by split '{self.split}' are "
                f"missing (layout <root>/<scene>/Image0|Image1|Disp0|Disp1/<frame>.<ext>):\n"
                f"{shown}{more}"
            )

    def _read_image(self, path: Path, gt_shape: tuple[int, int]) -> np.ndarray:
        shape = _raw_shape(path, gt_shape) if path.suffix == ".raw" else None
        return read_image(path, grey=self.grey, shape=shape)

    def __getitem__(self, index: int) -> StereoSample:
        scene, frame = self.frames[index]
        name = f"{scene}/{frame}"
        disp, valid = read_disparity(self.root / scene / "Disp0" / f"{frame}.npy")
        valid &= disp > 0
        disp_r = valid_r = None
        p_disp_r = self.root / scene / "Disp1" / f"{frame}.npy"
        if self.right_disparity and p_disp_r.is_file():
            disp_r, valid_r = read_disparity(p_disp_r)
            valid_r &= disp_r > 0
        p_left = self._image_path(scene, frame, 0)
        p_right = self._image_path(scene, frame, 1)
        if p_left is None or (p_right is None and self.require_right):
            raise FileNotFoundError(
                f"UnrealStereo4K: images of {name} missing under {self.image_root / scene}"
            )
        left = self._read_image(p_left, disp.shape)
        right = None if p_right is None else self._read_image(p_right, disp.shape)
        sample = make_sample(
            left,
            right,
            disp,
            valid,
            name=name,
            input_scale=self.input_scale,
            disp_right=disp_r,
            valid_right=valid_r,
        )
        return self.transform(sample) if self.transform is not None else sample
