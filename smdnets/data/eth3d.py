"""ETH3D low-res two-view stereo (training scenes).

Accepted layouts::

    official:  <root>/two_view_training/<scene>/im0.png, im1.png, calib.txt
               <root>/two_view_training_gt/<scene>/disp0GT.pfm, mask0nocc.png
    flat:      <root>/<scene>/im0.png, im1.png, calib.txt, disp0GT.pfm (or disp0.pfm)

``root`` may also be the ``two_view_training`` folder (GT then read from its sibling
``two_view_training_gt``), or ``gt_root`` can be given explicitly. Disparities are PFM (rows
bottom-to-top, +inf = no GT; ETH3D GT is sparse: about half the pixels have none). Images are
grey content stored as RGB PNG. ``calib.txt`` has the Middlebury format.
"""

from __future__ import annotations

import os
from pathlib import Path

from torch.utils.data import Dataset

from . import register_dataset
from .io import read_disparity
from .middlebury import scene_sample
from .sample import StereoSample, require_paths

__all__ = [
    "ETH3D",
    "GT_NAMES",
]

GT_NAMES = ("disp0GT.pfm", "disp0.pfm")


@register_dataset("eth3d")
class ETH3D(Dataset):
    """ETH3D two-view training scenes with GT; ``__getitem__`` returns a StereoSample.

    Args:
        root: see the module docstring.
        split: ``"training"`` (alias ``"all"``); the test scenes have no public GT.
        gt_root: folder with ``<scene>/disp0GT.pfm`` if not beside the images.
        scenes: optional subset of scene names.
        input_scale: downscale the inputs by this factor (GT stays full-resolution).
        transform: optional callable ``StereoSample -> StereoSample``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "training",
        *,
        gt_root: str | os.PathLike | None = None,
        scenes: list[str] | None = None,
        input_scale: float = 1.0,
        transform=None,
    ) -> None:
        if split not in ("training", "all"):
            raise ValueError(f"unknown ETH3D split {split!r}: use 'training' (test GT is private)")
        root = Path(root)
        require_paths("ETH3D", root, {"root folder": root})
        if (root / "two_view_training").is_dir():
            images = root / "two_view_training"
        else:
            images = root
        if gt_root is None and images.name == "two_view_training":
            gt_root = images.parent / "two_view_training_gt"
        self.root, self.images = root, images
        self.gt_root = Path(gt_root) if gt_root is not None else None
        self.input_scale = float(input_scale)
        self.transform = transform
        if scenes is None:
            scenes = sorted(p.parent.name for p in images.glob("*/im0.png"))
        self.scenes = [s for s in scenes if self._gt_path(s) is not None]
        if not self.scenes:
            where = [images / "<scene>" / n for n in GT_NAMES]
            if self.gt_root is not None:
                where.append(self.gt_root / "<scene>" / GT_NAMES[0])
            raise FileNotFoundError(
                f"ETH3D: no scene with images and GT under {root}; expected "
                f"{images}/<scene>/im0.png, im1.png and one of: {', '.join(map(str, where))}"
            )

    def _gt_dirs(self, scene: str) -> list[Path]:
        dirs = [self.images / scene]
        if self.gt_root is not None:
            dirs.append(self.gt_root / scene)
        return dirs

    def _gt_path(self, scene: str) -> Path | None:
        for d in self._gt_dirs(scene):
            for n in GT_NAMES:
                if (d / n).is_file():
                    return d / n
        return None

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, index: int) -> StereoSample:
        scene = self.scenes[index]
        d = self.images / scene
        gt = self._gt_path(scene)
        disp, valid = read_disparity(gt)
        sample = scene_sample(d, gt.parent, disp, valid, name=scene, input_scale=self.input_scale)
        return self.transform(sample) if self.transform is not None else sample
