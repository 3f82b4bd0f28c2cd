"""Middlebury Stereo Evaluation v3 (MiddEval3) training scenes, at Q, H or F resolution.

Layout (the official zips ``MiddEval3-data-{Q,H,F}.zip``, ``MiddEval3-GT0-*.zip`` and
``MiddEval3-GT1-*.zip`` all extract into the same tree)::

    <root>/MiddEval3/training{Q,H,F}/<scene>/im0.png       left image (8-bit RGB)
                                             im1.png       right image
                                             disp0GT.pfm   left GT (px; +inf = no GT)
                                             disp1GT.pfm   right GT (optional, GT1 zip)
                                             mask0nocc.png 255 non-occluded, 128 occluded, 0 no GT
                                             calib.txt     cam0, cam1, doffs, baseline, ndisp, ...

``root`` may also be the ``MiddEval3`` folder itself. PFM rows are stored bottom-to-top and
flipped on reading (:func:`smdnets.data.io.read_pfm`). ``nocc`` = ``mask0nocc == 255``.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
from torch.utils.data import Dataset

from . import register_dataset
from .io import read_calib, read_disparity, read_image
from .sample import StereoSample, make_sample, require_paths

__all__ = [
    "Middlebury",
    "SPLITS",
    "read_nocc_mask",
    "scene_sample",
]

SPLITS = ("trainingQ", "trainingH", "trainingF")


def read_nocc_mask(path: str | os.PathLike):
    """Read a MiddEval3/ETH3D ``mask0nocc.png`` -> bool (H, W), True where the value is 255."""
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise ValueError(f"{path}: cannot decode non-occlusion mask")
    if m.ndim == 3:
        m = m[..., 0]
    return m == 255


@register_dataset("middlebury")
class Middlebury(Dataset):
    """MiddEval3 training scenes; ``__getitem__`` returns a StereoSample.

    Args:
        root: folder containing ``MiddEval3/`` (or the ``MiddEval3`` folder).
        split: ``"trainingQ"``, ``"trainingH"`` or ``"trainingF"`` (also ``"Q"``/``"H"``/``"F"``).
        scenes: optional subset of scene names (default: every scene folder with im0.png).
        input_scale: downscale the input images by this factor; GT stays full-resolution and
            its disparities are divided by ``scale = W / w``.
        right_disparity: load ``disp1GT.pfm`` when present.
        transform: optional callable ``StereoSample -> StereoSample``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "trainingQ",
        *,
        scenes: list[str] | None = None,
        input_scale: float = 1.0,
        right_disparity: bool = True,
        transform=None,
    ) -> None:
        if split in ("Q", "H", "F"):
            split = f"training{split}"
        if split not in SPLITS:
            raise ValueError(f"unknown Middlebury split {split!r}: use one of {SPLITS}")
        self.root = Path(root)
        base = self.root if self.root.name == "MiddEval3" else self.root / "MiddEval3"
        self.folder = base / split
        require_paths("Middlebury (MiddEval3)", self.root, {split: self.folder})
        self.split = split
        self.input_scale = float(input_scale)
        self.right_disparity = right_disparity
        self.transform = transform
        if scenes is None:
            scenes = sorted(p.parent.name for p in self.folder.glob("*/im0.png"))
        self.scenes = list(scenes)
        expected = {}
        for s in self.scenes:
            for f in ("im0.png", "im1.png", "disp0GT.pfm"):
                expected[f"{s}/{f}"] = self.folder / s / f
        require_paths("Middlebury (MiddEval3)", self.root, expected)
        if not self.scenes:
            raise FileNotFoundError(
                f"Middlebury: no scenes under {self.folder}; expected "
                f"{self.folder}/<scene>/im0.png, im1.png, disp0GT.pfm (GT0 zip), calib.txt"
            )

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, index: int) -> StereoSample:
        scene = self.scenes[index]
        d = self.folder / scene
        disp, valid = read_disparity(d / "disp0GT.pfm")
        disp_r = valid_r = None
        if self.right_disparity and (d / "disp1GT.pfm").is_file():
            disp_r, valid_r = read_disparity(d / "disp1GT.pfm")
        sample = scene_sample(
            d,
            d,
            disp,
            valid,
            name=scene,
            input_scale=self.input_scale,
            disp_right=disp_r,
            valid_right=valid_r,
        )
        return self.transform(sample) if self.transform is not None else sample


def scene_sample(
    images: Path, gt_dir: Path, disp, valid, *, name: str, input_scale: float, **extra
) -> StereoSample:
    """The sample of one scene in the Middlebury layout (also ETH3D's): ``im0.png`` /
    ``im1.png`` and the optional ``calib.txt`` in ``images``, the GT ``disp``/``valid`` and
    the optional non-occlusion mask ``mask0nocc.png`` in ``gt_dir`` (AND ``valid``);
    ``extra``: more keyword arguments of :func:`smdnets.data.sample.make_sample`."""
    nocc = gt_dir / "mask0nocc.png"
    calib = images / "calib.txt"
    return make_sample(
        read_image(images / "im0.png"),
        read_image(images / "im1.png"),
        disp,
        valid,
        name=name,
        input_scale=input_scale,
        nocc=read_nocc_mask(nocc) & valid if nocc.is_file() else None,
        calib=read_calib(calib) if calib.is_file() else None,
        **extra,
    )
