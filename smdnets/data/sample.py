"""The sample type shared by every dataset, batching, and helpers to build samples.

Units and grids (the book's method page, section Conventions): images are float32 (C, h, w)
in [0, 1] at the network INPUT resolution; ground truth is at its own (GT) resolution (H, W)
and is expressed in pixels of the INPUT image, i.e. a dataset divides GT-resolution
disparities by ``scale = W / w``. With the half-pixel convention, GT pixel centres map to
input coordinates by ``x_in = x_gt / scale``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from smdnets.arrays import isfinite

__all__ = [
    "StereoSample",
    "check_pair",
    "collate",
    "image_to_tensor",
    "make_sample",
    "require_paths",
    "resize_image",
]

_OPTIONAL_MAPS = ("disp_right", "valid_right", "nocc", "edges")


@dataclass
class StereoSample:
    """One stereo pair with ground truth.

    Attributes:
        left: float32 (C, h, w) in [0, 1], input resolution (C = 3, or 1 for grey/active).
        right: float32 (C, h, w) or None (monocular; active: the reference pattern).
        disp: float32 (H, W) left-view disparity at GT resolution, in INPUT pixels; 0 where
            invalid.
        valid: bool (H, W) where ``disp`` holds ground truth.
        disp_right, valid_right: the same for the right view (optional).
        nocc: bool (H, W), non-occluded pixels with GT (optional).
        edges: bool (H, W), object boundaries (e.g. KITTI instance boundaries; optional).
        calib: calibration dict (optional, see :func:`smdnets.data.io.read_calib`).
        name: identifier, e.g. ``"Adirondack"`` or ``"00000/00012"``.
        scale: GT / input size factor (W / w), 1.0 when GT is at input resolution.
        coords: float32 (N, 2) query points (x, y) in INPUT pixels (optional).
        values: float32 (N,) GT disparity at ``coords``, input pixels (optional).
    """

    left: Tensor
    right: Tensor | None
    disp: Tensor
    valid: Tensor
    disp_right: Tensor | None = None
    valid_right: Tensor | None = None
    nocc: Tensor | None = None
    edges: Tensor | None = None
    calib: dict | None = None
    name: str = ""
    scale: float = 1.0
    coords: Tensor | None = None
    values: Tensor | None = None

    @property
    def input_size(self) -> tuple[int, int]:
        """(h, w) of the input images."""
        return tuple(self.left.shape[-2:])

    @property
    def gt_size(self) -> tuple[int, int]:
        """(H, W) of the ground truth."""
        return tuple(self.disp.shape[-2:])

    def validate(self) -> StereoSample:
        """Check shapes, dtypes and values; return ``self`` or raise ValueError/TypeError."""
        check_pair(self.left, self.right)
        if self.disp.ndim != 2 or self.disp.dtype != torch.float32:
            raise ValueError(
                f"{self.name}: disp must be float32 (H, W), got {self.disp.dtype} "
                f"{tuple(self.disp.shape)}"
            )
        if self.valid.shape != self.disp.shape or self.valid.dtype != torch.bool:
            raise ValueError(
                f"{self.name}: valid must be bool with the shape of disp {tuple(self.disp.shape)},"
                f" got {self.valid.dtype} {tuple(self.valid.shape)}"
            )
        # finite wherever valid (one pass, no gather of the valid pixels)
        if not bool(isfinite(self.disp).logical_or_(~self.valid).all()):
            raise ValueError(f"{self.name}: disp has NaN/inf at pixels marked valid")
        for key in _OPTIONAL_MAPS:
            value = getattr(self, key)
            if value is not None and value.shape != self.disp.shape:
                raise ValueError(
                    f"{self.name}: {key} has shape {tuple(value.shape)}, expected the GT shape "
                    f"{tuple(self.disp.shape)}"
                )
        if not self.scale > 0:
            raise ValueError(f"{self.name}: scale must be positive, got {self.scale}")
        if (self.coords is None) != (self.values is None):
            raise ValueError(f"{self.name}: coords and values must be given together")
        if self.coords is not None and (
            self.coords.ndim != 2
            or self.coords.shape[1] != 2
            or self.values.shape[0] != len(self.coords)
        ):
            raise ValueError(
                f"{self.name}: coords must be (N, 2) and values (N,), got "
                f"{tuple(self.coords.shape)} and {tuple(self.values.shape)}"
            )
        return self


def check_pair(left: Tensor, right: Tensor | None, *, channels: tuple[int, ...] = (1, 3)) -> None:
    """Check a left/right image pair: finite (C, h, w) float tensors of the same size and channels.

    Raises:
        TypeError: not tensors / not floating point. ValueError: shape or channel mismatch,
        NaN or inf values.
    """
    for label, img in (("left", left), ("right", right)):
        if img is None:
            if label == "left":
                raise ValueError("left image is missing")
            continue
        if not isinstance(img, Tensor):
            raise TypeError(f"{label} must be a torch.Tensor (C, h, w), got {type(img).__name__}")
        if img.ndim != 3:
            raise ValueError(f"{label} must be (C, h, w), got shape {tuple(img.shape)}")
        if not img.is_floating_point():
            raise TypeError(f"{label} must be floating point in [0, 1], got {img.dtype}")
        if img.shape[0] not in channels:
            raise ValueError(
                f"{label} must have {' or '.join(map(str, channels))} channels, got "
                f"{img.shape[0]} (shape {tuple(img.shape)})"
            )
        if not bool(isfinite(img).all()):
            raise ValueError(
                f"{label} image contains NaN or inf values; images must be finite floats in "
                "[0, 1] (check the decoder or the normalisation)"
            )
    if right is not None and left.shape != right.shape:
        raise ValueError(
            f"left and right must have the same size, got {tuple(left.shape)} and "
            f"{tuple(right.shape)}"
        )


def collate(samples: list[StereoSample]) -> dict:
    """Stack samples into a batch (use as ``DataLoader(collate_fn=collate)``).

    Returns:
        dict with (B, ...) tensors for every tensor field present in ALL samples (fields that
        are None everywhere are dropped), ``scale`` as a (B,) float32 tensor, ``name`` as a list
        of str and ``calib`` as a list of dicts (when any sample has one).
    Raises:
        ValueError: a field is None in some samples only, or shapes differ (crop first).
    """
    if not samples:
        raise ValueError("collate needs at least one sample")
    batch: dict = {}
    for f in fields(StereoSample):
        key = f.name
        values = [getattr(s, key) for s in samples]
        if key == "name":
            batch[key] = list(values)
            continue
        if key == "scale":
            batch[key] = torch.tensor([float(v) for v in values], dtype=torch.float32)
            continue
        present = [v is not None for v in values]
        if not any(present):
            continue
        if key == "calib":
            batch[key] = list(values)
            continue
        if not all(present):
            missing = [s.name for s, p in zip(samples, present) if not p]
            raise ValueError(f"cannot collate '{key}': it is None for samples {missing}")
        shapes = {tuple(v.shape) for v in values}
        if len(shapes) > 1:
            raise ValueError(
                f"cannot collate '{key}': shapes differ {sorted(shapes)}; crop or resize the "
                "samples to a common size (smdnets.data.transforms) or use batch_size=1"
            )
        batch[key] = torch.stack(values)
    return batch


def image_to_tensor(img: np.ndarray) -> Tensor:
    """(H, W, C) float32 array in [0, 1] -> (C, H, W) float32 tensor."""
    if img.ndim != 3:
        raise ValueError(f"expected an (H, W, C) image, got shape {img.shape}")
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32))


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an (H, W, C) float image to ``size`` = (h, w).

    Shrinking uses area averaging (the box filter that maps GT to input under the half-pixel
    convention); enlarging uses bilinear interpolation.
    """
    h, w = size
    if (h, w) == img.shape[:2]:
        return img
    shrink = h <= img.shape[0] and w <= img.shape[1]
    out = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return out[..., None] if out.ndim == 2 else out


def scaled_size(size: tuple[int, int], input_scale: float) -> tuple[int, int]:
    """Input (h, w) for a GT of ``size`` (H, W) downscaled by ``input_scale`` (rounded)."""
    if not 0 < input_scale <= 1:
        raise ValueError(f"input_scale must be in (0, 1], got {input_scale}")
    return max(1, round(size[0] * input_scale)), max(1, round(size[1] * input_scale))


def make_sample(
    left: np.ndarray,
    right: np.ndarray | None,
    disp: np.ndarray,
    valid: np.ndarray,
    *,
    name: str,
    input_scale: float = 1.0,
    disp_right: np.ndarray | None = None,
    valid_right: np.ndarray | None = None,
    nocc: np.ndarray | None = None,
    edges: np.ndarray | None = None,
    calib: dict | None = None,
) -> StereoSample:
    """Build a validated sample from numpy arrays at their stored resolutions.

    Images (H_img, W_img, C) may be smaller than the GT (H, W) on disk (UnrealStereo4K's
    960x540 copy); they are further resized by ``input_scale`` (relative to the GT size, area
    filter). The factor ``scale = W / w_input`` (GT width / input width) divides the GT
    disparities (stored in GT pixels) so that they are expressed in INPUT pixels.
    """
    H, W = disp.shape
    if input_scale != 1.0:
        size = scaled_size((H, W), input_scale)
        left = resize_image(left, size)
        right = None if right is None else resize_image(right, size)
    h, w = left.shape[:2]
    scale = W / w
    if abs(H / h - scale) > 0.02 * scale:
        raise ValueError(
            f"{name}: image {h}x{w} and GT {H}x{W} have different aspect ratios "
            f"(factors {H / h:.3f} vs {scale:.3f})"
        )

    def gt(d: np.ndarray | None) -> Tensor | None:
        return None if d is None else torch.from_numpy(np.ascontiguousarray(d / scale, np.float32))

    def mask(m: np.ndarray | None) -> Tensor | None:
        return None if m is None else torch.from_numpy(np.ascontiguousarray(m, dtype=bool))

    sample = StereoSample(
        left=image_to_tensor(left),
        right=None if right is None else image_to_tensor(right),
        disp=gt(disp),
        valid=mask(valid),
        disp_right=gt(disp_right),
        valid_right=mask(valid_right),
        nocc=mask(nocc),
        edges=mask(edges),
        calib=calib,
        name=name,
        scale=float(scale),
    )
    return sample.validate()


def require_paths(dataset: str, root: str | Path, expected: dict[str, str | Path]) -> None:
    """Raise FileNotFoundError listing every expected path (label -> path) that is missing.

    Used by the dataset constructors so that a wrong root names exactly what was looked for.
    """
    missing = {k: Path(v) for k, v in expected.items() if not Path(v).exists()}
    if missing:
        lines = "\n".join(f"  - {k}: {p}" for k, p in missing.items())
        raise FileNotFoundError(
            f"{dataset}: dataset not found under root {root}; expected:\n{lines}\n"
            "Download it with the matching data_scripts/download_*.py script or fix the root."
        )
