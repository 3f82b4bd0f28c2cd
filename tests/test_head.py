"""Tests for smdnets.head.SMDHead: architecture, output mapping, init, validation."""

import math

import pytest
import torch
from torch import nn

from smdnets.head import OUTPUT_DIMS, SMDHead
from smdnets.mixture import MixtureParams


def reference_regressor(head: SMDHead, feats: torch.Tensor) -> torch.Tensor:
    """The official Regressor (Conv1d over points, re-concatenated input) with head's weights."""
    x = feats.transpose(1, 2)  # (B, D, N)
    y = x
    n = len(head.layers)
    for i, layer in enumerate(head.layers):
        conv = nn.Conv1d(layer.in_features, layer.out_features, 1).to(feats.dtype)
        with torch.no_grad():
            conv.weight.copy_(layer.weight.unsqueeze(-1))
            conv.bias.copy_(layer.bias)
        y = conv(y if i == 0 else torch.cat([y, x], 1))
        if i != n - 1:
            y = torch.sin(head.w0 * y)
    return torch.sigmoid(y).transpose(1, 2)


@pytest.mark.parametrize("output", ["disparity", "unimodal", "bimodal"])
def test_shapes_kinds_and_ranges(output):
    torch.manual_seed(0)
    head = SMDHead(12, output=output, hidden=(32, 16), max_disp=64.0, scale_floor=0.5)
    p = head(torch.randn(3, 50, 12) * 3)
    assert isinstance(p, MixtureParams)
    assert p.kind == output
    assert head.out_dim == OUTPUT_DIMS[output]
    assert p.mu1.shape == (3, 50)
    assert ((p.mu1 >= 0) & (p.mu1 <= 64)).all()
    if output != "disparity":
        assert ((p.b1 >= 0.5) & (p.b1 <= 64)).all()
    if output == "bimodal":
        assert ((p.mu2 >= 0) & (p.mu2 <= 64)).all()
        assert ((p.b2 >= 0.5) & (p.b2 <= 64)).all()
        assert ((p.pi > 0) & (p.pi < 1)).all()
    else:
        assert p.mu2 is None and p.pi is None


def test_layer_widths_reconcatenate_input():
    head = SMDHead(40)
    assert [(m.in_features, m.out_features) for m in head.layers] == [
        (40, 1024),
        (1024 + 40, 512),
        (512 + 40, 256),
        (256 + 40, 128),
        (128 + 40, 5),
    ]
    # Same shapes as the official Conv1d weights (out, in, 1) once squeezed.
    assert head.flops_per_point() == 2 * (40 * 1024 + 1064 * 512 + 552 * 256 + 296 * 128 + 168 * 5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_official_conv1d_formulation(dtype):
    torch.manual_seed(1)
    head = SMDHead(9, hidden=(24, 16, 8), max_disp=100.0).to(dtype)
    feats = torch.randn(2, 30, 9, dtype=dtype)
    raw = head.raw(feats)
    ref = reference_regressor(head, feats)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(raw, ref, atol=tol, rtol=tol)
    # Official channel order (mu1, mu2, b1, b2, pi) mapped to input px.
    p = head(feats)
    torch.testing.assert_close(p.mu1, 100.0 * ref[..., 0])
    torch.testing.assert_close(p.mu2, 100.0 * ref[..., 1])
    torch.testing.assert_close(p.b1, head.scale_floor + (100.0 - head.scale_floor) * ref[..., 2])
    torch.testing.assert_close(p.pi, ref[..., 4])


def test_scale_floor_smooth_and_clamp():
    head = SMDHead(4, output="unimodal", hidden=(8,), max_disp=200.0)
    assert head.scale_floor == pytest.approx(2.0)  # default: 1 % of max_disp (official eps)
    with torch.no_grad():
        head.layers[-1].weight.zero_()
        head.layers[-1].bias.copy_(torch.tensor([0.0, -200.0]))  # sigmoid(b) -> 0
    p = head(torch.randn(1, 5, 4))
    torch.testing.assert_close(p.b1, torch.full((1, 5), 2.0))
    torch.testing.assert_close(p.mu1, torch.full((1, 5), 100.0))  # sigmoid(0) * max_disp
    # Smooth map keeps a gradient at moderate logits; clamp reproduces the official formula.
    clamp = SMDHead(4, output="unimodal", hidden=(8,), max_disp=200.0, scale_map="clamp")
    clamp.load_state_dict(head.state_dict())
    with torch.no_grad():
        clamp.layers[-1].bias.copy_(torch.tensor([0.0, -1.0]))
    x = torch.randn(1, 5, 4)
    s = clamp.raw(x)[..., 1]
    torch.testing.assert_close(clamp(x).b1, 200.0 * s.clamp(0.01, 1.0))


def test_gradients_finite_and_float64():
    torch.manual_seed(2)
    head = SMDHead(6, hidden=(16, 8)).double()
    feats = torch.randn(2, 7, 6, dtype=torch.float64, requires_grad=True)
    p = head(feats)
    (p.mu1.sum() + p.b1.log().sum() + p.pi.sum()).backward()
    assert feats.grad.dtype == torch.float64 and torch.isfinite(feats.grad).all()
    assert all(torch.isfinite(q.grad).all() for q in head.parameters())


def test_initialisations():
    torch.manual_seed(3)
    official = SMDHead(50, hidden=(64, 32))
    assert official.w0 == 1.0
    for layer in official.layers:  # PyTorch default: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        assert layer.weight.abs().max() <= 1 / math.sqrt(layer.in_features) + 1e-7
    siren = SMDHead(50, hidden=(64, 32), init="siren")
    assert siren.w0 == 30.0
    assert siren.layers[0].weight.abs().max() <= 1 / 50
    for layer in siren.layers[1:]:
        bound = math.sqrt(6 / layer.in_features) / 30
        assert layer.weight.abs().max() <= bound
        assert layer.weight.abs().max() > 0.8 * bound  # really uniform over the range
    relu = SMDHead(50, hidden=(64, 32), activation="relu", output="disparity")
    assert relu(torch.randn(1, 3, 50)).mu1.shape == (1, 3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"in_dim": 0}, "in_dim"),
        ({"in_dim": 8, "output": "trimodal"}, "unknown output"),
        ({"in_dim": 8, "max_disp": 0}, "max_disp"),
        ({"in_dim": 8, "max_disp": -3.0}, "max_disp"),
        ({"in_dim": 8, "scale_floor": 0.0}, "scale_floor"),
        ({"in_dim": 8, "max_disp": 10.0, "scale_floor": 20.0}, "scale_floor"),
        ({"in_dim": 8, "activation": "tanh"}, "activation"),
        ({"in_dim": 8, "hidden": ()}, "hidden"),
        ({"in_dim": 8, "init": "xavier"}, "init"),
    ],
)
def test_constructor_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SMDHead(**kwargs)


def test_feature_dim_mismatch():
    head = SMDHead(8, hidden=(4,))
    with pytest.raises(ValueError, match=r"\(B, N, 8\)"):
        head(torch.randn(2, 3, 7))
    with pytest.raises(TypeError, match="floating"):
        head(torch.ones(2, 3, 8, dtype=torch.int64))


def test_gradcheck_float64_split_weight_formulation():
    # raw() adds Wx @ x and Wh @ h into one buffer in place; autograd must see through it.
    torch.manual_seed(4)
    head = SMDHead(3, hidden=(5, 4), max_disp=10.0).double()
    feats = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: head.raw(f), (feats,))
    w = head.layers[1].weight
    assert torch.autograd.gradcheck(
        lambda weight: _raw_with(head, 1, weight, feats.detach()),
        (w.detach().clone().requires_grad_(),),
    )


def _raw_with(head, index, weight, feats):
    """head.raw with layer ``index``'s weight replaced by ``weight`` (for gradcheck)."""
    saved = head.layers[index].weight
    del head.layers[index].weight
    head.layers[index].weight = weight
    try:
        return head.raw(feats)
    finally:
        head.layers[index].weight = saved


@pytest.mark.parametrize("activation", ["sine", "relu", "leaky_relu"])
def test_inference_mode_in_place_path_equals_autograd_path(activation):
    torch.manual_seed(5)
    head = SMDHead(7, hidden=(16, 8), activation=activation, w0=2.0)
    feats = torch.randn(2, 11, 7) * 2
    with_grad = head.raw(feats)
    with torch.inference_mode():
        in_place = head.raw(feats)
    assert torch.equal(with_grad.detach(), in_place)


def test_bfloat16_hidden_layers_close_and_mu_not_quantized():
    torch.manual_seed(6)
    head = SMDHead(96, hidden=(64, 32), max_disp=256.0).eval()
    feats = torch.randn(1, 500, 96)
    with torch.inference_mode():
        ref = head(feats)
        low = head(feats, precision="bf16")
        assert low.mu1.dtype == torch.float32
        # bfloat16 rounding of the hidden layers only: within a few tenths of a px at 256 px
        assert (low.mu1 - ref.mu1).abs().max() < 0.5
        assert (low.pi - ref.pi).abs().max() < 0.01
        # A last layer with zero weights leaves mu = 256 sigmoid(bias) computed in float32:
        # 100.3 px exactly as in float32, where bfloat16 could only give 100.0 or 100.5.
        head.layers[-1].weight.zero_()
        head.layers[-1].bias[0] = torch.logit(torch.tensor(100.3 / 256.0))
        mu = head(feats, precision="bfloat16").mu1
    assert torch.equal(mu, head(feats).mu1.detach())
    assert abs(float(mu[0, 0]) - 100.3) < 1e-4


def test_precision_errors():
    head = SMDHead(4, hidden=(8,))
    with pytest.raises(ValueError, match="unknown precision 'float16'.*bfloat16"):
        head(torch.randn(3, 4), precision="float16")
