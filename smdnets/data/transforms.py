"""Training transforms on :class:`~smdnets.data.StereoSample` (torch, deterministic by generator).

Every transform is a callable ``t(sample, generator=None) -> StereoSample`` returning a new
sample (the input is not modified). Randomness is drawn from ``generator`` (a CPU
``torch.Generator``; None = torch's global RNG), so a dataset that seeds one generator per item
gets reproducible augmentation. :class:`Compose` passes the same generator down the chain.

Grids and units (the book's method page, section Conventions): images (C, h, w) are at the INPUT
resolution, GT maps (H, W) at the GT resolution with ``H = h * scale``, disparities in INPUT pixels.
With the half-pixel convention an input crop at integer offset (oy, ox) of size (ch, cw) covers
exactly the GT rows [oy * scale, (oy + ch) * scale) and columns [ox * scale, (ox + cw) * scale).

Order: geometric and photometric transforms first, :class:`SamplePoints` LAST (the others
refuse samples that already carry points, whose GT values they would invalidate).
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F

from ..sampling import dda_points, random_points
from .sample import StereoSample

__all__ = [
    "ChromaticAugment",
    "Compose",
    "HorizontalFlipSwap",
    "RandomCrop",
    "Resize",
    "SamplePoints",
    "VerticalFlip",
]

_GT_MAPS = ("disp", "valid", "disp_right", "valid_right", "nocc", "edges")


def _uniform(lo_hi, generator, size=()) -> torch.Tensor:
    lo, hi = float(lo_hi[0]), float(lo_hi[1])
    return lo + (hi - lo) * torch.rand(size, generator=generator, dtype=torch.float64)


def _no_points(sample: StereoSample, what: str) -> None:
    if sample.coords is not None:
        raise ValueError(
            f"{what} cannot be applied to sample {sample.name!r}: it already has query points "
            "(coords/values); put SamplePoints last in the Compose"
        )


def _map_all(sample: StereoSample, image_fn, gt_fn, **changes) -> StereoSample:
    """New sample with image_fn applied to left/right and gt_fn to every GT map present."""
    new = {
        k: (None if getattr(sample, k) is None else fn(getattr(sample, k)))
        for keys, fn in ((("left", "right"), image_fn), (_GT_MAPS, gt_fn))
        for k in keys
    }
    return dataclasses.replace(sample, **{**new, **changes})


class Compose:
    """Apply transforms in order, sharing one generator: ``Compose([t1, t2])(sample, gen)``."""

    def __init__(self, transforms) -> None:
        self.transforms = list(transforms)

    def __call__(self, sample: StereoSample, generator: torch.Generator | None = None):
        for t in self.transforms:
            sample = t(sample, generator)
        return sample

    def __repr__(self) -> str:
        return f"Compose({self.transforms!r})"


class RandomCrop:
    """Random crop of the input with the matching GT region (GT crop = input crop * scale).

    A crop without a single valid GT pixel (sparse GT such as KITTI's LiDAR, which leaves the
    sky empty, under a crop much smaller than the image) cannot give training points: its
    position is drawn again, up to ``attempts`` draws in all. Dense GT never redraws, so the
    generator is consumed exactly as by one draw and the crops are those of a single draw.

    Args:
        size_input: (h, w) of the crop in INPUT px; or give ``size_gt`` (H, W) in GT px
            (the paper: 1536 x 2048 at GT resolution), which must be a multiple of the scale.
        attempts: positions drawn at most before giving up on a sample.
    Raises (at call):
        ValueError: crop larger than the input, non-integer scale, GT size != input * scale,
            or no valid GT pixel in ``attempts`` crops (the message names the sample).
    """

    def __init__(self, size_input=None, *, size_gt=None, attempts: int = 100) -> None:
        if (size_input is None) == (size_gt is None):
            raise ValueError("RandomCrop needs exactly one of size_input=(h, w) or size_gt=(H, W)")
        if int(attempts) < 1:
            raise ValueError(f"RandomCrop needs attempts >= 1, got {attempts}")
        self.size_input = None if size_input is None else tuple(int(v) for v in size_input)
        self.size_gt = None if size_gt is None else tuple(int(v) for v in size_gt)
        self.attempts = int(attempts)

    def __call__(self, sample: StereoSample, generator=None) -> StereoSample:
        _no_points(sample, "RandomCrop")
        s = round(sample.scale)
        (h, w), (H, W) = sample.input_size, sample.gt_size
        if abs(sample.scale - s) > 1e-6 or (H, W) != (h * s, w * s):
            raise ValueError(
                f"RandomCrop needs GT = input * integer scale, got input {h}x{w}, GT {H}x{W}, "
                f"scale {sample.scale} (sample {sample.name!r}); crop before Resize"
            )
        if self.size_input is not None:
            ch, cw = self.size_input
        else:
            if self.size_gt[0] % s or self.size_gt[1] % s:
                raise ValueError(f"size_gt {self.size_gt} is not a multiple of the scale {s}")
            ch, cw = self.size_gt[0] // s, self.size_gt[1] // s
        if ch > h or cw > w:
            raise ValueError(f"crop {ch}x{cw} (input px) is larger than the input {h}x{w}")
        for _ in range(self.attempts):
            oy = int(torch.randint(h - ch + 1, (), generator=generator))
            ox = int(torch.randint(w - cw + 1, (), generator=generator))
            if bool(sample.valid[oy * s : (oy + ch) * s, ox * s : (ox + cw) * s].any()):
                break
        else:
            raise ValueError(
                f"sample {sample.name!r}: none of {self.attempts} random {ch}x{cw} crops (input "
                "px) holds a valid GT pixel; use a larger crop (data.crop) or drop the sample"
            )
        return _map_all(
            sample,
            lambda img: img[:, oy : oy + ch, ox : ox + cw],
            lambda m: m[oy * s : (oy + ch) * s, ox * s : (ox + cw) * s],
        )


class Resize:
    """Rescale the INPUT images only; GT maps stay, disparities are re-expressed in new px.

    Give ``size`` (h, w), or ``width`` (height from the aspect ratio), or ``factor``. Images use
    bilinear interpolation (antialiased when shrinking, align_corners=False: the half-pixel
    convention); ``disp`` values are multiplied by w_new / w and ``scale`` becomes W / w_new.

    Raises (at call):
        ValueError: the new size changes the aspect ratio by more than 2 %.
    """

    def __init__(self, size=None, *, width=None, factor=None) -> None:
        if sum(v is not None for v in (size, width, factor)) != 1:
            raise ValueError("Resize needs exactly one of size=(h, w), width=..., factor=...")
        self.size, self.width, self.factor = size, width, factor

    def __call__(self, sample: StereoSample, generator=None) -> StereoSample:
        _no_points(sample, "Resize")
        h, w = sample.input_size
        if self.size is not None:
            nh, nw = (int(v) for v in self.size)
        elif self.width is not None:
            nw = int(self.width)
            nh = max(1, round(h * nw / w))
        else:
            nh, nw = max(1, round(h * self.factor)), max(1, round(w * self.factor))
        fx, fy = nw / w, nh / h
        if abs(fx - fy) > 0.02 * fx:
            raise ValueError(
                f"Resize {h}x{w} -> {nh}x{nw} changes the aspect ratio ({fy:.3f} vs {fx:.3f}); "
                "disparity units need one factor: use width=... or factor=..."
            )

        def image(img):
            out = F.interpolate(
                img[None], size=(nh, nw), mode="bilinear", align_corners=False, antialias=fx < 1
            )
            return out[0].clamp(0.0, 1.0)

        def gt(m):
            return m * fx if m.is_floating_point() else m

        return _map_all(sample, image, gt, scale=sample.scale / fx)


class ChromaticAugment:
    """Random gamma, brightness and per-channel colour gains, identical for both views.

    ``out = clip(img ** gamma * brightness * color[c], 0, 1)`` with each factor uniform in
    its (lo, hi) range (one colour gain per channel). ``right=False`` leaves the right image
    untouched (e.g. the active variant's reference pattern).
    """

    def __init__(
        self, brightness=(0.8, 1.2), gamma=(0.8, 1.2), color=(0.8, 1.2), *, right=True
    ) -> None:
        self.brightness, self.gamma, self.color, self.right = brightness, gamma, color, right

    def __call__(self, sample: StereoSample, generator=None) -> StereoSample:
        _no_points(sample, "ChromaticAugment")
        g = float(_uniform(self.gamma, generator))
        b = float(_uniform(self.brightness, generator))
        c = _uniform(self.color, generator, (sample.left.shape[0],)).to(sample.left.dtype)

        def aug(img):
            gain = (b * c).to(img.device)[:, None, None]
            return (img.clamp(0.0, 1.0) ** g * gain).clamp(0.0, 1.0)

        right = sample.right
        if right is not None and self.right:
            right = aug(right)
        return dataclasses.replace(sample, left=aug(sample.left), right=right)


class HorizontalFlipSwap:
    """Mirror both views left-right and swap them (a valid stereo pair with positive disparity).

    new left = flip(right), new right = flip(left), new disp = flip(disp_right), new
    disp_right = flip(disp) (valid masks likewise): if L(x) = R(x - d(x)) before, then
    L'(x) = R'(x - d'(x)) after. ``nocc`` and ``edges`` belong to the old left view and are
    dropped (None). Applied with probability ``p``.

    Raises (at call, when applied):
        ValueError: the sample has no right image or no right GT (``disp_right``).
    """

    def __init__(self, p: float = 0.5) -> None:
        self.p = float(p)

    def __call__(self, sample: StereoSample, generator=None) -> StereoSample:
        if float(torch.rand((), generator=generator)) >= self.p:
            return sample
        _no_points(sample, "HorizontalFlipSwap")
        if sample.right is None or sample.disp_right is None or sample.valid_right is None:
            raise ValueError(
                f"HorizontalFlipSwap needs the right image and the right-view GT (disp_right, "
                f"valid_right); sample {sample.name!r} has "
                f"{'no right image' if sample.right is None else 'no right GT'}: load a dataset "
                "with right disparities (e.g. right_disparity=True) or use VerticalFlip (a "
                "training: --set data.flip=false)"
            )

        def flip(t):
            return torch.flip(t, dims=(-1,))

        return dataclasses.replace(
            sample,
            left=flip(sample.right),
            right=flip(sample.left),
            disp=flip(sample.disp_right),
            valid=flip(sample.valid_right),
            disp_right=flip(sample.disp),
            valid_right=flip(sample.valid),
            nocc=None,
            edges=None,
        )


class VerticalFlip:
    """Flip both views and every GT map upside down (rectification is preserved); prob. ``p``."""

    def __init__(self, p: float = 0.5) -> None:
        self.p = float(p)

    def __call__(self, sample: StereoSample, generator=None) -> StereoSample:
        if float(torch.rand((), generator=generator)) >= self.p:
            return sample
        _no_points(sample, "VerticalFlip")
        return _map_all(sample, lambda t: torch.flip(t, (-2,)), lambda t: torch.flip(t, (-2,)))


class SamplePoints:
    """Attach exactly ``n`` training points (Sec. 3.4): ``coords`` (n, 2) and ``values`` (n,).

    Points are drawn on the GT grid by :func:`smdnets.sampling.random_points` or
    :func:`~smdnets.sampling.dda_points` (``rho`` in GT px, ``threshold`` in the disparity's
    INPUT px) among valid GT pixels, with replacement, then expressed in INPUT px:
    ``coords = coords_gt / scale``; ``values`` = GT disparity at the points (input px).
    """

    def __init__(self, n: int, method: str = "random", rho: int = 10, threshold: float = 1.0):
        if method not in ("random", "dda"):
            raise ValueError(f"SamplePoints method must be 'random' or 'dda', got {method!r}")
        if int(n) <= 0:
            raise ValueError(f"SamplePoints needs n > 0, got {n}")
        self.n, self.method, self.rho, self.threshold = int(n), method, int(rho), float(threshold)

    def __call__(self, sample: StereoSample, generator=None) -> StereoSample:
        if not bool(sample.valid.any()):
            raise ValueError(f"sample {sample.name!r} has no valid GT pixel to sample points from")
        if self.method == "random":
            coords, values = random_points(sample.disp, self.n, sample.valid, generator)
        else:
            coords, values = dda_points(
                sample.disp, self.n, self.rho, self.threshold, sample.valid, generator
            )
        if coords.shape != (self.n, 2):
            raise ValueError(
                f"sampler returned {tuple(coords.shape)} points, expected ({self.n}, 2)"
            )
        coords = (coords / sample.scale).to(torch.float32)
        return dataclasses.replace(sample, coords=coords, values=values.to(torch.float32))
