"""The SMD head: an MLP mapping a point's feature vector to mixture parameters (f_theta, Eq. 3).

The head follows the official SMD-Nets code (``lib/model/Regressor.py``, itself taken from PIFu):
every layer after the first takes ``concat(previous hidden, input feature)``, hidden layers use a
sine activation (SIREN, Sitzmann et al. 2020), and every output goes through a sigmoid (Sec. 4,
"Architecture"). The sigmoid outputs are mapped to disparities in pixels of the network INPUT
image: ``mu = max_disp * sigmoid`` (so mu lies in [0, max_disp]), the Laplacian scale ``b`` has
a floor (``scale_floor``, input px) so that the NLL (Eq. 8) stays bounded, and ``pi = sigmoid``
is the weight of mode 1 in the bimodal Laplacian mixture (Eq. 4).

Initialisation (stated because it matters for training and for loading official weights):

- ``init="official"`` (default): PyTorch's default ``nn.Linear``/``nn.Conv1d`` initialisation
  (weights and biases U(-1/sqrt(fan_in), 1/sqrt(fan_in))) with ``w0 = 1``, i.e. ``sin(x)``.
  This is exactly what the official code does (``Sine(w0=1.)`` and default ``Conv1d`` init).
- ``init="siren"``: the SIREN scheme: first layer U(-1/fan_in, 1/fan_in), later layers
  U(-sqrt(6/fan_in)/w0, sqrt(6/fan_in)/w0), activations ``sin(w0 x)`` with ``w0 = 30`` unless
  given.

The raw output channels keep the official order so that official weights load without a
permutation: bimodal ``(mu1, mu2, b1, b2, pi)``, unimodal ``(mu, b)``, disparity ``(d,)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from smdnets.mixture import MixtureParams
from smdnets.precision import check_precision

__all__ = ["OUTPUT_DIMS", "SMDHead"]

#: Number of MLP outputs per output representation (Table 1 rows).
OUTPUT_DIMS = {"disparity": 1, "unimodal": 2, "bimodal": 5}
_ACTIVATIONS = ("sine", "relu", "leaky_relu")
_INITS = ("official", "siren")
_SCALE_MAPS = ("smooth", "clamp")


class SMDHead(nn.Module):
    """MLP head f_theta of Eq. 3 producing mixture parameters at query points.

    Args:
        in_dim: feature dimension D of the sampled backbone features (``backbone.feature_dim``).
        output: ``"disparity"`` (L1 baseline, 1 output), ``"unimodal"`` (Laplacian, 2) or
            ``"bimodal"`` (Eq. 4, 5 outputs).
        hidden: widths of the hidden layers; the paper uses (1024, 512, 256, 128).
        activation: ``"sine"`` (paper), ``"relu"`` or ``"leaky_relu"`` (the official
            ``--no_sine`` switch uses LeakyReLU).
        max_disp: largest representable disparity in input px; mu lies in [0, max_disp].
        scale_floor: smallest Laplacian scale b in input px, 0 < scale_floor < max_disp.
            ``None`` means ``0.01 * max_disp``, the official ``eps = 1e-2`` on the normalized
            scale (1.92 px for max_disp 192).
        w0: sine frequency; ``None`` means 1 for ``init="official"`` and 30 for ``"siren"``.
        init: ``"official"`` or ``"siren"`` (see the module docstring).
        scale_map: how b is obtained from its sigmoid s. ``"smooth"`` (default):
            ``b = scale_floor + (max_disp - scale_floor) * s``, smooth with non-zero gradient
            everywhere. ``"clamp"``: the official ``b = max_disp * clamp(s, floor/max_disp, 1)``
            (zero gradient below the floor); use it to reproduce official checkpoints exactly.
    """

    def __init__(
        self,
        in_dim: int,
        output: str = "bimodal",
        hidden: Sequence[int] = (1024, 512, 256, 128),
        activation: str = "sine",
        max_disp: float = 256.0,
        scale_floor: float | None = None,
        *,
        w0: float | None = None,
        init: str = "official",
        scale_map: str = "smooth",
    ) -> None:
        super().__init__()
        if isinstance(in_dim, bool) or not isinstance(in_dim, int) or in_dim <= 0:
            raise ValueError(
                f"in_dim must be a positive int (the feature dimension), got {in_dim!r}"
            )
        if output not in OUTPUT_DIMS:
            raise ValueError(f"unknown output {output!r}; valid outputs are {sorted(OUTPUT_DIMS)}")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; valid ones are {_ACTIVATIONS}")
        if init not in _INITS:
            raise ValueError(f"unknown init {init!r}; valid ones are {_INITS}")
        if scale_map not in _SCALE_MAPS:
            raise ValueError(f"unknown scale_map {scale_map!r}; valid ones are {_SCALE_MAPS}")
        hidden = tuple(hidden)
        if not hidden or any(
            isinstance(h, bool) or not isinstance(h, int) or h <= 0 for h in hidden
        ):
            raise ValueError(
                f"hidden must be a non-empty sequence of positive ints, got {hidden!r}"
            )
        max_disp = float(max_disp)
        if not math.isfinite(max_disp) or max_disp <= 0:
            raise ValueError(f"max_disp must be a positive number of input px, got {max_disp!r}")
        floor = 0.01 * max_disp if scale_floor is None else float(scale_floor)
        if not (0.0 < floor < max_disp):
            raise ValueError(
                f"scale_floor must satisfy 0 < scale_floor < max_disp ({max_disp}), got {floor!r}"
            )
        if w0 is None:
            w0 = 30.0 if init == "siren" else 1.0
        if not (math.isfinite(w0) and w0 > 0):
            raise ValueError(f"w0 must be a positive number, got {w0!r}")

        self.in_dim = in_dim
        self.output = output
        self.out_dim = OUTPUT_DIMS[output]
        self.hidden = hidden
        self.activation = activation
        self.max_disp = max_disp
        self.scale_floor = floor
        self.w0 = float(w0)
        self.init = init
        self.scale_map = scale_map

        widths = (in_dim, *hidden, self.out_dim)
        # Layer 0 sees the feature only; every later layer (the last included, as in the official
        # Regressor) sees concat(previous hidden, feature).
        self.layers = nn.ModuleList(
            nn.Linear(widths[i] + (in_dim if i > 0 else 0), widths[i + 1])
            for i in range(len(widths) - 1)
        )
        if init == "siren":
            self._siren_init()

    @torch.no_grad()
    def _siren_init(self) -> None:
        """SIREN initialisation (Sitzmann et al. 2020, Sec. 3.2); biases keep PyTorch's default."""
        for i, layer in enumerate(self.layers):
            fan_in = layer.in_features
            bound = 1.0 / fan_in if i == 0 else math.sqrt(6.0 / fan_in) / self.w0
            layer.weight.uniform_(-bound, bound)

    def _act(self, x: Tensor, inplace: bool) -> Tensor:
        # In place (no new buffer) only where autograd does not need the pre-activation.
        if self.activation == "sine":
            if self.w0 != 1.0:
                x = x.mul_(self.w0) if inplace else self.w0 * x
            return x.sin_() if inplace else torch.sin(x)
        if self.activation == "relu":
            return x.relu_() if inplace else torch.relu(x)
        return nn.functional.leaky_relu(x, inplace=inplace)

    def raw(self, features: Tensor, *, precision: str = "float32") -> Tensor:
        """Sigmoid outputs of the MLP before the mapping to disparity units.

        Every layer after the first is ``W @ concat(h, x) + b``, computed as
        ``(Wx @ x + b) + Wh @ h`` with the column blocks ``Wh``, ``Wx`` of ``W`` (views, no copy):
        the same function without materialising the concatenation (equal up to float rounding).

        Args:
            features: (..., in_dim) point features.
            precision: ``"float32"`` (default; float64 inputs stay float64) or ``"bfloat16"``:
                hidden layers in bfloat16 (oneDNN AMX / AVX512-BF16 matmuls on CPUs that have
                them), the last layer and the sigmoid in float32 so that ``mu`` is not quantized
                (bfloat16 has an 8-bit mantissa: ~1 px steps at 256 px). Changes the outputs by
                bfloat16 rounding (see ``smdnets bench --only precision``).

        Returns:
            (..., out_dim) values in (0, 1), channels in the official order (module docstring).
        """
        if not isinstance(features, Tensor) or not features.is_floating_point():
            raise TypeError(f"features must be a floating-point tensor, got {type(features)}")
        if features.ndim < 1 or features.shape[-1] != self.in_dim:
            raise ValueError(
                f"features must have shape (B, N, {self.in_dim}) (last dim = in_dim), "
                f"got {tuple(features.shape)}"
            )
        low = check_precision(precision) == "bfloat16"
        lead = features.shape[:-1]
        x = features.reshape(-1, self.in_dim)  # all points as rows of one matmul
        if low:
            x = x.float()
        inplace = not torch.is_grad_enabled()
        hid = x.to(torch.bfloat16) if low else x
        last = len(self.layers) - 1
        y = x
        for i, layer in enumerate(self.layers):
            w, b = layer.weight, layer.bias
            cast = low and i != last
            if cast:
                w, b = w.to(torch.bfloat16), b.to(torch.bfloat16)
            if i == 0:
                z = torch.addmm(b, hid, w.t())
            else:
                prev = w.shape[1] - self.in_dim
                # bfloat16: the last layer takes the bf16 hidden state back to float32
                h = y.float() if low and not cast else y
                z = torch.addmm(b, hid if cast else x, w[:, prev:].t())
                z = z.addmm_(h, w[:, :prev].t())
            y = z if i == last else self._act(z, inplace)
        return torch.sigmoid(y).reshape(*lead, self.out_dim)

    def _scale(self, s: Tensor) -> Tensor:
        if self.scale_map == "smooth":
            return self.scale_floor + (self.max_disp - self.scale_floor) * s
        return self.max_disp * s.clamp(self.scale_floor / self.max_disp, 1.0)

    def forward(self, features: Tensor, *, precision: str = "float32") -> MixtureParams:
        """Mixture parameters at each point (f_theta of Eq. 3, output of Eq. 4).

        Args:
            features: (B, N, in_dim) bilinearly sampled features (any leading shape works).
            precision: ``"float32"`` or ``"bfloat16"`` hidden layers (see :meth:`raw`).

        Returns:
            MixtureParams with (B, N) fields in input px: mu1 (and mu2) in [0, max_disp],
            b1 (and b2) in [scale_floor, max_disp], pi in (0, 1) (weight of mode 1). Fields the
            output kind lacks are None.
        """
        s = self.raw(features, precision=precision)
        if self.output == "disparity":
            return MixtureParams(mu1=self.max_disp * s[..., 0])
        if self.output == "unimodal":
            return MixtureParams(mu1=self.max_disp * s[..., 0], b1=self._scale(s[..., 1]))
        return MixtureParams(
            mu1=self.max_disp * s[..., 0],
            b1=self._scale(s[..., 2]),
            mu2=self.max_disp * s[..., 1],
            b2=self._scale(s[..., 3]),
            pi=s[..., 4],
        )

    def bytes_per_point(self, dtype: torch.dtype = torch.float32) -> int:
        """Activation bytes one query point holds at the head's widest layer (forward only).

        While layer i runs, a point holds its input feature (in_dim), the previous hidden
        activation, the concatenated layer input (in_features of layer i) and the layer's
        output before and after the activation (2 x out_features); the largest such sum over the
        layers, times the dtype's size. An upper bound: :meth:`raw` does not materialise the
        concatenation (and activates in place under inference); the bound is kept so that the
        default chunk, and with it the figures of ``smdnets bench``, stay fixed.
        :func:`smdnets.query.chunk_points` turns a byte budget into points per chunk with it.

        Args:
            dtype: the activations' dtype (float32 by default).

        Returns:
            bytes per point (int).
        """
        itemsize = torch.empty((), dtype=dtype).element_size()
        widest, prev = 0, 0
        for layer in self.layers:
            widest = max(widest, self.in_dim + prev + layer.in_features + 2 * layer.out_features)
            prev = layer.out_features
        return itemsize * widest

    def flops_per_point(self) -> int:
        """Floating-point operations per query point: 2 x multiply-adds of all linear layers."""
        return sum(2 * layer.in_features * layer.out_features for layer in self.layers)

    def extra_repr(self) -> str:
        return (
            f"in_dim={self.in_dim}, output={self.output!r}, hidden={self.hidden}, "
            f"activation={self.activation!r}, w0={self.w0}, init={self.init!r}, "
            f"max_disp={self.max_disp}, scale_floor={self.scale_floor}, "
            f"scale_map={self.scale_map!r}"
        )
