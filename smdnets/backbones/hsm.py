"""HSMNet (Yang, Manela, Happold, Ramanan, CVPR 2019) as an SMD-Nets backbone.

"Hierarchical Deep Stereo Matching on High-resolution Images": a 2D U-Net extracts matching
features at 1/64, 1/32, 1/16 and 1/8 of the input; at each scale an absolute-difference feature
volume is built and a 3D decoder block refines it, coarse to fine (the x2 up-sampled volume of
one scale is concatenated with the next scale's feature volume). Every scale ends in a matching
cost volume (logits over its disparity bins) and a soft-argmin regression.

Faithful configuration (``width="full"``): the layer list of the public reference implementation
(gengshan-y/high-res-stereo, ``HSMNet(maxdisp, clean, level=1)``, the default level), 3,174,132
parameters with RGB input, for ANY ``max_disp`` (the disparity regressions hold buffers only) and
any ``clean`` (an entropy threshold used at test time only).

Disparity bins. The volume at scale 1/s has ``max_disp / s`` shifts; shift ``k`` is ``s k`` input
px. The finest decoder works at 1/8 with a disparity stride of 2, so the finest cost volume has
``max_disp / 16`` bins of 16 px at 1/8 resolution.

For the SMD head (as the official SMD-Nets code does for HSM) the backbone exposes the finest cost
volume logits (B, max_disp/16, H/8, W/8) and the left view's encoder/decoder maps: the stem output
(1/2), and the 2D decoder fusions at 1/8, 1/16 and 1/32. Full width: ``feature_dim = max_disp/16 +
32 + 64 + 128 + 128 = max_disp/16 + 352``.

``original=True`` also runs the reference regression: logits bilinearly up-sampled to the input
size, softmax over the scale's bins, expected shift times the bin width (input px). Training mode
returns the four scales (1/64, 1/32, 1/16, final; last = final), eval mode the final one only.
Deviation: for the 1/64 and 1/32 scales the reference first resamples the bins trilinearly to
max_disp/16 bins (``align_corners=False``), which shifts those intermediate outputs by +24 and
+8 px; we regress each scale over its own bins, which is exact.
``cost_logits`` are the same logits at input resolution and resampled to 1-px bins 0..max_disp-1
(linear along disparity with bin ``k`` of width ``s`` at ``s k`` px; bins past the last
hypothesis ``max_disp - s`` repeat it), for the SM and CE baselines. Their soft-argmin is close
to, not identical with, ``disparity`` (softmax and interpolation do not commute).

With ``original=False`` the classifiers of the three coarse scales are skipped (as the reference
does at test time), so only the finest volume is classified.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .base import WIDTHS, Backbone, BackboneOutput, check_choice, register_backbone
from .hsm_blocks import HSM_WIDTHS, DecoderBlock3d, HierarchicalFeatures, diff_volume, init_weights

__all__ = ["HSMNet", "regress", "to_pixel_bins"]

# Scales (input px per volume cell) of the four decoder levels, coarse to fine, and the
# disparity bin width of their cost volumes (the finest one has a disparity stride of 2).
SCALES = (64, 32, 16, 8)
BIN_WIDTHS = (64, 32, 16, 16)


def regress(
    logits: Tensor, bin_width: int, size: tuple[int, int], *, entropy: bool = False
) -> tuple[Tensor, Tensor | None]:
    """HSM's disparity regression at input resolution.

    Args:
        logits: (B, n, h, w) matching logits over n bins; bin ``k`` is ``bin_width * k`` px.
        bin_width: input px per bin.
        size: input (H, W).
        entropy: also return the entropy of the bin distribution (for ``clean``).

    Returns:
        (disparity (B, H, W) in input px, entropy (B, H, W) in nats of the softmax over the n
        bins, or None).
    """
    up = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
    prob = F.softmax(up, dim=1)
    values = torch.arange(logits.shape[1], device=logits.device, dtype=logits.dtype) * bin_width
    disp = (prob * values.view(1, -1, 1, 1)).sum(dim=1)
    if not entropy:
        return disp, None
    return disp, -(prob * torch.log(prob + 1e-12)).sum(dim=1)


def to_pixel_bins(logits: Tensor, bin_width: int, max_disp: int, size: tuple[int, int]) -> Tensor:
    """Resample coarse logits to 1-px disparity bins at input resolution.

    Args:
        logits: (B, n, h, w) over bins of ``bin_width`` px (bin ``k`` at ``bin_width * k`` px).
        bin_width: input px per coarse bin.
        max_disp: number of output bins (disparities 0..max_disp-1 px).
        size: input (H, W).

    Returns:
        (B, max_disp, H, W): bilinear in space (half-pixel rule), linear along disparity with
        output bin ``j`` at coarse position ``j / bin_width`` (clamped to the last bin).
    """
    n = logits.shape[1]
    pos = torch.arange(max_disp, device=logits.device, dtype=logits.dtype) / bin_width
    pos = pos.clamp(max=n - 1)
    lo = pos.floor().long()
    hi = (lo + 1).clamp(max=n - 1)
    frac = (pos - lo.to(pos.dtype)).view(1, -1, 1, 1)
    # Both resamplings are linear and act on different axes, so they commute: resample the
    # disparity axis on the coarse grid first (cheap), then interpolate once at input size.
    fine = logits.index_select(1, lo) * (1 - frac) + logits.index_select(1, hi) * frac
    return F.interpolate(fine, size=size, mode="bilinear", align_corners=False)


@register_backbone("hsm")
class HSMNet(Backbone):
    """HSMNet returning SMD head features and, optionally, its own disparity.

    Args:
        max_disp: disparity range in input px, a multiple of 64 (the 1/64 volume has max_disp/64
            shifts). Default 192.
        width: "full" (the published network) or "tiny" (same topology, fewer channels, one
            residual 3D block per scale; for CPU tests).
        mode: "binocular" (RGB pair) or "active" (grey image + the fixed reference dot pattern as
            ``right``, 1 channel each).
        in_channels: channels of one view (default 3 for binocular, 1 for active).
        clean: entropy threshold (nats) of the reference's test-time cleaning: in eval mode with
            ``original=True`` the final disparity is set to +inf where the entropy of its bin
            distribution exceeds it. None (default) or a negative value (the reference's -1)
            disables it.

    Attributes: ``feature_dim`` (max_disp/16 + 352 at full width), ``stride`` 64, ``max_disp``,
    ``in_channels``, ``mode``, ``width``.
    """

    modes = ("binocular", "active")
    # HSMNet's four scales (1, 4, 16, 64) / 85, coarse to final, as its code weights them
    supervision_weights = (1 / 85, 4 / 85, 16 / 85, 64 / 85)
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
        clean: float | None = None,
    ) -> None:
        # Stride 64: the coarsest features are at 1/64, and the x2 up-sampling between scales
        # needs each scale's volume to be exactly twice the previous one (also along disparity).
        super().__init__(
            mode=mode, max_disp=max_disp, stride=64, in_channels=in_channels, max_disp_multiple=64
        )
        self.width = check_choice("HSMNet width", width, WIDTHS)
        cfg = HSM_WIDTHS[width]
        self.clean = clean
        self.feature_extraction = HierarchicalFeatures(self.in_channels, cfg)
        v, half, p = cfg.volume, cfg.volume // 2, cfg.proj
        self.decoder6 = DecoderBlock3d(cfg.nconvs[0], p[0], v, up=True, pool=True)
        self.decoder5 = DecoderBlock3d(cfg.nconvs[1], half + p[1], v, up=True, pool=True)
        self.decoder4 = DecoderBlock3d(cfg.nconvs[2], half + p[2], v, up=True, pool=False)
        self.decoder3 = DecoderBlock3d(
            cfg.nconvs[3], half + p[3], v, stride_d=2, up=False, pool=False
        )
        self.num_bins = max_disp // BIN_WIDTHS[-1]
        self.feature_dim = self.num_bins + cfg.encoder_dim
        init_weights(self)

    def cost_volumes(
        self, left: Tensor, right: Tensor, *, all_scales: bool
    ) -> tuple[list[Tensor | None], list[Tensor]]:
        """Features and the coarse-to-fine 3D decoding.

        Args:
            left, right: (B, in_channels, H, W), already validated.
            all_scales: also classify the three coarse scales (needed for their regressions).

        Returns:
            (costs, enc): ``costs`` = logits at 1/64, 1/32, 1/16, 1/8 with shapes
            (B, max_disp/s_bin, H/s, W/s) for (s, s_bin) in zip(SCALES, BIN_WIDTHS) (the coarse
            three None unless ``all_scales``); ``enc`` = the left view's [stem (1/2), fusion (1/8),
            fusion (1/16), fusion (1/32)] maps.
        """
        n = left.shape[0]
        # Both views through the extractor in one batch (as the reference: shared BN statistics).
        feats = self.feature_extraction(torch.cat([left, right], dim=0))
        vols = [
            diff_volume(f[:n], f[n:], self.max_disp // s) for f, s in zip(feats["proj"], SCALES)
        ]
        costs: list[Tensor | None] = []
        x = None
        for i, (decoder, vol) in enumerate(
            zip((self.decoder6, self.decoder5, self.decoder4, self.decoder3), vols)
        ):
            if x is not None:
                vol = torch.cat([x, vol], dim=1)
            x, cost = decoder(vol, classify=all_scales or i == 3)
            costs.append(cost)
        enc = [e[:n] for e in feats["enc"]]
        return costs, enc

    def forward(
        self, left: Tensor, right: Tensor | None = None, *, original: bool | str = False
    ) -> BackboneOutput:
        """Run HSMNet.

        Args:
            left: (B, in_channels, H, W) in [0, 1]; H and W multiples of 64.
            right: same shape: the right image, or the reference pattern in active mode.
            original: also compute the reference regression and the 1-px logits;
                ``"disparity"`` or ``"cost_logits"``: only that output (the other stays None).

        Returns:
            BackboneOutput with
            ``features`` = [finest logits (B, max_disp/16, H/8, W/8), stem (B, C, H/2, W/2),
            fusions at 1/8, 1/16, 1/32]; and if ``original``: ``disparity`` = list of (B, H, W) in
            input px (training: scales 1/64, 1/32, 1/16, final; eval: final), ``cost_logits`` =
            aligned list of (B, max_disp, H, W) logits over 1-px bins.
        """
        self.check_inputs(left, right)
        all_scales = original and self.training
        costs, enc = self.cost_volumes(left, right, all_scales=all_scales)
        out = BackboneOutput(features=[costs[-1], *enc])
        if original:
            size = (left.shape[-2], left.shape[-1])
            used = range(4) if self.training else range(3, 4)
            want_disp, want_logits = original != "cost_logits", original != "disparity"
            out.disparity = [] if want_disp else None
            out.cost_logits = [] if want_logits else None
            cleaning = not self.training and self.clean is not None and self.clean >= 0
            for i in used:
                if want_disp:
                    disp, entropy = regress(costs[i], BIN_WIDTHS[i], size, entropy=cleaning)
                    if entropy is not None:
                        disp = torch.where(
                            entropy > self.clean, torch.full_like(disp, torch.inf), disp
                        )
                    out.disparity.append(disp)
                if want_logits:
                    out.cost_logits.append(
                        to_pixel_bins(costs[i], BIN_WIDTHS[i], self.max_disp, size)
                    )
        return out
