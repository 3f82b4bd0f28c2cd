"""The HSMNet variant of the official SMD-Nets code (``hsm-official``), for its released weights.

The official SMD-Nets repository (github.com/fabiotosi92/SMD-Nets, ``lib/backbone/HSMNet``)
trains a "simplified version of the original HSM": the 2D U-Net feature extractor of HSMNet
(identical to ours, :class:`~smdnets.backbones.hsm_blocks.HierarchicalFeatures`), then ONE 3D
decoder, at 1/8 resolution, on the absolute-difference volume of the 1/8 matching features alone
(``max_disp / 8`` shifts, disparity stride 2 in its first block, hence ``max_disp / 16`` bins of
16 px). The coarse-to-fine decoders at 1/64, 1/32 and 1/16 of HSMNet, and the U-Net's
matching-feature projections at those scales, are built by the official class but their outputs
are never used; their weights stay at their initialisation, so they are not part of this variant
(:mod:`smdnets.engine.convert` drops them from an official checkpoint).

Structural difference to :class:`~smdnets.backbones.hsm.HSMNet` (``hsm``): the finest decoder
takes the 16-channel 1/8 volume only (``hsm`` concatenates the up-sampled 1/16 volume, 32
channels), so its first 3D convolution and projection have other shapes. The head features are
the same list: [finest logits (max_disp/16 channels, 1/8), stem (1/2), fusions at 1/8, 1/16,
1/32], ``feature_dim = max_disp / 16 + 352`` at full width (the official ``init_dim``).

``hsm`` and its presets are untouched: this module only adds a registry name.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .base import WIDTHS, Backbone, BackboneOutput, check_choice, register_backbone
from .hsm import regress, to_pixel_bins
from .hsm_blocks import HSM_WIDTHS, DecoderBlock3d, HierarchicalFeatures, diff_volume, init_weights

__all__ = ["HSMNetOfficial"]

#: Input px per cell of the decoder's volume (1/8) and per disparity bin (stride 2 along d).
SCALE = 8
BIN_WIDTH = 16


@register_backbone("hsm-official")
class HSMNetOfficial(Backbone):
    """The official SMD-Nets HSMNet: HSM's U-Net features + one 3D decoder at 1/8.

    Args:
        max_disp: disparity range in input px, a multiple of 16 (the official ``--maxdisp``;
            the decoder's stride-2 projection needs an even number of 1/8 shifts).
        width: "full" (the official network) or "tiny" (same topology, fewer channels).
        mode: "binocular" (RGB pair) or "active" (grey image + reference pattern).
        in_channels: channels of one view (default 3 for binocular, 1 for active).

    Attributes: ``feature_dim`` (max_disp/16 + 352 at full width), ``stride`` 64 (the U-Net
    goes down to 1/64), ``max_disp``, ``in_channels``, ``mode``, ``width``.
    """

    modes = ("binocular", "active")
    supervision_weights = (1.0,)  # one cost volume, one regression
    original_loss = "smooth_l1"
    has_cost_volume = True
    selects_original = True

    def __init__(
        self,
        *,
        max_disp: int = 256,
        width: str = "full",
        mode: str = "binocular",
        in_channels: int | None = None,
    ) -> None:
        super().__init__(
            mode=mode, max_disp=max_disp, stride=64, in_channels=in_channels, max_disp_multiple=16
        )
        self.width = check_choice("HSMNetOfficial width", width, WIDTHS)
        cfg = HSM_WIDTHS[width]
        # Only the 1/8 matching features feed the decoder (the official unet also computes the
        # 1/64 .. 1/16 projections, then discards them: they never get a gradient).
        self.feature_extraction = HierarchicalFeatures(self.in_channels, cfg, proj_scales=(8,))
        # Official decoderBlock(5, 16, 32, stride=(2, 1, 1), up=False): the 1/8 volume only.
        self.decoder3 = DecoderBlock3d(
            cfg.nconvs[3], cfg.proj[3], cfg.volume, stride_d=2, up=False, pool=False
        )
        self.num_bins = max_disp // BIN_WIDTH
        self.feature_dim = self.num_bins + cfg.encoder_dim
        init_weights(self)

    def cost_volume(self, left: Tensor, right: Tensor) -> tuple[Tensor, list[Tensor]]:
        """Matching logits at 1/8 and the left view's head maps.

        Args:
            left, right: (B, in_channels, H, W), already validated.

        Returns:
            (logits (B, max_disp/16, H/8, W/8) over bins of 16 input px, [stem (1/2), fusion
            (1/8), fusion (1/16), fusion (1/32)] of the left view).
        """
        n = left.shape[0]
        # Both views in one batch, as the official code (shared BatchNorm statistics in training).
        feats = self.feature_extraction(torch.cat([left, right], dim=0))
        f8 = feats["proj"][-1]
        vol = diff_volume(f8[:n], f8[n:], self.max_disp // SCALE)
        _, logits = self.decoder3(vol, classify=True)
        return logits, [e[:n] for e in feats["enc"]]

    def forward(
        self, left: Tensor, right: Tensor | None = None, *, original: bool | str = False
    ) -> BackboneOutput:
        """Run the official SMD-Nets HSMNet.

        Args:
            left: (B, in_channels, H, W) in [0, 1]; H and W multiples of 64.
            right: same shape: the right image, or the reference pattern in active mode.
            original: also regress the disparity (softmax over the 16-px bins of the bilinearly
                up-sampled logits, input px) and the 1-px logits; ``"disparity"`` or
                ``"cost_logits"``: only that output.

        Returns:
            BackboneOutput with ``features`` = [logits (B, max_disp/16, H/8, W/8), stem
            (B, 32, H/2, W/2), fusions (B, 64, H/8, W/8), (B, 128, H/16, W/16),
            (B, 128, H/32, W/32)] (full width); ``disparity`` = [(B, H, W)] and ``cost_logits``
            = [(B, max_disp, H, W)] when asked for.
        """
        self.check_inputs(left, right)
        logits, enc = self.cost_volume(left, right)
        out = BackboneOutput(features=[logits, *enc])
        if original:
            size = (left.shape[-2], left.shape[-1])
            if original != "cost_logits":
                out.disparity = [regress(logits, BIN_WIDTH, size)[0]]
            if original != "disparity":
                out.cost_logits = [to_pixel_bins(logits, BIN_WIDTH, self.max_disp, size)]
        return out
