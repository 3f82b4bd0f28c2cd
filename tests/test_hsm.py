"""Tests of the HSMNet backbone (smdnets.backbones.hsm)."""

import pytest
import torch

from smdnets.backbones import BackboneOutput, count_parameters, create_backbone
from smdnets.backbones.hsm import HSMNet, regress, to_pixel_bins
from smdnets.backbones.hsm_blocks import diff_volume, pool_sizes

H, W = 64, 128


def soft_argmin(logits):
    """Expected 1-px bin index of softmax(logits) over dim 1 (input px)."""
    bins = torch.arange(logits.shape[1], dtype=logits.dtype).view(1, -1, 1, 1)
    return (logits.softmax(dim=1) * bins).sum(dim=1)


def _pair(mode="binocular", b=1, h=H, w=W, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = 3 if mode == "binocular" else 1
    left = torch.rand(b, c, h, w, generator=g, dtype=dtype)
    right = torch.rand(b, c, h, w, generator=g, dtype=dtype)
    return left, right


def test_full_parameter_count_matches_reference():
    # gengshan-y/high-res-stereo HSMNet(maxdisp, clean, level=1): 3,174,132 for any maxdisp.
    for max_disp in (128, 192, 384):
        net = create_backbone("hsm", max_disp=max_disp, width="full")
        assert count_parameters(net) == 3_174_132
        assert net.feature_dim == max_disp // 16 + 352
    assert isinstance(create_backbone("hsm"), HSMNet)


def test_tiny_is_small():
    net = create_backbone("hsm", width="tiny")
    assert count_parameters(net) < 200_000
    assert net.stride == 64 and net.max_disp == 192


@pytest.mark.parametrize("mode", ["binocular", "active"])
@pytest.mark.parametrize("training", [True, False])
def test_shapes_and_finite(mode, training):
    net = create_backbone("hsm", width="tiny", mode=mode, max_disp=128)
    assert net.in_channels == (3 if mode == "binocular" else 1) and net.mode == mode
    net.train(training)
    left, right = _pair(mode, b=2)
    with torch.no_grad():
        out = net(left, right, original=True)
    assert isinstance(out, BackboneOutput)
    # finest logits at 1/8 (max_disp/16 bins), stem at 1/2, fusions at 1/8, 1/16, 1/32
    expected = [(8, 8, 16), (16, 32, 64), (16, 8, 16), (32, 4, 8), (32, 2, 4)]
    assert [tuple(f.shape[1:]) for f in out.features] == expected
    assert sum(f.shape[1] for f in out.features) == net.feature_dim
    n_out = 4 if training else 1
    assert len(out.disparity) == len(out.cost_logits) == n_out
    for d, c in zip(out.disparity, out.cost_logits):
        assert d.shape == (2, H, W) and c.shape == (2, 128, H, W)
        assert torch.isfinite(d).all() and torch.isfinite(c).all()
        assert (d >= 0).all() and (d <= 128).all()
    assert all(torch.isfinite(f).all() for f in out.features)


def test_original_false_skips_extra_outputs_and_keeps_features():
    net = create_backbone("hsm", width="tiny").eval()
    left, right = _pair()
    with torch.no_grad():
        a = net(left, right)
        b = net(left, right, original=True)
    assert a.disparity is None and a.cost_logits is None
    for fa, fb in zip(a.features, b.features):
        torch.testing.assert_close(fa, fb)


def test_every_parameter_gets_a_gradient():
    net = create_backbone("hsm", width="tiny").train()
    left, right = _pair()
    out = net(left, right, original=True)
    loss = sum(f.square().mean() for f in out.features)
    loss = loss + sum(d.mean() for d in out.disparity) + sum(c.mean() for c in out.cost_logits)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing


def test_float64_and_batch_of_one_in_training():
    # One sample: the globally pooled 3D pyramid branch has one value per channel (_OneValueSafe).
    net = create_backbone("hsm", width="tiny", mode="active").double().train()
    left, right = _pair("active", dtype=torch.float64)
    out = net(left, right, original=True)
    assert out.disparity[-1].dtype == torch.float64
    assert torch.isfinite(out.disparity[-1]).all()


def test_tiny_forward_backward_smoke():
    net = create_backbone("hsm", width="tiny").train()
    left, right = _pair()
    out = net(left, right, original=True)
    (out.features[0].mean() + out.disparity[-1].mean()).backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)  # gradients reach the weights


def test_clean_threshold_marks_uncertain_pixels():
    net = HSMNet(width="tiny", clean=0.0).eval()
    left, right = _pair()
    with torch.no_grad():
        disp = net(left, right, original=True).disparity[-1]
    assert torch.isinf(disp).all()  # the entropy of a random net is > 0 everywhere
    net.clean = -1  # the reference's "off"
    with torch.no_grad():
        assert torch.isfinite(net(left, right, original=True).disparity[-1]).all()


def test_regress_and_pixel_bins_hand_case():
    # Peaked logits on bin 3 of 16-px bins: disparity 48 px; 1-px bins peak at 48.
    logits = torch.full((1, 12, 2, 2), -50.0)
    logits[:, 3] = 0.0
    disp, ent = regress(logits, 16, (4, 4), entropy=True)
    torch.testing.assert_close(disp, torch.full((1, 4, 4), 48.0))
    assert (ent < 1e-6).all()
    fine = to_pixel_bins(logits, 16, 192, (4, 4))
    assert fine.shape == (1, 192, 4, 4)
    assert (fine.argmax(dim=1) == 48).all()
    torch.testing.assert_close(fine[:, 40], torch.full((1, 4, 4), -25.0))  # halfway 2 -> 3
    torch.testing.assert_close(soft_argmin(fine), disp, atol=0.5, rtol=0)
    torch.testing.assert_close(fine[:, 176:], fine[:, 176:177].expand(-1, 16, -1, -1))


def test_pixel_bins_commute_with_spatial_upsampling():
    # to_pixel_bins resamples disparity first; doing space first must give the same volume.
    g = torch.Generator().manual_seed(2)
    logits = torch.randn(2, 4, 3, 5, generator=g, dtype=torch.float64)
    up = torch.nn.functional.interpolate(logits, size=(6, 10), mode="bilinear", align_corners=False)
    pos = (torch.arange(64, dtype=torch.float64) / 16).clamp(max=3)
    lo = pos.floor().long()
    hi = (lo + 1).clamp(max=3)
    frac = (pos - lo).view(1, -1, 1, 1)
    want = up[:, lo] * (1 - frac) + up[:, hi] * frac
    torch.testing.assert_close(to_pixel_bins(logits, 16, 64, (6, 10)), want)


def test_diff_volume_matches_definition():
    g = torch.Generator().manual_seed(1)
    left, right = torch.rand(2, 3, 4, 6, generator=g), torch.rand(2, 3, 4, 6, generator=g)
    vol = diff_volume(left, right, 8)
    assert vol.shape == (2, 3, 8, 4, 6)
    for i in range(8):
        for x in range(6):
            want = (left[..., x] - right[..., x - i]).abs() if x >= i else torch.zeros(2, 3, 4)
            torch.testing.assert_close(vol[:, :, i, :, x], want)


def test_pool_sizes_clamped():
    assert pool_sizes((1, 2)) == [1, 1, 1, 1]
    assert pool_sizes((8, 16)) == [1, 2, 3, 4]


def test_bad_inputs():
    net = create_backbone("hsm", width="tiny")
    left, right = _pair()
    with pytest.raises(ValueError, match="right"):
        net(left)
    with pytest.raises(ValueError, match="multiples of its stride 64"):
        net(left[..., :96], right[..., :96])
    with pytest.raises(ValueError, match="channel"):
        net(left[:, :1], right[:, :1])
    with pytest.raises(ValueError, match="same shape"):
        net(left, right[:, :, :, :64])
    with pytest.raises(TypeError, match="floating point"):
        net((left * 255).to(torch.uint8), (right * 255).to(torch.uint8))
    with pytest.raises(ValueError, match="multiple of 64"):
        create_backbone("hsm", max_disp=100)
    with pytest.raises(ValueError, match="mode"):
        create_backbone("hsm", mode="monocular")
    with pytest.raises(ValueError, match="width"):
        create_backbone("hsm", width="huge")


@pytest.mark.slow
def test_full_width_forward_backward():
    net = create_backbone("hsm", width="full").train()
    left, right = _pair(b=2)
    out = net(left, right, original=True)
    assert [tuple(f.shape[1:]) for f in out.features][1:] == [
        (32, 32, 64),
        (64, 8, 16),
        (128, 4, 8),
        (128, 2, 4),
    ]
    sum(d.mean() for d in out.disparity).backward()
    assert all(p.grad is not None for p in net.parameters())
