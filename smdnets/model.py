"""SMDNet: a stereo backbone plus the SMD head, queried at continuous points (Eq. 5).

``forward`` is the training path: features of the backbone (Psi_theta, Eq. 1) are sampled at
continuous points (psi, Eq. 2) and mapped to mixture parameters by the head (f_theta, Eq. 3).
``predict`` is the inference path: the backbone runs ONCE, then the head is queried chunk by chunk
on an output grid of any size (``smdnets.query.predict_dense``), giving the disparity estimate of
Eq. 6 and the entropy of Eq. 7 with memory independent of the output size (apart from the output
arrays themselves, which may be memory-mapped).

Units: coords are (x, y) in pixels of the UNPADDED network input (the convention of
:mod:`smdnets.query`); disparities are in input px at every output resolution. Inputs whose size is
not a multiple of ``backbone.stride`` are padded on the bottom/right by edge replication; since
the origin does not move, input px coords are also coords of the padded image, whose size is the
``image_size`` used for sampling, and the output grid covers only the unpadded region.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from smdnets import mixture
from smdnets.fusion import InferenceCache
from smdnets.mixture import MixtureParams
from smdnets.precision import backbone_autocast, check_precision
from smdnets.query import check_coords, predict_dense, resolve_chunk, sample_features

__all__ = ["SMDNet", "pad_to_stride"]


def pad_to_stride(x: Tensor | None, stride: int) -> Tensor | None:
    """Replicate-pad (B, C, h, w) on the bottom/right to a multiple of ``stride`` (None stays)."""
    if x is None:
        return None
    ph, pw = (-x.shape[-2]) % stride, (-x.shape[-1]) % stride
    return F.pad(x, (0, pw, 0, ph), mode="replicate") if ph or pw else x


def _read_outputs(params: MixtureParams, wanted: Sequence[str], ent_kw: Mapping) -> dict:
    """The ``wanted`` maps of mixture ``params``: Eq. 6 disparity, Eq. 7 entropy or a field."""
    res = {}
    for k in wanted:
        if k == "disparity":
            res[k] = mixture.mode(params)  # Eq. 6; mu1 for other kinds
        elif k == "entropy":
            res[k] = mixture.entropy(params, **ent_kw)
        else:
            res[k] = getattr(params, k)
    return res


class SMDNet(nn.Module):
    """Stereo Mixture Density Network: ``backbone`` features read by an ``SMDHead``.

    Args:
        backbone: a :class:`smdnets.backbones.Backbone` (attributes feature_dim, stride,
            in_channels, mode; called as ``backbone(left, right, original=False)``).
        head: an :class:`smdnets.head.SMDHead` with ``in_dim == backbone.feature_dim``.
    """

    def __init__(self, backbone: nn.Module, head: nn.Module) -> None:
        super().__init__()
        feature_dim = getattr(backbone, "feature_dim", None)
        if feature_dim is not None and head.in_dim != feature_dim:
            raise ValueError(
                f"head.in_dim ({head.in_dim}) must equal backbone.feature_dim ({feature_dim}); "
                f"build the head as SMDHead(backbone.feature_dim, ...)"
            )
        self.backbone = backbone
        self.head = head
        # not a submodule: no state-dict entries, rebuilt on demand (smdnets.fusion)
        self._inference = InferenceCache()

    # -- inputs -------------------------------------------------------------------------------
    def _check_inputs(self, left: Tensor, right: Tensor | None) -> None:
        """Clear errors for wrong types, shapes, channel counts and missing/extra views."""
        self.backbone.check_views(left, right)  # the backbone knows its mode and channels
        if left.shape[-2] == 0 or left.shape[-1] == 0:
            raise ValueError(f"left must have a positive height and width, got {tuple(left.shape)}")

    def _pad(self, x: Tensor | None) -> Tensor | None:
        """:func:`pad_to_stride` with the backbone's stride."""
        return pad_to_stride(x, int(getattr(self.backbone, "stride", 1)))

    def _features(
        self, left: Tensor, right: Tensor | None, backbone: nn.Module | None = None
    ) -> tuple[list[Tensor], tuple]:
        """Backbone features on the padded inputs and the padded (H, W) they cover."""
        left_p, right_p = self._pad(left), self._pad(right)
        feats = (backbone or self.backbone)(left_p, right_p).features
        return list(feats), tuple(left_p.shape[-2:])

    def inference_backbone(self) -> nn.Module:
        """The backbone as :meth:`predict` runs it: a cached copy with batch norm folded into
        the convolutions and channels-last 3D convolutions (:func:`smdnets.fusion.inference_copy`;
        the same function up to float rounding), rebuilt whenever the weights change."""
        return self._inference.get(self.backbone)

    # -- training path ------------------------------------------------------------------------
    def forward(self, left: Tensor, right: Tensor | None, coords: Tensor) -> MixtureParams:
        """Mixture parameters at continuous points (Eq. 5).

        Args:
            left: (B, C, h, w) reference images in [0, 1] (any h, w; padded internally).
            right: (B, C, h, w) second view, or None for a monocular backbone.
            coords: (B, N, 2) points (x, y) in input px of the unpadded image, inside
                [0, w] x [0, h].

        Returns:
            MixtureParams with (B, N) fields, disparities in input px.
        """
        self._check_inputs(left, right)
        h, w = left.shape[-2:]
        if not isinstance(coords, Tensor) or coords.ndim != 3 or coords.shape[-1] != 2:
            raise ValueError(
                f"coords must be a (B, N, 2) tensor of (x, y) input px, got "
                f"{getattr(coords, 'shape', type(coords))}"
            )
        if coords.shape[0] not in (1, left.shape[0]):
            raise ValueError(f"coords batch {coords.shape[0]} != image batch {left.shape[0]}")
        # Range check against the UNPADDED image (padding must never be queried).
        check_coords(coords, (h, w))
        feats, padded = self._features(left, right)
        return self.head(sample_features(feats, coords, padded, check=False))

    # -- inference path -----------------------------------------------------------------------
    @staticmethod
    def output_size(
        in_size: Sequence[int], out_size: Sequence[int] | None, scale: float | None
    ) -> tuple[int, int]:
        """(H_out, W_out) from exactly one of out_size or scale (round(h * scale), ...)."""
        if (out_size is None) == (scale is None):
            raise ValueError("give exactly one of out_size=(H, W) or scale=s (got both or none)")
        if scale is not None:
            if isinstance(scale, bool) or not isinstance(scale, (int, float)):
                raise ValueError(f"scale must be a positive number, got {scale!r}")
            if not math.isfinite(scale) or scale <= 0:
                raise ValueError(f"scale must be a positive finite number, got {scale!r}")
            out_size = (round(in_size[0] * scale), round(in_size[1] * scale))
            if min(out_size) < 1:
                raise ValueError(f"scale {scale} gives an empty output {out_size} for {in_size}")
            return out_size
        try:
            ho, wo = out_size
            ok = all(int(v) == v and v > 0 for v in (ho, wo))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"out_size must be (H, W) with two positive ints, got {out_size!r}")
        return int(ho), int(wo)

    def available_outputs(self, with_entropy: bool = True) -> list[str]:
        """Keys ``predict`` returns for this head's output kind."""
        kind = self.head.output
        keys = ["disparity", "mu1"]
        if kind in ("unimodal", "bimodal"):
            keys.append("b1")
        if kind == "bimodal":
            keys += ["mu2", "b2", "pi"]
        if with_entropy and kind != "disparity":
            keys.append("entropy")
        return keys

    def chunk_size(
        self,
        chunk: int | None = None,
        chunk_bytes: int | None = None,
        dtype: torch.dtype = torch.float32,
        *,
        precision: str = "float32",
    ) -> int:
        """Query points per head call that :meth:`predict` uses.

        Args:
            chunk: explicit points per call (returned as is, validated); or
            chunk_bytes: activation budget per call in bytes (default
                :data:`smdnets.query.DEFAULT_CHUNK_BYTES`).
            dtype: the input's dtype (the activations' in float32 precision).
            precision: :meth:`predict`'s ``precision``; ``"bfloat16"`` activations take 2 bytes.

        Returns:
            points per call (int >= 1).
        """
        if check_precision(precision) == "bfloat16":
            dtype = torch.bfloat16
        bpp = None
        if chunk is None and hasattr(self.head, "bytes_per_point"):
            bpp = int(self.head.bytes_per_point(dtype))
        return resolve_chunk(chunk, chunk_bytes, bpp)

    def predict(
        self,
        left: Tensor,
        right: Tensor | None = None,
        *,
        out_size: Sequence[int] | None = None,
        scale: float | None = None,
        chunk: int | None = None,
        chunk_bytes: int | None = None,
        outputs: Mapping[str, np.ndarray | Tensor] | None = None,
        with_entropy: bool = True,
        keys: Sequence[str] | None = None,
        entropy_kw: Mapping | None = None,
        out: Mapping[str, np.ndarray | Tensor] | None = None,
        precision: str = "float32",
    ) -> dict[str, Tensor | np.ndarray]:
        """Dense maps at any output resolution (Eq. 6 estimate, Eq. 7 entropy), eval mode.

        The backbone runs once, as :meth:`inference_backbone` (batch norm folded into the
        convolutions, channels-last 3D convolutions: the eval-mode function up to float
        rounding); the head is then queried chunk by chunk on the output grid.

        Args:
            left: (B, C, h, w) reference images in [0, 1]; right: same shape, or None (monocular).
            out_size: (H_out, W_out) output px; or
            scale: output/input factor, may be non-integer: out = (round(h s), round(w s)).
            chunk: query points per head call; default: from ``chunk_bytes``.
            chunk_bytes: activation memory per head call in bytes (default
                :data:`smdnets.query.DEFAULT_CHUNK_BYTES`); the points per call are
                ``chunk_bytes // head.bytes_per_point(dtype)`` (:meth:`chunk_size`). Give
                chunk or chunk_bytes, not both.
            outputs: preallocated (H_out, W_out) (B = 1) or (B, H_out, W_out) arrays, e.g.
                ``np.memmap``; only their keys are computed unless ``keys`` says otherwise.
            with_entropy: also compute the entropy map (quadrature; the slowest output).
            keys: subset of :meth:`available_outputs` to compute.
            entropy_kw: keyword arguments for :func:`smdnets.mixture.entropy`.
            out: alias of ``outputs``.
            precision: ``"float32"`` (default) or ``"bfloat16"``: backbone under autocast and
                the head's hidden layers in bfloat16, outputs in float32
                (:mod:`smdnets.precision`; faster on CPUs with AMX / AVX512-BF16, results
                differ by bfloat16 rounding).

        Returns:
            dict with disparity (mode of the mixture, Eq. 6; mu1 for the other heads), mu1, b1,
            mu2, b2, pi and entropy as available, each (B, H_out, W_out), disparities and scales
            in input px, entropy in nats.
        """
        if out is not None:
            if outputs is not None:
                raise ValueError("pass outputs or its alias out, not both")
            outputs = out
        self._check_inputs(left, right)
        h, w = left.shape[-2:]
        size = self.output_size((h, w), out_size, scale)
        wanted = self._wanted_outputs(keys, outputs, with_entropy)
        ent_kw = dict(entropy_kw or {})
        precision = check_precision(precision)
        chunk = self.chunk_size(chunk, chunk_bytes, left.dtype, precision=precision)
        was_training = self.training
        self.eval()
        try:
            backbone = self.inference_backbone()  # outside inference mode: a reusable copy
            with torch.inference_mode():
                query = self._head_query(left, right, backbone, wanted, ent_kw, precision)
                return predict_dense(
                    query,
                    size,
                    (h, w),
                    chunk=chunk,
                    outputs=outputs,
                    keys=wanted,
                    device=left.device,
                    # Half-precision coords would lose sub-pixel accuracy on large grids.
                    dtype=torch.float64 if left.dtype == torch.float64 else torch.float32,
                )
        finally:
            self.train(was_training)

    def _wanted_outputs(
        self,
        keys: Sequence[str] | None,
        outputs: Mapping[str, np.ndarray | Tensor] | None,
        with_entropy: bool,
    ) -> list[str]:
        """Keys :meth:`predict` computes (``keys``, else those of ``outputs``, else all)."""
        available = self.available_outputs(with_entropy)
        wanted = list(keys) if keys is not None else list(outputs) if outputs else available
        unknown = [k for k in wanted if k not in available]
        if unknown:
            raise ValueError(f"outputs {unknown} are not available; this model gives {available}")
        return wanted

    def _head_query(
        self,
        left: Tensor,
        right: Tensor | None,
        backbone: nn.Module,
        wanted: Sequence[str],
        ent_kw: Mapping,
        precision: str,
    ) -> Callable[[Tensor], dict[str, Tensor]]:
        """Run ``backbone`` once; return the head's ``(1, N, 2) coords -> {key: (B, N)}`` map."""
        head_kw = {} if precision == "float32" else {"precision": precision}
        with backbone_autocast(left.device, precision):
            feats, padded = self._features(left, right, backbone)
        if precision != "float32":
            # once here, not per chunk (sample_features samples in float32 anyway)
            feats = [f.float() for f in feats]
        batch = left.shape[0]

        def query(coords: Tensor) -> dict[str, Tensor]:
            c = coords.expand(batch, -1, -1)
            params = self.head(sample_features(feats, c, padded, check=False), **head_kw)
            return _read_outputs(params, wanted, ent_kw)

        return query

    def original_outputs(
        self, left: Tensor, right: Tensor | None = None
    ) -> tuple[Tensor, Tensor | None]:
        """The backbone's own final disparity and cost logits (baselines of Tables 1 and 4).

        Args:
            left: (B, C, h, w) images in [0, 1]; right: same shape, or None (monocular).

        Returns:
            (disparity (B, h, w) in input px at input resolution, cost logits (B, D, h, w) over
            integer disparity bins or None for backbones without a cost volume); padding is
            cropped away. Runs in eval mode without gradients.
        """
        self._check_inputs(left, right)
        h, w = left.shape[-2:]
        was_training = self.training
        self.eval()
        try:
            with torch.inference_mode():
                res = self.backbone(self._pad(left), self._pad(right), original=True)
        finally:
            self.train(was_training)
        if not res.disparity:
            raise ValueError(
                f"{type(self.backbone).__name__} returned no original disparity (original=True)"
            )
        logits = res.cost_logits[-1][..., :h, :w] if res.cost_logits else None
        return res.disparity[-1][..., :h, :w], logits

    def predict_original(self, left: Tensor, right: Tensor | None = None) -> Tensor:
        """The backbone's own final disparity, (B, h, w) in input px (see ``original_outputs``)."""
        return self.original_outputs(left, right)[0]
