"""KITTI Stereo 2015 and 2012 (training sets, sparse LiDAR ground truth).

Layouts (as extracted from the official archives into ``root``)::

    2015 (data_scene_flow.zip):  <root>/training/image_2/<frame>_10.png   left
                                 <root>/training/image_3/<frame>_10.png   right
                                 <root>/training/disp_occ_0/<frame>_10.png  GT (all pixels)
                                 <root>/training/disp_noc_0/<frame>_10.png  GT non-occluded (opt.)
    instance maps (data_semantics.zip, optional): <root>/training/instance/<frame>_10.png
    2012 (data_stereo_flow.zip): <root>/training/colored_0|colored_1|disp_occ|disp_noc/...

Frames are six-digit ids (``000000`` ... ``000199`` for 2015, ``000193`` for 2012). Disparity
PNGs are uint16 with disparity = value / 256 and 0 = no GT. Instance maps are uint16 with
id = class * 256 + instance; :func:`instance_edges` turns them into the object boundaries used
for the soft edge error on KITTI (the paper follows Chen et al. 2019).

Splits: ``"all"``; for 2015 ``"train"`` / ``"val"`` read the shipped lists
``smdnets/resources/splits/kitti2015_{train,val}.txt`` (160 / 40 frames; see their headers for
how the split was chosen); an explicit list of frame ids via ``frames=``. Listed frames that are
absent on disk are skipped (so a partial copy works); an empty result is an error.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
from torch.utils.data import Dataset

from . import register_dataset
from .io import read_disparity, read_image
from .sample import StereoSample, make_sample, require_paths

__all__ = [
    "KITTI",
    "instance_edges",
    "kitti2012",
    "kitti2015",
    "read_instance_map",
    "shipped_split",
]

_LAYOUT = {
    2015: {"left": "image_2", "right": "image_3", "occ": "disp_occ_0", "noc": "disp_noc_0"},
    2012: {"left": "colored_0", "right": "colored_1", "occ": "disp_occ", "noc": "disp_noc"},
}


def shipped_split(name: str) -> list[str]:
    """Frame ids of a split file shipped in ``smdnets/resources/splits/<name>.txt``."""
    text = resources.files("smdnets").joinpath("resources", "splits", f"{name}.txt").read_text()
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]


def instance_edges(ids: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Boundaries between different instance ids (4-connected), as a bool (H, W) mask.

    A pixel is an edge if its right, left, lower or upper neighbour has another id (both sides of
    a boundary are marked). With ``valid`` (bool (H, W), e.g. where the GT exists) the result is
    restricted to valid pixels.
    """
    ids = np.asarray(ids)
    if ids.ndim != 2:
        raise ValueError(f"instance map must be (H, W), got shape {ids.shape}")
    edges = np.zeros(ids.shape, dtype=bool)
    dx = ids[:, 1:] != ids[:, :-1]
    dy = ids[1:, :] != ids[:-1, :]
    edges[:, 1:] |= dx
    edges[:, :-1] |= dx
    edges[1:, :] |= dy
    edges[:-1, :] |= dy
    if valid is not None:
        edges &= np.asarray(valid, dtype=bool)
    return edges


def read_instance_map(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI instance map (uint16 PNG, id = class * 256 + instance) as uint16 (H, W)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot decode instance map")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise ValueError(
            f"{path}: KITTI instance maps must be single-channel uint16 (class*256+instance), "
            f"got {img.dtype} {img.shape}"
        )
    return img


class KITTI(Dataset):
    """KITTI 2015 / 2012 training pairs; ``__getitem__`` returns a StereoSample.

    Args:
        root: folder containing ``training/`` (the extracted official archive).
        split: ``"train"``, ``"val"`` (2015 only: shipped 160/40 lists) or ``"all"``.
        year: 2015 or 2012.
        frames: explicit list of frame ids (overrides ``split``).
        instance_dir: folder of instance maps (default ``<root>/training/instance``); when a
            frame's map exists, ``edges`` = instance boundaries on valid GT.
        input_scale: downscale the input images by this factor (GT stays full-resolution; the
            disparities are divided by the resulting ``scale``).
        transform: optional callable ``StereoSample -> StereoSample``.

    ``valid`` marks pixels with GT in ``disp_occ``; ``nocc`` (when ``disp_noc`` exists) marks the
    non-occluded ones. ``scale`` is 1.0 unless ``input_scale`` < 1.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        *,
        year: int = 2015,
        frames: list[str] | None = None,
        instance_dir: str | os.PathLike | None = None,
        input_scale: float = 1.0,
        transform=None,
    ) -> None:
        if year not in _LAYOUT:
            raise ValueError(f"year must be 2015 or 2012, got {year}")
        self.root = Path(root)
        self.year = year
        self.input_scale = float(input_scale)
        self.transform = transform
        self.dirs = {k: self.root / "training" / v for k, v in _LAYOUT[year].items()}
        require_paths(
            f"KITTI {year}",
            self.root,
            {k: self.dirs[k] for k in ("left", "right", "occ")},
        )
        self.instance_dir = (
            Path(instance_dir) if instance_dir is not None else self.root / "training" / "instance"
        )
        if frames is None:
            if split == "all":
                frames = sorted(
                    p.name[: -len("_10.png")] for p in self.dirs["occ"].glob("*_10.png")
                )
            elif split in ("train", "val"):
                if year != 2015:
                    raise ValueError(
                        "KITTI 2012 ships no train/val lists: use split='all' or frames=[...]"
                    )
                frames = shipped_split(f"kitti2015_{split}")
            else:
                raise ValueError(f"unknown KITTI split {split!r}: use 'train', 'val' or 'all'")
        self.split = split
        self.frames = [f for f in frames if self._complete(f)]
        if not self.frames:
            expected = (
                ", ".join(
                    str(self.dirs[k] / f"{frames[0]}_10.png") for k in self.dirs if k != "noc"
                )
                if frames
                else "(no frames listed)"
            )
            raise FileNotFoundError(
                f"KITTI {year}: none of the {len(frames)} frames of split {split!r} found under "
                f"{self.root}; expected e.g. {expected}"
            )

    def _complete(self, frame: str) -> bool:
        return all((self.dirs[k] / f"{frame}_10.png").is_file() for k in ("left", "right", "occ"))

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> StereoSample:
        frame = self.frames[index]
        fname = f"{frame}_10.png"
        disp, valid = read_disparity(self.dirs["occ"] / fname)
        nocc = None
        if (self.dirs["noc"] / fname).is_file():
            _, nocc = read_disparity(self.dirs["noc"] / fname)
        edges = None
        if (self.instance_dir / fname).is_file():
            ids = read_instance_map(self.instance_dir / fname)
            if ids.shape != disp.shape:
                raise ValueError(
                    f"{self.instance_dir / fname}: shape {ids.shape} != GT {disp.shape}"
                )
            edges = instance_edges(ids, valid)
        sample = make_sample(
            read_image(self.dirs["left"] / fname),
            read_image(self.dirs["right"] / fname),
            disp,
            valid,
            name=frame,
            input_scale=self.input_scale,
            nocc=nocc,
            edges=edges,
        )
        return self.transform(sample) if self.transform is not None else sample


@register_dataset("kitti2015")
def kitti2015(root: str | os.PathLike, split: str = "train", **kwargs) -> KITTI:
    """KITTI Stereo 2015 (see :class:`KITTI`)."""
    return KITTI(root, split, year=2015, **kwargs)


@register_dataset("kitti2012")
def kitti2012(root: str | os.PathLike, split: str = "all", **kwargs) -> KITTI:
    """KITTI Stereo 2012 (see :class:`KITTI`)."""
    return KITTI(root, split, year=2012, **kwargs)
