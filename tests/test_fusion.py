"""smdnets.fusion: batch norm folded into convolutions, channels-last 3D convs, the cache."""

import pytest
import torch
from torch import nn

from smdnets.backbones import create_backbone
from smdnets.fusion import InferenceCache, fold_batchnorm, inference_copy
from smdnets.head import SMDHead
from smdnets.model import SMDNet


def randomize_batchnorm(module: nn.Module, seed: int = 0) -> None:
    """Running statistics and affine parameters far from the identity, so that folding is
    exercised (fresh batch norms fold to the identity map)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.5)
                m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.2)


def test_fold_by_hand_one_channel():
    # y = g (w x - m) / sqrt(v + eps) + beta with w = 2, m = 1, v = 3, g = 4, beta = 0.5
    conv = nn.Conv2d(1, 1, 1, bias=False)
    bn = nn.BatchNorm2d(1, eps=1.0)
    with torch.no_grad():
        conv.weight.fill_(2.0)
        bn.running_mean.fill_(1.0)
        bn.running_var.fill_(3.0)
        bn.weight.fill_(4.0)
        bn.bias.fill_(0.5)
    seq = nn.Sequential(conv, bn).eval()
    assert fold_batchnorm(seq) == 1 and isinstance(seq[1], nn.Identity)
    # folded: weight 2 * 4 / 2 = 4, bias 0.5 - 1 * 4 / 2 = -1.5
    assert seq[0].weight.item() == 4.0 and seq[0].bias.item() == -1.5
    x = torch.tensor([[[[3.0]]]])
    assert seq(x).item() == 4.0 * 3.0 - 1.5


def test_fold_needs_eval_mode_and_skips_what_it_cannot_fold():
    with pytest.raises(ValueError, match="eval mode"):
        fold_batchnorm(nn.Sequential(nn.Conv2d(2, 3, 3), nn.BatchNorm2d(3)))
    untracked = nn.Sequential(nn.Conv2d(2, 3, 3), nn.BatchNorm2d(3, track_running_stats=False))
    bn_first = nn.Sequential(nn.BatchNorm2d(2), nn.Conv2d(2, 3, 3))
    assert fold_batchnorm(untracked.eval()) == 0 and fold_batchnorm(bn_first.eval()) == 0


@pytest.mark.parametrize("name", ["psm", "hsm", "unet"])
def test_inference_copy_computes_the_same_features(name):
    torch.manual_seed(0)
    kw = {"psm": {"max_disp": 32}, "hsm": {"max_disp": 64}}.get(name, {})
    bb = create_backbone(name, width="tiny", **kw).double()
    randomize_batchnorm(bb)
    bb.train()  # the original's mode and weights must survive
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    fast = inference_copy(bb)
    assert bb.training and all(torch.equal(before[k], v) for k, v in bb.state_dict().items())
    remaining = sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in fast.modules())
    if name in ("psm", "hsm"):  # every batch norm follows a convolution in a Sequential
        assert remaining == 0
    g = torch.Generator().manual_seed(1)
    left = torch.rand(1, 3, 64, 128, generator=g, dtype=torch.float64)
    right = torch.roll(left, -2, dims=-1)
    with torch.no_grad():
        ref = bb.eval()(left, right).features
        got = fast(left, right).features
    for a, b in zip(ref, got):
        torch.testing.assert_close(b, a, atol=1e-10, rtol=1e-10)


def test_predict_follows_the_weights_through_training_and_loading():
    torch.manual_seed(0)
    bb = create_backbone("psm", width="tiny", max_disp=32)
    model = SMDNet(bb, SMDHead(bb.feature_dim, hidden=(16,), max_disp=32.0))
    g = torch.Generator().manual_seed(2)
    left = torch.rand(1, 3, 32, 48, generator=g)
    right = torch.roll(left, -2, dims=-1)
    first = model.predict(left, right, scale=1)["mu1"]
    fast = model.inference_backbone()
    assert model.inference_backbone() is fast  # unchanged weights: the same copy
    # one optimizer step changes the weights (and, in train mode, the running statistics)
    opt = torch.optim.SGD(model.parameters(), lr=0.01)
    coords = torch.rand(1, 64, 2) * torch.tensor([47.0, 31.0])
    model.train()
    model(left, right, coords).mu1.mean().backward()
    opt.step()
    after = model.predict(left, right, scale=1)["mu1"]
    assert model.inference_backbone() is not fast
    fresh = SMDNet(
        create_backbone("psm", width="tiny", max_disp=32),
        SMDHead(bb.feature_dim, hidden=(16,), max_disp=32.0),
    )
    fresh.load_state_dict(model.state_dict())
    torch.testing.assert_close(after, fresh.predict(left, right, scale=1)["mu1"])
    assert not torch.allclose(after, first)
    # load_state_dict copies in place: the cache sees it
    model.load_state_dict(fresh.state_dict() | {"head.layers.0.bias": torch.zeros(16)})
    moved = model.predict(left, right, scale=1)["mu1"]
    assert not torch.allclose(moved, after)


def test_the_cache_is_no_submodule():
    bb = create_backbone("unet", width="tiny")
    model = SMDNet(bb, SMDHead(bb.feature_dim, hidden=(8,)))
    keys = set(model.state_dict())
    model.inference_backbone()
    assert set(model.state_dict()) == keys
    assert sum(p.numel() for p in model.parameters()) == sum(
        p.numel() for p in bb.parameters()
    ) + sum(p.numel() for p in model.head.parameters())
    assert isinstance(model._inference, InferenceCache)


def test_channels_last_3d_keeps_values_and_the_layout_follows_the_device():
    from smdnets.engine.builders import build_model
    from smdnets.engine.config import get_preset
    from smdnets.engine.train import _setup_model_and_optim
    from smdnets.fusion import channels_last_3d

    torch.manual_seed(0)
    bb = create_backbone("psm", width="tiny", max_disp=32).double().eval()
    g = torch.Generator().manual_seed(3)
    left = torch.rand(1, 3, 32, 64, generator=g, dtype=torch.float64)
    right = torch.roll(left, -2, dims=-1)
    with torch.no_grad():
        ref = bb(left, right).features
        n3d = sum(isinstance(m, nn.Conv3d | nn.ConvTranspose3d) for m in bb.modules())
        assert channels_last_3d(bb) == n3d > 0
        got = bb(left, right).features
    for a, b in zip(ref, got):
        torch.testing.assert_close(b, a, atol=1e-10, rtol=1e-10)
    cfg = get_preset("psm-bimodal-dda10", "tiny")

    def conv3d(model):
        return [m.weight for m in model.modules() if isinstance(m, nn.Conv3d)]

    def last(w):
        return w.is_contiguous(memory_format=torch.channels_last_3d)

    # the one decision (fusion.prefers_channels_last): a model built for CUDA keeps the
    # default layout (checked on any machine: build_model does not move it), for the CPU not
    assert all(w.is_contiguous() and not last(w) for w in conv3d(build_model(cfg, "cuda")))
    model, *_ = _setup_model_and_optim(cfg, torch.device("cpu"))  # training on the CPU
    assert conv3d(model) and all(last(w) for w in conv3d(model))


def test_inference_copy_layout_on_cpu():
    bb = create_backbone("psm", width="tiny", max_disp=32)
    fast = inference_copy(bb)
    w = [m.weight for m in fast.modules() if isinstance(m, nn.Conv3d | nn.ConvTranspose3d)]
    assert w and all(t.is_contiguous(memory_format=torch.channels_last_3d) for t in w)
    # the original keeps its layout
    assert all(
        m.weight.is_contiguous()
        for m in bb.modules()
        if isinstance(m, nn.Conv3d | nn.ConvTranspose3d)
    )
