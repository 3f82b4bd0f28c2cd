"""2D U-Net backbone: a monodepth2-style ResNet encoder-decoder (the paper's 2D architecture).

As in the official SMD-Nets code ("Stereodepth"), the stereo pair is concatenated along channels
(6 channels; 3 for monocular; 2 for active: grey image + reference pattern) and fed to a
ResNet-18 encoder (7x7 stem, max-pool, four stages of two basic blocks: 64/64/128/256/512 channels
at 1/2 .. 1/32) and the monodepth2 depth decoder (3x3 reflection-padded conv + ELU, nearest x2
upsampling, skip connections; 256/128/64/32/16 channels at 1/16 .. 1).

The head receives the decoder outputs at 1/8, 1/4, 1/2 and 1 (128 + 64 + 32 + 16 = 240 channels
at full width), exactly the maps the official code interpolates: coarse maps add context, the
full-resolution map keeps sharp edges. ``original=True`` adds a regression layer on the
full-resolution decoder map: sigmoid * max_disp, input px (the "original" U-Net baseline).
There is no cost volume (``cost_logits`` is None).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .base import WIDTHS, Backbone, BackboneOutput, check_choice, register_backbone

__all__ = [
    "ConvBlock",
    "DepthDecoder",
    "FEATURE_SCALES",
    "ResBlock",
    "ResNetEncoder",
    "UNET_WIDTHS",
    "UNet",
]

UNET_WIDTHS = {
    # ResNet-18 encoder (num_ch_enc of monodepth2) and the monodepth2 decoder (num_ch_dec).
    "full": dict(enc=(64, 64, 128, 256, 512), blocks=(2, 2, 2, 2), dec=(16, 32, 64, 128, 256)),
    "tiny": dict(enc=(16, 16, 32, 64, 128), blocks=(1, 1, 1, 1), dec=(8, 8, 16, 32, 64)),
}
FEATURE_SCALES = (3, 2, 1, 0)  # decoder levels given to the head: 1/8, 1/4, 1/2, 1


class ResBlock(nn.Module):
    """ResNet basic block: relu(x + bn(conv(relu(bn(conv(x)))))), 1x1 projection on change."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNetEncoder(nn.Module):
    """ResNet encoder: (B, C, H, W) -> 5 maps with ``enc`` channels at 1/2, 1/4, ..., 1/32."""

    def __init__(self, cin: int, enc: Sequence[int], blocks: Sequence[int]) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(cin, enc[0], 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(enc[0]),
            nn.LeakyReLU(inplace=True),  # the official SMD-Nets encoder uses a leaky stem ReLU
        )
        stages, c = [], enc[0]
        for i, (cout, n) in enumerate(zip(enc[1:], blocks, strict=True)):
            stride = 1 if i == 0 else 2  # stage 1 follows the stride-2 max-pool
            stage = [ResBlock(c, cout, stride)] + [ResBlock(cout, cout, 1) for _ in range(n - 1)]
            stages.append(nn.Sequential(*stage))
            c = cout
        self.stages = nn.ModuleList(stages)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> list[Tensor]:
        feats = [self.stem(x)]
        x = F.max_pool2d(feats[0], kernel_size=3, stride=2, padding=1)
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


class _ReflectPad1(nn.Module):
    """Reflection padding by 1 px; replication on maps 1 px wide, where nothing can reflect.

    The coarsest decoder level of a 32x64 input is 1x2: monodepth2's ReflectionPad2d would fail
    there although the size is a multiple of the stride.
    """

    def forward(self, x: Tensor) -> Tensor:
        mode = "reflect" if min(x.shape[-2:]) > 1 else "replicate"
        return F.pad(x, (1, 1, 1, 1), mode=mode)


class ConvBlock(nn.Sequential):
    """monodepth2 ConvBlock: reflection pad 1, 3x3 conv (with bias), ELU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(_ReflectPad1(), nn.Conv2d(cin, cout, 3), nn.ELU(inplace=True))


class DepthDecoder(nn.Module):
    """monodepth2 decoder: level i = 4..0 upconv, nearest x2, concat encoder skip i-1, upconv.

    Output level i has ``dec[i]`` channels at 1/2**i of the input.
    """

    def __init__(self, enc: Sequence[int], dec: Sequence[int]) -> None:
        super().__init__()
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(4, -1, -1):
            cin = enc[-1] if i == 4 else dec[i + 1]
            self.upconv0.append(ConvBlock(cin, dec[i]))
            self.upconv1.append(ConvBlock(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i]))

    def forward(self, feats: list[Tensor]) -> dict[int, Tensor]:
        x, outs = feats[-1], {}
        for k, i in enumerate(range(4, -1, -1)):
            x = F.interpolate(self.upconv0[k](x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, feats[i - 1]], dim=1)
            x = self.upconv1[k](x)
            outs[i] = x
        return outs


@register_backbone("unet")
class UNet(Backbone):
    """2D encoder-decoder over the concatenated views.

    Args:
        max_disp: disparity range in input px (scales the sigmoid of the original regression).
        width: "full" (ResNet-18 + monodepth2 decoder) or "tiny" (CPU tests).
        mode: "binocular" (left+right RGB, 6 input channels), "monocular" (left only, 3) or
            "active" (grey image + reference pattern, 2).
        in_channels: channels of one view (default 3, or 1 for active).

    Call: ``unet(left, right, original=False) -> BackboneOutput`` with H, W multiples of 32.
    features = decoder maps at 1/8, 1/4, 1/2, 1 (feature_dim 240 full, 64 tiny).
    """

    modes = ("binocular", "monocular", "active")

    def __init__(
        self,
        *,
        max_disp: int = 192,
        width: str = "full",
        mode: str = "binocular",
        in_channels: int | None = None,
    ) -> None:
        super().__init__(mode=mode, max_disp=max_disp, stride=32, in_channels=in_channels)
        cfg = UNET_WIDTHS[check_choice("UNet width", width, WIDTHS)]
        self.width = width
        self.encoder = ResNetEncoder(self.num_views * self.in_channels, cfg["enc"], cfg["blocks"])
        self.decoder = DepthDecoder(cfg["enc"], cfg["dec"])
        # The original baseline's regression layer (monodepth2 dispconv at scale 0).
        self.dispconv = nn.Sequential(nn.ReflectionPad2d(1), nn.Conv2d(cfg["dec"][0], 1, 3))
        self.feature_dim = sum(cfg["dec"][s] for s in FEATURE_SCALES)

    def forward(
        self, left: Tensor, right: Tensor | None = None, *, original: bool = False
    ) -> BackboneOutput:
        """Run the U-Net.

        Args:
            left: (B, in_channels, H, W) in [0, 1]; right: the same shape, None for monocular.
            original: also compute the regression output.

        Returns:
            BackboneOutput(features=[(B, dec[s], H/2**s, W/2**s) for s = 3, 2, 1, 0],
            disparity=[(B, H, W)] in [0, max_disp] input px if ``original`` else None,
            cost_logits=None).
        """
        self.check_inputs(left, right)
        x = left if right is None else torch.cat([left, right], dim=1)
        outs = self.decoder(self.encoder(x))
        out = BackboneOutput(features=[outs[s] for s in FEATURE_SCALES])
        if original:
            disp = torch.sigmoid(self.dispconv(outs[0])).squeeze(1) * self.max_disp
            out.disparity = [disp]
        return out
