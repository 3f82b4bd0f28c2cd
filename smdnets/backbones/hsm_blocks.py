"""Building blocks of HSMNet (Yang et al., CVPR 2019, "Hierarchical Deep Stereo Matching on
High-resolution Images"), written after the layer list of the public reference implementation
(gengshan-y/high-res-stereo, ``models/utils.py`` and ``models/submodule.py``).

Two families live here:

- 2D: :class:`HierarchicalFeatures`, the U-Net feature extractor (ResNet-like encoder down to
  1/64, ICNet-style pyramid pooling on the coarsest map, decoder back to 1/8, and 1x1
  projections that give the matching features at 1/64, 1/32, 1/16 and 1/8).
- 3D: :func:`diff_volume` (absolute-difference feature volume), :class:`DecoderBlock3d`
  (residual 3D convolutions, optional volumetric pyramid pooling, a classifier that turns the
  volume into matching logits, optional x2 up-sampling towards the next scale).

Spatial resampling follows the package's half-pixel convention (``align_corners=False``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "HSMWidth",
    "HSM_WIDTHS",
    "PROJ_SCALES",
    "HierarchicalFeatures",
    "DecoderBlock3d",
    "diff_volume",
    "pool_sizes",
]


@dataclass(frozen=True)
class HSMWidth:
    """Channel plan of HSMNet. ``HSM_WIDTHS["full"]`` is the published (reference) configuration.

    Attributes:
        stem: channels of the three stem convolutions (output at 1/2 resolution).
        encoder: channels of the residual stages at 1/8, 1/16, 1/32, 1/64.
        up: channels of each 2D up-convolution of the decoder.
        iconv: channels of the 2D decoder fusions at 1/32, 1/16, 1/8.
        proj: channels of the matching features at 1/64, 1/32, 1/16, 1/8.
        volume: channels of the 3D decoders (the up-sampled volume carries ``volume // 2``).
        nconvs: residual 3D blocks of the decoders at 1/64, 1/32, 1/16, 1/8.
    """

    stem: tuple[int, int, int] = (16, 16, 32)
    encoder: tuple[int, int, int, int] = (64, 128, 128, 128)
    up: int = 64
    iconv: tuple[int, int, int] = (128, 128, 64)
    proj: tuple[int, int, int, int] = (32, 16, 16, 16)
    volume: int = 32
    nconvs: tuple[int, int, int, int] = (6, 6, 6, 5)

    @property
    def encoder_dim(self) -> int:
        """Channels of the encoder/decoder maps given to the SMD head (stem + three fusions)."""
        return self.stem[2] + sum(self.iconv)


HSM_WIDTHS: dict[str, HSMWidth] = {
    "full": HSMWidth(),
    # 137,228 parameters (23x fewer): forward+backward on a 64x128 pair in ~0.1 s on CPU.
    "tiny": HSMWidth(
        stem=(8, 8, 16),
        encoder=(16, 32, 32, 32),
        up=16,
        iconv=(32, 32, 16),
        proj=(8, 4, 4, 4),
        volume=8,
        nconvs=(1, 1, 1, 1),
    ),
}


def pool_sizes(sizes: tuple[int, ...]) -> list[int]:
    """Four pyramid pooling factors, evenly spaced in [1, min(sizes) // 2] (reference rule).

    The reference uses ``np.linspace(1, min(sizes) // 2, 4)`` and divides by zero on maps smaller
    than 2 pixels; we clamp the upper end to 1 so small inputs pool globally instead.
    """
    top = max(1, min(sizes) // 2)
    return [int(p) for p in np.linspace(1, top, 4, dtype=int)]


class _OneValueSafe:
    """BatchNorm mixin that tolerates one value per channel in training.

    Globally pooled pyramid branches give a single value per channel when the batch has one
    sample; plain BatchNorm raises there. We then normalise with the running statistics (left
    untouched), so gradients still reach every parameter. Otherwise identical to BatchNorm.
    """

    def forward(self, input: Tensor) -> Tensor:
        if self.training and input.numel() // input.shape[1] <= 1:
            return F.batch_norm(
                input,
                self.running_mean,
                self.running_var,
                self.weight,
                self.bias,
                False,
                0.0,
                self.eps,
            )
        return super().forward(input)


class _BatchNorm2d(_OneValueSafe, nn.BatchNorm2d):
    """:class:`torch.nn.BatchNorm2d` that tolerates one value per channel (see the mixin)."""


class _BatchNorm3d(_OneValueSafe, nn.BatchNorm3d):
    """:class:`torch.nn.BatchNorm3d` that tolerates one value per channel (see the mixin)."""


def _bn(channels: int, dims: int) -> nn.Module:
    """BatchNorm over 2D or 3D maps, tolerant of one value per channel."""
    return _BatchNorm2d(channels) if dims == 2 else _BatchNorm3d(channels)


def _conv_bn(
    cin: int, cout: int, kernel: int, *, stride: int = 1, dims: int = 2, act: bool = True
) -> nn.Sequential:
    """Convolution (no bias) + BatchNorm, followed by LeakyReLU(0.1) in 2D when ``act``."""
    conv_cls = nn.Conv2d if dims == 2 else nn.Conv3d
    layers: list[nn.Module] = [
        conv_cls(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
        _bn(cout, dims),
    ]
    if act:
        layers.append(nn.LeakyReLU(0.1, inplace=True) if dims == 2 else nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class _Residual2d(nn.Module):
    """ResNet basic block of the reference: conv-BN-LReLU, conv-BN, + (projected) input.

    Like the reference, no activation after the sum.
    """

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            _conv_bn(cin, cout, 3, stride=stride), _conv_bn(cout, cout, 3, act=False)
        )
        self.short = None
        if stride != 1 or cin != cout:
            self.short = _conv_bn(cin, cout, 1, stride=stride, act=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.body(x) + (x if self.short is None else self.short(x))


class _PyramidPool2d(nn.Module):
    """ICNet-style pyramid pooling by summation: relu((x + sum_i 0.25 up(conv_i(pool_i(x)))) / 2).

    Branch ``i`` averages over windows (H/p_i, W/p_i) with p_i the pooling factors in decreasing
    order (branch 0 is the finest, as in the reference).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.paths = nn.ModuleList(_conv_bn(channels, channels, 1) for _ in range(4))

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        out = x
        for path, p in zip(self.paths, pool_sizes((h, w))[::-1]):
            kernel = (h // p, w // p)
            y = path(F.avg_pool2d(x, kernel, stride=kernel))
            out = out + 0.25 * F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
        return F.relu(out / 2.0)


class _UpConv2d(nn.Sequential):
    """Nearest x2 up-sampling followed by conv-BN-LReLU (the reference's ``upconv``)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(nn.Upsample(scale_factor=2, mode="nearest"), _conv_bn(cin, cout, 3))


#: Scales (input px per cell) of the matching-feature projections, coarse to fine.
PROJ_SCALES = (64, 32, 16, 8)


class HierarchicalFeatures(nn.Module):
    """HSM's 2D U-Net feature extractor (reference ``unet``), applied to one batch of images.

    Args (constructor):
        in_channels: image channels (3 for RGB, 1 for the active grey image and dot pattern).
        width: channel plan.
        proj_scales: which matching-feature projections to build and run, a subset of
        :data:`PROJ_SCALES` (default: all four, HSMNet; the official SMD-Nets HSMNet uses the
        1/8 one only, and unbuilt projections have no parameters).

    Forward: ``x`` (B, in_channels, H, W) with H, W multiples of 64. Returns a dict with
        ``proj``: matching features at the ``proj_scales`` s (1/64, 1/32, 1/16, 1/8 by default),
        shapes (B, width.proj[i], H/s, W/s); ``enc``: head features [stem (1/2), fusion (1/8),
        fusion (1/16), fusion (1/32)], the tensors the official SMD-Nets code samples for its
        head.
    """

    def __init__(
        self, in_channels: int, width: HSMWidth, *, proj_scales: tuple[int, ...] = PROJ_SCALES
    ) -> None:
        super().__init__()
        s, e, u, ic, pj = width.stem, width.encoder, width.up, width.iconv, width.proj
        self.stem = nn.Sequential(
            _conv_bn(in_channels, s[0], 3, stride=2),
            _conv_bn(s[0], s[1], 3),
            _conv_bn(s[1], s[2], 3),
        )
        self.res8 = _Residual2d(s[2], e[0], stride=2)  # after the stride-2 max pool: 1/4 -> 1/8
        self.res16 = _Residual2d(e[0], e[1], stride=2)
        self.res32 = _Residual2d(e[1], e[2], stride=2)
        self.res64 = _Residual2d(e[2], e[3], stride=2)
        self.spp = _PyramidPool2d(e[3])
        self.up64 = _UpConv2d(e[3], u)
        self.fuse32 = _conv_bn(e[2] + u, ic[0], 3)
        self.up32 = _UpConv2d(ic[0], u)
        self.fuse16 = _conv_bn(e[1] + u, ic[1], 3)
        self.up16 = _UpConv2d(ic[1], u)
        self.fuse8 = _conv_bn(e[0] + u, ic[2], 3)
        unknown = set(proj_scales) - set(PROJ_SCALES)
        if unknown or not proj_scales:
            raise ValueError(
                f"proj_scales must be a non-empty subset of {PROJ_SCALES}, got {proj_scales!r}"
            )
        # Same creation order as before for the default (the RNG draws of the layers' init).
        self.proj_scales = tuple(s for s in PROJ_SCALES if s in proj_scales)
        for s, cin, cout in zip(PROJ_SCALES, (e[3], ic[0], ic[1], ic[2]), pj):
            if s in self.proj_scales:
                self.add_module(f"proj{s}", _conv_bn(cin, cout, 1))

    def forward(self, x: Tensor) -> dict[str, list[Tensor]]:
        c2 = self.stem(x)
        c8 = self.res8(F.max_pool2d(c2, 3, stride=2, padding=1))
        c16 = self.res16(c8)
        c32 = self.res32(c16)
        c64 = self.spp(self.res64(c32))
        d32 = self.fuse32(torch.cat([c32, self.up64(c64)], dim=1))
        d16 = self.fuse16(torch.cat([c16, self.up32(d32)], dim=1))
        d8 = self.fuse8(torch.cat([c8, self.up16(d16)], dim=1))
        maps = dict(zip(PROJ_SCALES, (c64, d32, d16, d8)))
        proj = [getattr(self, f"proj{s}")(maps[s]) for s in self.proj_scales]
        return {"proj": proj, "enc": [c2, d8, d16, d32]}


def diff_volume(left: Tensor, right: Tensor, num_disp: int) -> Tensor:
    """Absolute-difference feature volume (reference ``feature_vol``, left view).

    Args:
        left, right: (B, C, h, w) features of the two views on the same grid.
        num_disp: number of disparity hypotheses, shifts 0..num_disp-1 in pixels of this grid.

    Returns:
        (B, C, num_disp, h, w); entry ``[:, :, i, :, x] = |left[..., x] - right[..., x - i]|``, zero
        where x - i < 0.
    """
    w = left.shape[-1]
    slices = []
    for i in range(num_disp):
        if i == 0:
            slices.append((left - right).abs())
        elif i < w:
            slices.append(F.pad((left[..., i:] - right[..., : w - i]).abs(), (i, 0)))
        else:  # shift beyond the image: no overlap
            slices.append(left.new_zeros(left.shape))
    return torch.stack(slices, dim=2)


class _Residual3d(nn.Module):
    """Residual 3D block (reference ``sepConv3dBlock``): relu(x' + BN(conv(relu(BN(conv(x)))))).

    ``x'`` is ``x`` or its 1x1x1 projection (+BN) when channels change or ``stride_d`` > 1
    (the stride acts on the disparity axis only).
    """

    def __init__(self, cin: int, cout: int, stride_d: int = 1) -> None:
        super().__init__()
        stride = (stride_d, 1, 1)
        self.conv1 = nn.Sequential(
            nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False), _bn(cout, 3)
        )
        self.conv2 = _conv_bn(cout, cout, 3, dims=3, act=False)
        self.short = None
        if cin != cout or stride_d != 1:
            self.short = nn.Sequential(
                nn.Conv3d(cin, cout, 1, stride=stride, bias=False), _bn(cout, 3)
            )

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv2(F.relu(self.conv1(x)))
        return F.relu(out + (x if self.short is None else self.short(x)))


class DecoderBlock3d(nn.Module):
    """One scale of HSM's coarse-to-fine 3D decoder (reference ``decoderBlock``).

    Args:
        nconvs: number of residual 3D blocks.
        cin, channels: input and working channels.
        stride_d: disparity stride of the first block (2 at the finest scale: halves the bins).
        up: also return the volume up-sampled x2 in (D, H, W) with ``channels // 2`` channels,
            the input of the next finer scale.
        pool: volumetric pyramid pooling after the residual blocks (coarse scales).

    Forward: ``x`` (B, cin, D, h, w) -> ``(up_volume, logits)`` with ``up_volume``
    (B, channels // 2, 2 D', 2h, 2w) or None, and ``logits`` (B, D', h, w) matching logits over the
    block's disparity bins (D' = ceil(D / stride_d)), or None when ``classify`` is False (the
    reference skips the classifier of non-final scales at test time).
    """

    def __init__(
        self, nconvs: int, cin: int, channels: int, *, stride_d: int = 1, up: bool, pool: bool
    ) -> None:
        super().__init__()
        blocks = [_Residual3d(cin, channels, stride_d)]
        blocks += [_Residual3d(channels, channels) for _ in range(nconvs - 1)]
        self.convs = nn.Sequential(*blocks)
        self.pool = None
        if pool:
            self.pool = nn.ModuleList(
                _conv_bn(channels, channels, 1, dims=3, act=False) for _ in range(4)
            )
        self.classify = nn.Sequential(
            _conv_bn(channels, channels, 3, dims=3, act=True),
            nn.Conv3d(channels, 1, 3, padding=1, bias=True),
        )
        self.up = None
        if up:
            self.up = nn.Sequential(
                nn.Upsample(scale_factor=2, mode="trilinear", align_corners=False),
                _conv_bn(channels, channels // 2, 3, dims=3, act=True),
            )

    def forward(self, x: Tensor, *, classify: bool = True) -> tuple[Tensor | None, Tensor | None]:
        x = self.convs(x)
        if self.pool is not None:
            d, h, w = x.shape[-3:]
            out = x
            # Branch 0 pools globally (factor 1), as in the reference.
            for conv, p in zip(self.pool, pool_sizes((d, h, w))):
                kernel = (d // p, h // p, w // p)
                y = conv(F.avg_pool3d(x, kernel, stride=kernel))
                out = out + 0.25 * F.interpolate(
                    y, size=(d, h, w), mode="trilinear", align_corners=False
                )
            x = F.relu(out / 2.0)
        logits = self.classify(x).squeeze(1) if classify else None
        return (self.up(x) if self.up is not None else None), logits


def init_weights(module: nn.Module) -> None:
    """Reference initialisation: He normal with fan-out for every convolution, zero biases."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.Conv3d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
