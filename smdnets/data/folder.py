"""Your own stereo pairs as a dataset: a plain folder of left / right images and disparities.

Layout (``--set data.dataset=folder --set data.root=DIR`` for training and evaluation)::

    <root>/left/<name>.png|jpg|jpeg      rectified left views
    <root>/right/<name>.png|jpg|jpeg     the matching right views (same name, same size)
    <root>/disparity/<name>.pfm|png|npy  left disparity in px of the disparity map's own grid
                                         (PFM: +inf = no GT; PNG: KITTI uint16 = 256 d, 0 = no
                                         GT; NPY: float, non-finite = no GT)
    <root>/splits/<split>.txt            optional: one name per line; without it the split
                                         ``all`` (and ``train`` / ``test``) is every name

The disparity map may be larger than the images (an integer factor, as UnrealStereo4K's 4K GT
over its 960x540 images): disparities are then converted to INPUT pixels like every dataset's
(:func:`smdnets.data.sample.make_sample`). A folder without ``disparity/`` gives samples for
prediction only (``disparity=False``).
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

__all__ = ["DISPARITY_FORMATS", "FolderStereo", "IMAGE_FORMATS"]

IMAGE_FORMATS = (".png", ".jpg", ".jpeg")
DISPARITY_FORMATS = (".pfm", ".png", ".npy")


def _by_stem(folder: Path, suffixes) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in suffixes}


@register_dataset("folder")
class FolderStereo(Dataset):
    """The pairs of a folder in the layout of the module docstring; ``__getitem__`` returns a
    StereoSample (disparities in INPUT px).

    Args:
        root: the folder.
        split: a name of ``<root>/splits/<split>.txt``; ``all``, ``train`` and ``test`` are
            every pair when that file does not exist.
        input_scale: downscale the images by this factor (the GT keeps its resolution).
        disparity: read ``disparity/`` (False: a zero map, no valid pixel: prediction only).
        transform: optional callable ``StereoSample -> StereoSample``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "all",
        *,
        input_scale: float = 1.0,
        disparity: bool = True,
        transform=None,
    ) -> None:
        self.root = Path(root)
        require_paths(
            "folder dataset",
            self.root,
            {"root folder": self.root, "left/": self.root / "left", "right/": self.root / "right"},
        )
        self.left = _by_stem(self.root / "left", IMAGE_FORMATS)
        self.right = _by_stem(self.root / "right", IMAGE_FORMATS)
        self.disp = _by_stem(self.root / "disparity", DISPARITY_FORMATS) if disparity else {}
        self.input_scale, self.transform, self.with_gt = float(input_scale), transform, disparity
        listed = self.root / "splits" / f"{check_name(split, 'split')}.txt"
        if listed.is_file():
            names = [n.strip() for n in listed.read_text().splitlines() if n.strip()]
        elif split in ("all", "train", "test"):
            names = sorted(self.left)
        else:
            raise FileNotFoundError(
                f"folder dataset: no split file {listed}; give one name "
                "per line, or use the split 'all'"
            )
        missing = [
            n
            for n in names
            if n not in self.left or n not in self.right or (disparity and n not in self.disp)
        ]
        if missing:
            where = "left/, right/" + (" and disparity/" if disparity else "")
            raise FileNotFoundError(
                f"folder dataset {self.root}: {len(missing)} pair(s) lack a "
                f"file in {where}: {missing[:5]}"
            )
        if not names:
            raise ValueError(f"folder dataset {self.root}: no pairs in split {split!r}")
        self.split, self.names = split, names

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> StereoSample:
        name = self.names[index]
        left, right = read_image(self.left[name]), read_image(self.right[name])
        if left.shape != right.shape:
            raise ValueError(
                f"folder dataset: {self.left[name]} is {left.shape[:2]} but "
                f"{self.right[name]} is {right.shape[:2]}; rectify and crop the "
                "pair to one size"
            )
        if self.with_gt:
            disp, valid = read_disparity(self.disp[name])
        else:
            disp = np.zeros(left.shape[:2], dtype=np.float32)
            valid = np.zeros(left.shape[:2], dtype=bool)
        sample = make_sample(left, right, disp, valid, name=name, input_scale=self.input_scale)
        return sample if self.transform is None else self.transform(sample)
