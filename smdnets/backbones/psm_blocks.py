"""Building blocks of PSMNet (Chang & Chen, CVPR 2018, "Pyramid Stereo Matching Network").

Layer list follows the public reference implementation (JiaRenChang/PSMNet, ``models/submodule.py``
and ``models/stackhourglass.py``), re-written: 2D residual feature extractor with spatial pyramid
pooling (SPP), concatenation cost volume, 3D hourglass, and the soft-argmin regression.
:func:`groupwise_correlation_volume` (GwcNet, Guo et al. CVPR 2019) is an optional addition to
the concatenation volume, not part of PSMNet. All convolutions are bias-free and followed by
batch normalisation, as in the reference.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "BasicBlock",
    "FeatureExtraction",
    "Hourglass",
    "SPPBranch",
    "classifier",
    "concat_cost_volume",
    "conv_bn",
    "conv_bn_3d",
    "correlation_of_concat",
    "groupwise_correlation_volume",
    "linear_resample_matrix",
    "soft_argmin",
    "upsample_logits",
]


def conv_bn(
    cin: int, cout: int, kernel: int, stride: int, pad: int, dilation: int
) -> nn.Sequential:
    """Conv2d (no bias) + BatchNorm2d; dilated convs pad by ``dilation`` to keep the size."""
    padding = dilation if dilation > 1 else pad
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
    )


def conv_bn_3d(cin: int, cout: int, kernel: int, stride: int, pad: int) -> nn.Sequential:
    """Conv3d (no bias) + BatchNorm3d."""
    return nn.Sequential(
        nn.Conv3d(cin, cout, kernel, stride=stride, padding=pad, bias=False), nn.BatchNorm3d(cout)
    )


class BasicBlock(nn.Module):
    """ResNet basic block without the final ReLU (as in PSMNet): x + bn(conv(relu(bn(conv(x)))))."""

    def __init__(self, cin: int, cout: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(
            conv_bn(cin, cout, 3, stride, 1, dilation), nn.ReLU(inplace=True)
        )
        self.conv2 = conv_bn(cout, cout, 3, 1, 1, dilation)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + skip


def _pool_window(size: int, h: int, w: int) -> int:
    """Side of the SPP averaging window on an (h, w) map.

    The published windows (64, 32, 16, 8 cells at 1/4 resolution) apply unchanged whenever they fit
    the map and leave more than one cell. Smaller inputs (the reference crashes on them) get the
    window clamped to the shorter side, halved while the pooled map would be a single cell, so
    batch normalisation in training always sees more than one value (independent of batch size).
    """
    s = max(1, min(size, h, w))
    while s > 1 and (h // s) * (w // s) < 2:
        s //= 2
    return s


class SPPBranch(nn.Module):
    """Average-pool by ``size`` (window = stride), 1x1 conv_bn + ReLU, bilinear back to the map."""

    def __init__(self, size: int, cin: int, cout: int) -> None:
        super().__init__()
        self.size = size
        self.conv = nn.Sequential(conv_bn(cin, cout, 1, 1, 0, 1), nn.ReLU(inplace=True))

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        s = _pool_window(self.size, h, w)
        y = self.conv(F.avg_pool2d(x, kernel_size=s, stride=s))
        # align_corners=False: the half-pixel convention of the package (modern reference default).
        return F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)


class FeatureExtraction(nn.Module):
    """PSMNet 2D feature extractor: (B, C_in, H, W) -> (B, out_channels, H/4, W/4).

    firstconv: three 3x3 conv_bn+ReLU (the first with stride 2); layer1..layer4: residual stages
    (channels[i], blocks[i]) with strides (1, 2, 1, 1) and dilations (1, 1, 1, 2); SPP on layer4
    with windows ``pool_sizes``; fusion of [layer2, layer4, SPP branches (small window first)]
    by a 3x3 conv_bn+ReLU to ``fuse_channels`` and a 1x1 conv to ``out_channels``.
    """

    def __init__(
        self,
        in_channels: int = 3,
        stem: int = 32,
        channels: Sequence[int] = (32, 64, 128, 128),
        blocks: Sequence[int] = (3, 16, 3, 3),
        spp_channels: int = 32,
        pool_sizes: Sequence[int] = (64, 32, 16, 8),
        fuse_channels: int = 128,
        out_channels: int = 32,
    ) -> None:
        super().__init__()
        self.firstconv = nn.Sequential(
            conv_bn(in_channels, stem, 3, 2, 1, 1),
            nn.ReLU(inplace=True),
            conv_bn(stem, stem, 3, 1, 1, 1),
            nn.ReLU(inplace=True),
            conv_bn(stem, stem, 3, 1, 1, 1),
            nn.ReLU(inplace=True),
        )
        layers, cin = [], stem
        for cout, n, stride, dil in zip(channels, blocks, (1, 2, 1, 1), (1, 1, 1, 2), strict=True):
            stage = [BasicBlock(cin, cout, stride, dil)]
            stage += [BasicBlock(cout, cout, 1, dil) for _ in range(n - 1)]
            layers.append(nn.Sequential(*stage))
            cin = cout
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        self.branches = nn.ModuleList(SPPBranch(s, channels[3], spp_channels) for s in pool_sizes)
        fused_in = channels[1] + channels[3] + spp_channels * len(pool_sizes)
        self.lastconv = nn.Sequential(
            conv_bn(fused_in, fuse_channels, 3, 1, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(fuse_channels, out_channels, 1, bias=False),
        )
        self.out_channels = out_channels

    def forward(self, x: Tensor) -> Tensor:
        raw = self.layer2(self.layer1(self.firstconv(x)))  # 1/4
        skip = self.layer4(self.layer3(raw))
        # Reference order: smallest window (branch4, 8 cells) first, largest (64) last.
        spp = [branch(skip) for branch in reversed(self.branches)]
        return self.lastconv(torch.cat([raw, skip, *spp], dim=1))


def concat_cost_volume(left: Tensor, right: Tensor, num_disp: int) -> Tensor:
    """Concatenation cost volume (PSMNet Sec. 3.3).

    Args:
        left, right: features (B, C, h, w) of the two views at the volume resolution.
        num_disp: number of disparity levels d = 0..num_disp-1 in px of that resolution.

    Returns:
        (B, 2C, num_disp, h, w): at level d and column x, [left(x), right(x - d)]; columns x < d
        (no match inside the image) are zero, as in the reference.
    """
    w = left.shape[-1]
    # Vectorised (no per-level Python loop): window k of the zero-padded right map starts at
    # column k, so it holds right(x + k - (num_disp - 1)); flipping gives level d = num_disp-1-k.
    padded = F.pad(right, (num_disp - 1, 0))
    right_vol = padded.unfold(3, w, 1).flip(3).permute(0, 1, 3, 2, 4)  # (B, C, D, h, w)
    d = torch.arange(num_disp, device=left.device).view(-1, 1, 1)
    x = torch.arange(w, device=left.device).view(1, 1, -1)
    left_vol = left.unsqueeze(2) * (x >= d).to(left.dtype)  # (B, C, D, h, w)
    return torch.cat([left_vol, right_vol], dim=1)


def groupwise_correlation_volume(left: Tensor, right: Tensor, num_disp: int, groups: int) -> Tensor:
    """Group-wise correlation volume (GwcNet, Guo et al. CVPR 2019, Eq. 1).

    The C feature channels are split into ``groups`` groups of C / groups channels; at level d
    and column x, group g holds the mean over its channels of left(x) * right(x - d). It hands
    the 3D convolutions the matching evidence as a product, which a concatenation volume leaves
    them to learn.

    Args:
        left, right: features (B, C, h, w) of the two views at the volume resolution, C a
            multiple of ``groups``.
        num_disp: number of disparity levels d = 0..num_disp-1 in px of that resolution.
        groups: number of channel groups (>= 1).

    Returns:
        (B, groups, num_disp, h, w); columns x < d are zero, as in the concatenation volume.
    """
    return correlation_of_concat(concat_cost_volume(left, right, num_disp), groups)


def correlation_of_concat(volume: Tensor, groups: int) -> Tensor:
    """:func:`groupwise_correlation_volume` from the concatenation volume of the same features
    ((B, 2C, D, h, w), :func:`concat_cost_volume`), which holds the shift and the x < d zeros:
    a network that builds both volumes shifts the right features once."""
    b, c2, d, h, w = volume.shape
    c = c2 // 2
    if groups < 1 or c % groups:
        raise ValueError(f"groups must be >= 1 and divide the {c} feature channels, got {groups}")
    product = volume[:, :c] * volume[:, c:]
    return product.view(b, groups, c // groups, d, h, w).mean(dim=2)


class Hourglass(nn.Module):
    """3D encoder-decoder of the stacked hourglass (1/4 -> 1/8 -> 1/16 -> 1/8 -> 1/4).

    ``forward(x, presqu, postsqu) -> (out, pre, post)``; ``pre``/``post`` are the 1/8 maps passed
    between consecutive hourglasses (the reference's skip connections across hourglasses).
    Volume sides (disparity, height, width) must be multiples of 4.
    """

    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(conv_bn_3d(c, 2 * c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = conv_bn_3d(2 * c, 2 * c, 3, 1, 1)
        self.conv3 = nn.Sequential(conv_bn_3d(2 * c, 2 * c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(conv_bn_3d(2 * c, 2 * c, 3, 1, 1), nn.ReLU(inplace=True))
        self.conv5 = nn.Sequential(
            nn.ConvTranspose3d(2 * c, 2 * c, 3, stride=2, padding=1, output_padding=1, bias=False),
            nn.BatchNorm3d(2 * c),
        )
        self.conv6 = nn.Sequential(
            nn.ConvTranspose3d(2 * c, c, 3, stride=2, padding=1, output_padding=1, bias=False),
            nn.BatchNorm3d(c),
        )

    def forward(
        self, x: Tensor, presqu: Tensor | None, postsqu: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        pre = self.conv2(self.conv1(x))
        pre = F.relu(pre if postsqu is None else pre + postsqu)
        out = self.conv4(self.conv3(pre))
        post = F.relu(self.conv5(out) + (pre if presqu is None else presqu))
        return self.conv6(post), pre, post


def classifier(c: int) -> nn.Sequential:
    """classif1-3: conv_bn_3d + ReLU + Conv3d to one logit per (disparity, y, x) cell."""
    return nn.Sequential(
        conv_bn_3d(c, c, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv3d(c, 1, 3, padding=1, bias=False)
    )


def linear_resample_matrix(n_out: int, n_in: int, *, device=None, dtype=None) -> Tensor:
    """(n_out, n_in) matrix of 1D linear interpolation, ``align_corners=False``.

    Row ``i`` holds the weights of output sample ``i`` at source position
    ``(i + 0.5) * n_in / n_out - 0.5`` (clamped at 0; the upper neighbour is clamped to the last
    sample), exactly the weights ``F.interpolate(..., size=n_out, align_corners=False)`` uses.
    """
    dst = torch.arange(n_out, dtype=torch.float64)
    src = ((dst + 0.5) * (n_in / n_out) - 0.5).clamp(min=0.0)
    lo = src.floor().long().clamp(max=n_in - 1)
    hi = (lo + 1).clamp(max=n_in - 1)
    frac = src - lo
    m = torch.zeros(n_out, n_in, dtype=torch.float64)
    rows = torch.arange(n_out)
    m.index_put_((rows, lo), 1.0 - frac, accumulate=True)
    m.index_put_((rows, hi), frac, accumulate=True)
    return m.to(device=device, dtype=dtype or torch.get_default_dtype())


def upsample_logits(logits: Tensor, max_disp: int, size: tuple[int, int]) -> Tensor:
    """Trilinear upsampling of (B, D/4, h, w) logits to (B, max_disp, H, W) (reference regression).

    align_corners=False: cell centres map by the half-pixel rule in all three axes. Trilinear
    interpolation is separable: computed as three small matrix products (width, height, then
    disparity), which equals ``F.interpolate(mode="trilinear")`` to float rounding and is, with
    its backward, ~10x faster on CPU than PyTorch's trilinear kernels (the backward of those
    was a third of a cpu-profile ``psm-original`` step).
    """
    b, d, h, w = logits.shape
    H, W = (int(v) for v in size)
    kw = {"device": logits.device, "dtype": logits.dtype}
    mw = linear_resample_matrix(W, w, **kw)
    mh = linear_resample_matrix(H, h, **kw)
    md = linear_resample_matrix(max_disp, d, **kw)
    x = torch.matmul(logits, mw.t())  # (B, d, h, W)
    x = torch.matmul(mh, x)  # (B, d, H, W)
    x = torch.matmul(md, x.reshape(b, d, H * W))  # (B, max_disp, H * W)
    return x.reshape(b, max_disp, H, W)


def soft_argmin(logits: Tensor) -> Tensor:
    """Disparity regression (PSMNet Eq. 2): sum_d d * softmax(logits)_d over dim 1 -> (B, H, W).

    The reference applies softmax to the logits (a similarity), not to their negation.
    """
    disp = torch.arange(logits.shape[1], device=logits.device, dtype=logits.dtype)
    return (F.softmax(logits, dim=1) * disp.view(1, -1, 1, 1)).sum(dim=1)
