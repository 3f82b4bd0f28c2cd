"""PSMNet with the stacked hourglass (Chang & Chen, CVPR 2018) as an SMD-Nets backbone.

Faithful configuration (``width="full"``): the layer list of the public reference implementation
(JiaRenChang/PSMNet "stackhourglass"), 5,224,768 parameters for any ``max_disp``.

For the SMD head the backbone exposes, as the official SMD-Nets code does, the aggregated cost
volume logits at 1/4 resolution (the output of classif3 + classif2 + classif1 before upsampling,
max_disp/4 channels: one per disparity level of 4 px) and the left image features (32 channels at
1/4), so ``feature_dim = max_disp / 4 + 32``. The logits carry the matching evidence (where the
probability mass lies along the disparity axis), the features carry image context (edges).

``original=True`` additionally computes the published regression: trilinear upsampling of the
logits to (max_disp, H, W), softmax over disparity and the expected value (soft-argmin, PSMNet
Eq. 2) in input px. In training mode the three hourglass outputs are returned (the smooth-L1 loss
weights them 0.5 / 0.7 / 1.0, ``smdnets.losses.psm_multi_loss``); in eval mode only the last.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .base import WIDTHS, Backbone, BackboneOutput, check_choice, register_backbone
from .psm_blocks import (
    FeatureExtraction,
    Hourglass,
    classifier,
    concat_cost_volume,
    conv_bn_3d,
    correlation_of_concat,
    soft_argmin,
    upsample_logits,
)

__all__ = [
    "PSMNet",
    "PSM_WIDTHS",
]

# Width presets. "full" is the published network; "tiny" keeps every stage (so the code path is
# the same) with fewer channels and one block per residual stage, for CPU tests.
PSM_WIDTHS = {
    "full": dict(
        stem=32,
        channels=(32, 64, 128, 128),
        blocks=(3, 16, 3, 3),
        spp_channels=32,
        fuse_channels=128,
        feature_channels=32,
        volume_channels=32,
    ),
    "tiny": dict(
        stem=8,
        channels=(8, 16, 32, 32),
        blocks=(1, 1, 1, 1),
        spp_channels=8,
        fuse_channels=32,
        feature_channels=16,
        volume_channels=8,
    ),
}


@register_backbone("psm")
class PSMNet(Backbone):
    """PSMNet (stacked hourglass) returning SMD head features and, optionally, its own disparity.

    Args:
        max_disp: disparity range in input px (a multiple of 16; the volume has max_disp/4 levels).
        width: "full" (published network) or "tiny" (CPU tests).
        mode: "binocular" (RGB pair) or "active" (grey image + reference pattern, 1 channel each).
        in_channels: channels of one view (default 3 for binocular, 1 for active).
        correlation_groups: 0 (PSMNet's concatenation volume only, the default and the
            published network) or G > 0: G group-wise correlation channels (GwcNet) appended
            to it, an addition outside the published PSMNet.

    Call: ``psm(left, right, original=False) -> BackboneOutput`` with left/right (B, C, H, W),
    H and W multiples of 16 (``stride``). features = [logits (B, max_disp/4, H/4, W/4),
    left features (B, 32, H/4, W/4)].
    """

    modes = ("binocular", "active")
    # PSMNet's three hourglasses, early to final, as its training code weights them
    supervision_weights = (0.5, 0.7, 1.0)
    original_loss = "smooth_l1"
    has_cost_volume = True
    selects_original = True

    def __init__(
        self,
        *,
        max_disp: int = 192,
        width: str = "full",
        mode: str = "binocular",
        in_channels: int | None = None,
        correlation_groups: int = 0,
    ) -> None:
        # Stride 16: features at 1/4 and two stride-2 3D convs in each hourglass need the volume's
        # height, width and disparity sides to be multiples of 4.
        super().__init__(
            mode=mode, max_disp=max_disp, stride=16, in_channels=in_channels, max_disp_multiple=16
        )
        cfg = PSM_WIDTHS[check_choice("PSMNet width", width, WIDTHS)]
        self.width = width
        self.num_disp = max_disp // 4
        fc, vc = cfg["feature_channels"], cfg["volume_channels"]
        if correlation_groups < 0 or (correlation_groups and fc % correlation_groups):
            raise ValueError(
                f"correlation_groups must be 0 or divide the {fc} feature channels of width "
                f"{width!r}, got {correlation_groups}"
            )
        self.correlation_groups = correlation_groups
        self.feature_extraction = FeatureExtraction(
            in_channels=self.in_channels,
            stem=cfg["stem"],
            channels=cfg["channels"],
            blocks=cfg["blocks"],
            spp_channels=cfg["spp_channels"],
            fuse_channels=cfg["fuse_channels"],
            out_channels=fc,
        )
        self.dres0 = nn.Sequential(
            conv_bn_3d(2 * fc + correlation_groups, vc, 3, 1, 1),
            nn.ReLU(inplace=True),
            conv_bn_3d(vc, vc, 3, 1, 1),
            nn.ReLU(inplace=True),
        )
        self.dres1 = nn.Sequential(
            conv_bn_3d(vc, vc, 3, 1, 1), nn.ReLU(inplace=True), conv_bn_3d(vc, vc, 3, 1, 1)
        )
        self.dres2, self.dres3, self.dres4 = Hourglass(vc), Hourglass(vc), Hourglass(vc)
        self.classif1, self.classif2, self.classif3 = classifier(vc), classifier(vc), classifier(vc)
        self.feature_dim = self.num_disp + fc
        self.feature_channels = fc
        self._init_weights()

    def _init_weights(self) -> None:
        """Reference initialisation: conv weights N(0, 2/(k^2 out)), BN weight 1, bias 0."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Conv3d):
                n = math.prod(m.kernel_size) * m.out_channels
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / n))
            elif isinstance(m, nn.BatchNorm2d | nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def aggregate(self, left: Tensor, right: Tensor) -> tuple[list[Tensor], Tensor]:
        """Features and stacked-hourglass aggregation at 1/4 resolution.

        Returns:
            ([cost1, cost2, cost3], left_features): logits (B, max_disp/4, H/4, W/4) after the
            first, second and third hourglass (accumulated as in the reference) and the left
            features (B, feature_channels, H/4, W/4).
        """
        feat_l = self.feature_extraction(left)
        feat_r = self.feature_extraction(right)
        cost = concat_cost_volume(feat_l, feat_r, self.num_disp)
        if self.correlation_groups:
            cost = torch.cat([cost, correlation_of_concat(cost, self.correlation_groups)], dim=1)

        cost0 = self.dres0(cost)
        cost0 = self.dres1(cost0) + cost0
        out1, pre1, post1 = self.dres2(cost0, None, None)
        out1 = out1 + cost0
        out2, _, post2 = self.dres3(out1, pre1, post1)
        out2 = out2 + cost0
        # The reference feeds pre1 (not pre2) to the third hourglass; kept for faithfulness.
        out3, _, _ = self.dres4(out2, pre1, post2)
        out3 = out3 + cost0

        cost1 = self.classif1(out1)
        cost2 = self.classif2(out2) + cost1
        cost3 = self.classif3(out3) + cost2
        return [c.squeeze(1) for c in (cost1, cost2, cost3)], feat_l

    def forward(
        self, left: Tensor, right: Tensor | None = None, *, original: bool | str = False
    ) -> BackboneOutput:
        """Run PSMNet.

        Args:
            left, right: (B, in_channels, H, W) in [0, 1], H and W multiples of 16.
            original: also compute the published regression (costly at full resolution);
                ``"disparity"`` or ``"cost_logits"``: only that output (the other stays None).

        Returns:
            BackboneOutput(features=[cost3 logits (B, D/4, H/4, W/4), left features (B, F, H/4,
            W/4)], disparity=[(B, H, W)] * (3 if training else 1) in input px,
            cost_logits=[(B, D, H, W)] aligned with disparity), the last two None unless
            ``original``.
        """
        self.check_inputs(left, right)
        costs, feat_l = self.aggregate(left, right)
        out = BackboneOutput(features=[costs[-1], feat_l])
        if original:
            size = tuple(left.shape[-2:])
            used = costs if self.training else costs[-1:]
            logits = [upsample_logits(c, self.max_disp, size) for c in used]
            if original != "disparity":
                out.cost_logits = logits
            if original != "cost_logits":
                out.disparity = [soft_argmin(lg) for lg in logits]
        return out
