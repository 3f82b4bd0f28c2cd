"""Backbone contract tests, parametrized over every registered backbone and supported mode."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from smdnets.backbones import (
    Backbone,
    BackboneOutput,
    count_parameters,
    create_backbone,
    get_backbone_class,
    list_backbones,
)
from smdnets.backbones.psm_blocks import (
    _pool_window,
    concat_cost_volume,
    groupwise_correlation_volume,
    soft_argmin,
)

MAX_DISP = 128  # a multiple of every backbone's disparity granularity
NAMES = list_backbones()
NAME_MODES = [(n, m) for n in NAMES for m in get_backbone_class(n).modes]


def _size(stride: int, h: int = 64, w: int = 128) -> tuple[int, int]:
    """Smallest (H, W) >= (h, w) that is a multiple of ``stride``."""
    return math.ceil(h / stride) * stride, math.ceil(w / stride) * stride


def _make(name: str, mode: str = "binocular", **kw) -> Backbone:
    torch.manual_seed(0)
    return create_backbone(name, width="tiny", mode=mode, max_disp=MAX_DISP, **kw)


def _inputs(net: Backbone, b: int = 2, size: tuple[int, int] | None = None, dtype=torch.float32):
    h, w = size or _size(net.stride)
    g = torch.Generator().manual_seed(1)
    left = torch.rand(b, net.in_channels, h, w, generator=g, dtype=dtype)
    right = None if net.mode == "monocular" else torch.rand(left.shape, generator=g, dtype=dtype)
    return left, right


def _head_like_loss(out: BackboneOutput) -> torch.Tensor:
    """Random projections of every output (a plain mean would give BN affine weights zero grad)."""
    g = torch.Generator().manual_seed(2)
    tensors = list(out.features) + list(out.disparity or []) + list(out.cost_logits or [])
    return sum((t * torch.randn(t.shape, generator=g, dtype=t.dtype)).mean() for t in tensors)


def test_registry() -> None:
    assert {"psm", "unet"} <= set(NAMES)
    assert NAMES == sorted(NAMES)
    with pytest.raises(ValueError, match="unknown backbone 'nope'.*psm"):
        create_backbone("nope")
    for name in NAMES:
        assert issubclass(get_backbone_class(name), Backbone)


@pytest.mark.parametrize(("name", "mode"), NAME_MODES)
def test_output_shapes_and_finite(name: str, mode: str) -> None:
    net = _make(name, mode).train()
    left, right = _inputs(net)
    b, _, h, w = left.shape
    out = net(left, right, original=True)
    assert isinstance(out, BackboneOutput)
    assert sum(f.shape[1] for f in out.features) == net.feature_dim
    for f in out.features:
        assert f.dim() == 4 and f.shape[0] == b
        # Each map covers the input extent with an integer down-sampling factor.
        assert h % f.shape[2] == 0 and w % f.shape[3] == 0
        assert h // f.shape[2] == w // f.shape[3]
        assert torch.isfinite(f).all()
    assert out.disparity is not None and len(out.disparity) >= 1
    for d in out.disparity:
        assert d.shape == (b, h, w) and torch.isfinite(d).all()
        assert d.min() >= 0 and d.max() <= net.max_disp
    if out.cost_logits is not None:
        assert len(out.cost_logits) == len(out.disparity)
        for c in out.cost_logits:
            assert c.shape == (b, net.max_disp, h, w) and torch.isfinite(c).all()


@pytest.mark.parametrize(("name", "mode"), NAME_MODES)
def test_every_parameter_gets_a_gradient(name: str, mode: str) -> None:
    net = _make(name, mode).train()
    left, right = _inputs(net)
    _head_like_loss(net(left, right, original=True)).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.any()]
    assert not missing, f"parameters without gradient: {missing}"
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


@pytest.mark.parametrize("name", NAMES)
def test_train_eval_output_counts(name: str) -> None:
    net = _make(name)
    left, right = _inputs(net)
    with torch.no_grad():
        plain = net.eval()(left, right)
        assert plain.disparity is None and plain.cost_logits is None
        n_eval = len(net(left, right, original=True).disparity)
        n_train = len(net.train()(left, right, original=True).disparity)
    assert n_eval == 1  # eval: the final output only
    assert n_train >= 1
    if name == "psm":
        assert n_train == 3  # one per hourglass (smooth-L1 weights 0.5 / 0.7 / 1.0)


# Full-width parameter counts of the public reference implementations (JiaRenChang/PSMNet
# "stackhourglass", gengshan-y/high-res-stereo); they do not depend on max_disp.
REFERENCE_COUNTS = {"psm": 5_224_768, "hsm": 3_174_132}


@pytest.mark.parametrize("name", sorted(REFERENCE_COUNTS))
def test_reference_parameter_counts(name: str) -> None:
    for max_disp in (192, 256):
        net = create_backbone(name, max_disp=max_disp)
        assert count_parameters(net) == REFERENCE_COUNTS[name]


def test_psm_reference_parameter_count() -> None:
    # JiaRenChang/PSMNet stackhourglass: 5,224,768 parameters, independent of max_disp.
    for max_disp in (192, 256):
        assert count_parameters(create_backbone("psm", max_disp=max_disp)) == 5_224_768
    psm = create_backbone("psm")
    assert (psm.stride, psm.feature_dim, psm.in_channels) == (16, 192 // 4 + 32, 3)
    active = create_backbone("psm", mode="active")
    assert active.in_channels == 1
    assert count_parameters(active) == 5_224_768 - 32 * 2 * 9  # first conv sees 1 channel, not 3


def test_unet_is_resnet18_monodepth2() -> None:
    mono = create_backbone("unet", mode="monocular")
    assert count_parameters(mono.encoder) == 11_176_512  # torchvision resnet18 without fc
    assert mono.feature_dim == 128 + 64 + 32 + 16  # official init_dim 240
    assert (mono.stride, mono.in_channels) == (32, 3)
    assert create_backbone("unet", mode="active").encoder.stem[0].in_channels == 2
    assert create_backbone("unet").encoder.stem[0].in_channels == 6


@pytest.mark.parametrize("name", NAMES)
def test_input_validation(name: str) -> None:
    net = _make(name).eval()
    left, right = _inputs(net, b=1)
    s = net.stride
    with pytest.raises(ValueError, match="multiple"):
        net(left[..., : left.shape[-1] - s // 2], right[..., : right.shape[-1] - s // 2])
    with pytest.raises(ValueError, match="channel"):
        net(left.repeat(1, 2, 1, 1), right.repeat(1, 2, 1, 1))
    with pytest.raises(ValueError, match="same shape"):
        net(left, right[..., :-s])
    with pytest.raises(ValueError, match="right"):
        net(left, None)
    with pytest.raises(TypeError, match="floating"):
        net((left * 255).to(torch.uint8), (right * 255).to(torch.uint8))
    bad = left.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        net(bad, right)
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        net(left[0], right[0])


def test_bad_configuration() -> None:
    with pytest.raises(ValueError, match="width"):
        create_backbone("psm", width="huge")
    with pytest.raises(ValueError, match="mode"):
        create_backbone("psm", mode="monocular")
    with pytest.raises(ValueError, match="multiple of 16"):
        create_backbone("psm", max_disp=100)
    assert create_backbone("unet", width="tiny", max_disp=np.int64(64)).max_disp == 64
    for bad in (0, -32, 1.5, True):
        with pytest.raises(ValueError, match="max_disp"):
            create_backbone("unet", max_disp=bad)
    mono = create_backbone("unet", width="tiny", mode="monocular")
    with pytest.raises(ValueError, match="monocular"):
        mono(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64))


@pytest.mark.parametrize("name", NAMES)
def test_tiny_forward_backward_gives_finite_gradients(name: str) -> None:
    # Speed is measured by `smdnets bench --only backbones`, never asserted here.
    net = _make(name).train()
    left, right = _inputs(net, b=1)
    _head_like_loss(net(left, right, original=True)).backward()
    grads = [p.grad for p in net.parameters() if p.requires_grad]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("name", NAMES)
def test_float64_and_other_sizes(name: str) -> None:
    net = _make(name).double().eval()
    h, w = 3 * net.stride, 5 * net.stride  # non-power-of-two multiples of the stride
    left, right = _inputs(net, b=1, size=(h, w), dtype=torch.float64)
    with torch.no_grad():
        out = net(left, right, original=True)
    assert all(f.dtype == torch.float64 and torch.isfinite(f).all() for f in out.features)
    assert out.disparity[-1].shape == (1, h, w) and out.disparity[-1].dtype == torch.float64


@pytest.mark.parametrize("name", NAMES)
def test_eval_is_per_sample(name: str) -> None:
    net = _make(name).eval()
    left, right = _inputs(net, b=2)
    with torch.no_grad():
        both = net(left, right).features
        first = net(left[:1], None if right is None else right[:1]).features
    for a, b in zip(both, first, strict=True):
        torch.testing.assert_close(a[:1], b, rtol=1e-4, atol=1e-4 * float(b.abs().max()))


def test_concat_cost_volume_hand_case() -> None:
    left = torch.arange(5.0).view(1, 1, 1, 5)
    right = 10 + torch.arange(5.0).view(1, 1, 1, 5)
    vol = concat_cost_volume(left, right, num_disp=3)  # (1, 2, 3, 1, 5)
    assert vol.shape == (1, 2, 3, 1, 5)
    # Level d, column x: [left(x), right(x - d)], zero where x < d.
    torch.testing.assert_close(vol[0, 0, 2, 0], torch.tensor([0.0, 0, 2, 3, 4]))
    torch.testing.assert_close(vol[0, 1, 2, 0], torch.tensor([0.0, 0, 10, 11, 12]))
    torch.testing.assert_close(vol[0, 1, 0, 0], right[0, 0, 0])


@pytest.mark.parametrize(("num_disp", "w"), [(12, 16), (8, 5)])
def test_concat_cost_volume_matches_reference_loop(num_disp: int, w: int) -> None:
    g = torch.Generator().manual_seed(3)
    left, right = torch.randn(2, 3, 4, w, generator=g), torch.randn(2, 3, 4, w, generator=g)
    ref = left.new_zeros(2, 6, num_disp, 4, w)
    for d in range(min(num_disp, w)):  # the reference implementation's loop
        ref[:, :3, d, :, d:] = left[..., d:]
        ref[:, 3:, d, :, d:] = right[..., : w - d]
    torch.testing.assert_close(concat_cost_volume(left, right, num_disp), ref, rtol=0, atol=0)


def test_groupwise_correlation_hand_case() -> None:
    # 4 channels in 2 groups; left(x) = (1, 2, 3, 4) * x, right(x) = (1, 1, 2, 2) at every x.
    left = torch.tensor([1.0, 2, 3, 4]).view(1, 4, 1, 1) * torch.arange(3.0).view(1, 1, 1, 3)
    right = torch.tensor([1.0, 1, 2, 2]).view(1, 4, 1, 1).expand(1, 4, 1, 3)
    vol = groupwise_correlation_volume(left, right, num_disp=2, groups=2)
    assert vol.shape == (1, 2, 2, 1, 3)
    # group 0: mean(1 * 1, 2 * 1) * x = 1.5 x; group 1: mean(3 * 2, 4 * 2) * x = 7 x; x < d is 0
    torch.testing.assert_close(vol[0, 0, 0, 0], torch.tensor([0.0, 1.5, 3.0]))
    torch.testing.assert_close(vol[0, 1, 1, 0], torch.tensor([0.0, 7.0, 14.0]))


def test_groupwise_correlation_peaks_at_the_true_disparity() -> None:
    # right(x) = scene(x + 3), left(x) = scene(x): right(x - 3) = left(x), disparity 3
    g = torch.Generator().manual_seed(0)
    scene = torch.randn(1, 8, 2, 24, generator=g)
    left, right = scene[..., :16], scene[..., 3:19]
    vol = groupwise_correlation_volume(left, right, num_disp=8, groups=4)
    assert vol.shape == (1, 4, 8, 2, 16)
    # columns x >= 7 see every level; each group's mean correlation is largest at d = 3
    per_level = vol[0, :, :, :, 7:].mean(dim=(2, 3))  # (groups, levels)
    assert per_level.argmax(dim=1).tolist() == [3, 3, 3, 3]


def test_groupwise_correlation_rejects_groups_that_do_not_divide() -> None:
    x = torch.zeros(1, 6, 1, 4)
    with pytest.raises(ValueError, match="divide the 6 feature channels"):
        groupwise_correlation_volume(x, x, num_disp=2, groups=4)
    with pytest.raises(ValueError, match="correlation_groups must be 0 or divide the 16"):
        create_backbone("psm", width="tiny", max_disp=64, correlation_groups=3)


def test_psmnet_with_correlation_groups_widens_only_the_first_3d_conv() -> None:
    plain = create_backbone("psm", width="tiny", max_disp=64)
    gwc = create_backbone("psm", width="tiny", max_disp=64, correlation_groups=4)
    # 4 more input channels x 8 output channels x 27 taps in dres0's first conv, nothing else
    assert count_parameters(gwc) - count_parameters(plain) == 4 * 8 * 27
    assert count_parameters(create_backbone("psm", max_disp=192)) == 5_224_768  # default: PSMNet
    x = torch.rand(1, 3, 32, 64)
    gwc.eval()
    with torch.no_grad():
        out = gwc(x, x.flip(-1), original=True)
    assert out.features[0].shape == (1, 16, 8, 16) and out.disparity[0].shape == (1, 32, 64)


def test_soft_argmin_and_pool_window() -> None:
    logits = torch.full((1, 8, 1, 2), -1e4)
    logits[0, 5, 0, 0] = logits[0, 2, 0, 1] = 0.0
    torch.testing.assert_close(soft_argmin(logits), torch.tensor([[[5.0, 2.0]]]))
    two = torch.full((1, 4, 1, 1), -1e4)
    two[0, 1] = two[0, 3] = 0.0
    torch.testing.assert_close(soft_argmin(two), torch.tensor([[[2.0]]]))  # mean of 1 and 3
    # Published SPP windows are kept on the standard 256x512 crop (64x128 at 1/4) ...
    assert [_pool_window(s, 64, 128) for s in (64, 32, 16, 8)] == [64, 32, 16, 8]
    # ... and clamped (at least two pooled cells) on small inputs.
    assert _pool_window(64, 16, 32) == 16 and _pool_window(64, 16, 16) == 8


def test_psm_disparity_matches_its_logits() -> None:
    net = _make("psm").eval()
    left, right = _inputs(net, b=1)
    with torch.no_grad():
        out = net(left, right, original=True)
    torch.testing.assert_close(out.disparity[0], soft_argmin(out.cost_logits[0]))
    assert out.features[0].shape[1] == MAX_DISP // 4  # logits at 1/4: one channel per level
