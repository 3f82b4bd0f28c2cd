"""Tests for smdnets.model.SMDNet: forward at points, dense predict at any size, padding, errors."""

import numpy as np
import pytest
import torch
from torch import nn

from smdnets import mixture
from smdnets.backbones import BackboneOutput
from smdnets.backbones.base import Backbone
from smdnets.head import SMDHead
from smdnets.model import SMDNet
from smdnets.query import dense_coords


class ConvBackbone(Backbone):
    """A tiny backbone obeying the contract; refuses inputs that are not stride multiples."""

    modes = ("binocular", "monocular", "active")

    def __init__(self, mode: str = "binocular", stride: int = 4, in_channels: int = 3) -> None:
        super().__init__(mode=mode, max_disp=16, stride=stride, in_channels=in_channels)
        views = 1 if mode == "monocular" else 2
        self.full = nn.Conv2d(views * in_channels, 5, 3, padding=1)
        self.coarse = nn.Conv2d(5, 3, 3, stride=stride, padding=1)
        self.disp = nn.Conv2d(5, 1, 1)
        self.feature_dim = 8
        self.calls = 0

    def forward(self, left, right=None, *, original=False):
        assert left.shape[-1] % self.stride == 0 and left.shape[-2] % self.stride == 0
        self.calls += 1
        x = left if right is None else torch.cat([left, right], 1)
        f = torch.tanh(self.full(x))
        disp = [torch.sigmoid(self.disp(f))[:, 0] * self.max_disp] if original else None
        return BackboneOutput(features=[f, torch.tanh(self.coarse(f))], disparity=disp)


def make_model(backbone="conv", output="bimodal", mode="binocular"):
    torch.manual_seed(0)
    if backbone == "unet":
        from smdnets.backbones import create_backbone

        bb = create_backbone("unet", width="tiny", mode=mode)
    else:
        bb = ConvBackbone(mode=mode)
    head = SMDHead(bb.feature_dim, output=output, hidden=(32, 16), max_disp=16.0)
    return SMDNet(bb, head).eval()


def pair(b=1, h=20, w=28, c=3):
    g = torch.Generator().manual_seed(1)
    return torch.rand(b, c, h, w, generator=g), torch.rand(b, c, h, w, generator=g)


@pytest.mark.parametrize("backbone", ["conv", "unet"])
def test_predict_scale1_equals_forward_at_pixel_centres(backbone):
    model = make_model(backbone)
    h, w = (20, 28) if backbone == "conv" else (40, 70)  # neither a multiple of the stride
    left, right = pair(2, h, w)
    pred = model.predict(left, right, scale=1, chunk=301)
    coords = dense_coords((h, w)).unsqueeze(0).expand(2, -1, -1)
    with torch.no_grad():
        params = model(left, right, coords)
    for k in ("mu1", "b1", "mu2", "b2", "pi"):
        assert pred[k].shape == (2, h, w)
        torch.testing.assert_close(pred[k].reshape(2, -1), getattr(params, k), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pred["disparity"].reshape(2, -1), mixture.mode(params))
    ent = mixture.entropy(params)
    torch.testing.assert_close(pred["entropy"].reshape(2, -1), ent, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize(
    ("scale", "size"), [(2, (40, 56)), (4, (80, 112)), (2.5, (50, 70)), (0.5, (10, 14))]
)
def test_predict_output_sizes(scale, size):
    model = make_model()
    left, right = pair(1, 20, 28)
    pred = model.predict(left, right, scale=scale, with_entropy=False)
    assert set(pred) == {"disparity", "mu1", "b1", "mu2", "b2", "pi"}
    assert all(v.shape == (1, *size) for v in pred.values())
    # The out grid maps onto the unpadded image: compare with forward at the grid's centres.
    coords = dense_coords(size, (20, 28)).unsqueeze(0)
    with torch.no_grad():
        params = model(left, right, coords)
    torch.testing.assert_close(pred["mu1"].reshape(1, -1), params.mu1, atol=1e-5, rtol=1e-5)


def test_padding_non_multiple_input_and_single_backbone_call():
    model = make_model()
    left, right = pair(1, 21, 30)  # stride 4: padded to 24 x 32 internally
    fast = model.inference_backbone()  # what predict runs (cached; smdnets.fusion)
    fast.calls = 0
    pred = model.predict(left, right, out_size=(33, 47), chunk=100, keys=["disparity"])
    assert fast.calls == 1  # the backbone runs once for all chunks
    assert model.inference_backbone() is fast
    assert set(pred) == {"disparity"} and pred["disparity"].shape == (1, 33, 47)
    orig = model.predict_original(left, right)
    assert orig.shape == (1, 21, 30)


def test_outputs_memmap_and_head_kinds(tmp_path):
    model = make_model(output="unimodal")
    left, right = pair(1, 12, 16)
    assert model.available_outputs() == ["disparity", "mu1", "b1", "entropy"]
    mm = np.lib.format.open_memmap(tmp_path / "d.npy", mode="w+", dtype=np.float32, shape=(30, 40))
    res = model.predict(left, right, scale=2.5, outputs={"disparity": mm}, chunk=111)
    assert res["disparity"] is mm and set(res) == {"disparity"}
    ref = model.predict(left, right, scale=2.5)
    np.testing.assert_allclose(mm, ref["disparity"][0].numpy(), atol=1e-6)
    torch.testing.assert_close(ref["entropy"], 1 + torch.log(2 * ref["b1"]))
    disp_model = make_model(output="disparity")
    assert set(disp_model.predict(left, right, scale=1)) == {"disparity", "mu1"}


def test_predict_float64():
    model = make_model().double()
    left, right = pair(1, 12, 16)
    pred = model.predict(left.double(), right.double(), scale=1.5)
    assert all(v.dtype == torch.float64 and v.shape == (1, 18, 24) for v in pred.values())
    assert torch.isfinite(pred["entropy"]).all()


def test_monocular_and_training_mode_restored():
    model = make_model(mode="monocular").train()
    left, _ = pair(1, 12, 16)
    pred = model.predict(left, scale=1)
    assert pred["disparity"].shape == (1, 12, 16)
    assert model.training  # predict switches to eval temporarily
    with pytest.raises(ValueError, match="right=None"):
        model.predict(left, left, scale=1)


def test_forward_gradients_reach_backbone():
    model = make_model().train()
    left, right = pair(2, 16, 20)
    coords = torch.rand(2, 30, 2) * torch.tensor([20.0, 16.0])
    p = model(left, right, coords)
    assert p.mu1.shape == (2, 30)
    mixture.bimodal_log_prob(torch.full((2, 30), 5.0), p).mean().backward()
    assert model.backbone.full.weight.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({}, "exactly one"),
        ({"scale": 2, "out_size": (4, 4)}, "exactly one"),
        ({"scale": 0}, "positive"),
        ({"scale": -1.5}, "positive"),
        ({"scale": float("nan")}, "positive"),
        ({"scale": 0.01}, "empty output"),
        ({"out_size": (0, 5)}, "out_size"),
        ({"out_size": (4.5, 5)}, "out_size"),
        ({"scale": 1, "keys": ["depth"]}, "not available"),
    ],
)
def test_predict_argument_errors(kwargs, match):
    model = make_model()
    left, right = pair(1, 12, 16)
    with pytest.raises(ValueError, match=match):
        model.predict(left, right, **kwargs)


def test_input_errors():
    model = make_model()
    left, right = pair(1, 12, 16)
    with pytest.raises(ValueError, match="same shape"):
        model.predict(left, right[..., :-1], scale=1)
    with pytest.raises(ValueError, match="3 channel"):
        model.predict(left[:, :1], right[:, :1], scale=1)
    with pytest.raises(ValueError, match="right image"):
        model.predict(left, None, scale=1)
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        model.predict(left[0], right[0], scale=1)
    with pytest.raises(TypeError, match="floating"):
        model.predict((left * 255).to(torch.uint8), right, scale=1)
    with pytest.raises(ValueError, match="inside the image"):
        # x = 15 lies in the padding (width 14 is padded to 16): refused.
        model(left[..., :14], right[..., :14], torch.tensor([[[15.0, 3.0]]]))
    with pytest.raises(ValueError, match="feature_dim"):
        SMDNet(ConvBackbone(), SMDHead(7, hidden=(4,)))


def test_pad_to_stride_replicates_bottom_right_edges():
    import torch

    from smdnets.model import pad_to_stride

    x = torch.arange(6.0).reshape(1, 1, 2, 3)
    p = pad_to_stride(x, 4)
    assert p.shape == (1, 1, 4, 4)
    assert p[0, 0].tolist() == [[0, 1, 2, 2], [3, 4, 5, 5], [3, 4, 5, 5], [3, 4, 5, 5]]
    assert pad_to_stride(x, 1) is x and pad_to_stride(None, 4) is None


def test_predict_chunk_bytes_matches_chunk():
    model = make_model()
    left, right = pair(1, 20, 28)
    bpp = model.head.bytes_per_point()
    assert model.chunk_size() == max(1, (64 * 2**20 // bpp) // 256 * 256)
    assert model.chunk_size(chunk_bytes=bpp * 100) == 100
    # bfloat16 activations take half the bytes: twice the points for the same budget
    assert model.chunk_size(chunk_bytes=bpp * 100, precision="bf16") == 200
    assert model.chunk_size(chunk=7) == 7
    a = model.predict(left, right, scale=2, chunk_bytes=bpp * 100, keys=["disparity"])
    b = model.predict(left, right, scale=2, chunk=100, keys=["disparity"])
    assert torch.equal(a["disparity"], b["disparity"])
    with pytest.raises(ValueError, match="not both"):
        model.predict(left, right, scale=1, chunk=5, chunk_bytes=100)


def test_predict_bfloat16_close_to_float32_and_float32_outputs():
    model = make_model()
    left, right = pair(1, 20, 28)
    ref = model.predict(left, right, scale=1.5)
    low = model.predict(left, right, scale=1.5, precision="bf16")
    assert set(low) == set(ref)
    for key in ref:
        assert low[key].dtype == torch.float32 and low[key].shape == ref[key].shape
    # bfloat16 rounding (8-bit mantissa) of a 16 px range, not another model: the modes move
    # by a few hundredths of a px, and they do move (the precision was applied)
    for key in ("mu1", "mu2"):
        diff = (low[key] - ref[key]).abs()
        assert 0 < float(diff.max()) < 0.25 and float(diff.mean()) < 0.05
    with pytest.raises(ValueError, match="unknown precision"):
        model.predict(left, right, scale=1, precision="half")
