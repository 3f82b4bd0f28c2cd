"""What the official-checkpoint tests share: the official SMD head (``lib/model/Regressor.py``,
``SMDHead.py``, ``lib/utils.py`` of github.com/fabiotosi92/SMD-Nets, re-implemented from reading
it), random float64 weights, interior query points and the conversion to our model.

Each test file adds its official backbone tree; this module holds no backbone.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from smdnets.engine.convert import _build, official_to_smdnet
from smdnets.engine.official_arch import inspect_official, resolve_arch


class OfficialRegressor(nn.Module):
    """The official MLP: 1x1 Conv1d layers, sine activations, the input fed to every layer."""

    def __init__(self, fc):
        super().__init__()
        self.filters = []  # a plain list: its layers are registered as conv0 .. conv{n-1}
        for lay in range(len(fc) - 1):
            cin = fc[lay] + (fc[0] if lay else 0)
            self.filters.append(nn.Conv1d(cin, fc[lay + 1], 1))
            self.add_module(f"conv{lay}", self.filters[lay])

    def forward(self, feature):
        y = feature
        for i, f in enumerate(self.filters):
            y = f(y if i == 0 else torch.cat([y, feature], 1))
            if i != len(self.filters) - 1:
                y = torch.sin(y)
        return y


def official_query(mlp: nn.Module, feat_list, points, height, width):
    """The official head at ``points`` (B, 2, N), official pixel indices; returns [mu0, mu1,
    sigma0, sigma1, pi0] (B, N) in official units (normalized by maxdisp; sigma in [1e-2, 1])."""
    u = torch.clamp(2 * points[:, 0:1] / (width - 1.0) - 1.0, -1.0, 1.0)
    v = torch.clamp(2 * points[:, 1:2] / (height - 1.0) - 1.0, -1.0, 1.0)
    uv = torch.cat([u, v], 1).transpose(1, 2).unsqueeze(2)
    feats = torch.cat([F.grid_sample(f, uv, align_corners=False)[:, :, :, 0] for f in feat_list], 1)
    s = torch.sigmoid(mlp(feats))
    return [s[:, 0], s[:, 1], s[:, 2].clamp(1e-2, 1.0), s[:, 3].clamp(1e-2, 1.0), s[:, 4]]


def randomized(model: nn.Module, seed: int) -> nn.Module:
    """Every parameter and BatchNorm statistic random (variances in [0.5, 1.5]); float64."""
    g = torch.Generator().manual_seed(seed)
    model = model.double()
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if name.endswith(".disp"):
                continue  # disparityregression's 0 .. n-1 (unused by the forward)
            if name.endswith("num_batches_tracked"):
                t.fill_(17)
            elif name.endswith("running_var") or (t.ndim == 1 and name.endswith("weight")):
                t.copy_(0.5 + torch.rand(t.shape, generator=g, dtype=t.dtype))
            elif t.ndim == 1:  # biases, running means
                t.copy_(0.2 * torch.randn(t.shape, generator=g, dtype=t.dtype))
            else:
                fan_in = math.prod(t.shape[1:])
                t.copy_(torch.randn(t.shape, generator=g, dtype=t.dtype) / math.sqrt(fan_in))
    return model.eval()


def interior_points(b: int, h: int, w: int, n: int, margin: int, generator):
    """``n`` random query points per image, ``margin`` px or more inside a ``h`` x ``w`` image.

    Interior only: the official ``grid_sample`` pads with zeros, ours with the border, which
    differ near the edge. Returns (official pixel indices (b, 2, n), our coordinates (b, n, 2)
    in input px: x = p W / (W - 1)).
    """
    u = torch.rand(b, 2, n, generator=generator, dtype=torch.float64)
    span = torch.tensor([w - 2 * margin - 1.0, h - 2 * margin - 1.0], dtype=torch.float64)
    p = margin + u * span.view(1, 2, 1)
    return p, torch.stack([p[:, 0] * w / (w - 1), p[:, 1] * h / (h - 1)], -1)


def converted(checkpoint: dict) -> nn.Module:
    """Our model from an official-format checkpoint (float64, eval mode)."""
    arch = resolve_arch(inspect_official(checkpoint), None, None)
    model = _build(arch).double()
    model.load_state_dict(official_to_smdnet(checkpoint), strict=True)
    return model.eval()


def output_diff(params, ref, maxdisp: int) -> float:
    """Largest |ours - official| over the five outputs, in input px (pi unitless)."""
    got = [params.mu1, params.mu2, params.b1, params.b2, params.pi]
    units = [maxdisp, maxdisp, maxdisp, maxdisp, 1.0]
    return max(float((o - k * r).abs().max()) for o, k, r in zip(got, units, ref, strict=True))


def not_saturated(ref) -> bool:
    """More than half of every official output inside (0.02, 0.98): a comparison of saturated
    sigmoids would hold whatever the features."""
    return min(float(((r > 0.02) & (r < 0.98)).double().mean()) for r in ref) > 0.5
