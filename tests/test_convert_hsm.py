"""The official HSMNet + SMD head checkpoint through smdnets.engine.convert, against an
independent re-implementation of the official module tree.

``Official*`` below re-implement, module for module and with the official attribute names (so
their state dict has the official key set), the official SMD-Nets code
(github.com/fabiotosi92/SMD-Nets: ``lib/backbone/HSMNet/{hsm,submodule,utils}.py``,
``lib/model/{SMDHead,Regressor}.py``, ``lib/utils.py``), written from reading it, not from our
modules. The official code allocates its cost volume with ``torch.cuda.FloatTensor``; here it
follows the features' device and dtype, so the whole official forward runs in float64 on the CPU.
"""

from __future__ import annotations

import re
from collections import OrderedDict

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from official_harness import (
    OfficialRegressor,
    converted,
    interior_points,
    not_saturated,
    official_query,
    output_diff,
    randomized,
)
from torch import nn

from smdnets.engine.convert import main, official_to_smdnet
from smdnets.engine.official_arch import inspect_official, map_name

# ---------------------------------------------------------------------------------------------
# The official 2D U-Net (lib/backbone/HSMNet/utils.py).


class OfficialConvBN(nn.Module):  # conv2DBatchNorm
    def __init__(self, cin, cout, k, stride, padding):
        super().__init__()
        self.cb_unit = nn.Sequential(
            nn.Conv2d(cin, cout, k, stride=stride, padding=padding, bias=False),
            nn.BatchNorm2d(cout),
        )

    def forward(self, x):
        return self.cb_unit(x)


class OfficialConvBNReLU(nn.Module):  # conv2DBatchNormRelu (LeakyReLU 0.1)
    def __init__(self, cin, cout, k, stride, padding):
        super().__init__()
        self.cbr_unit = nn.Sequential(
            nn.Conv2d(cin, cout, k, stride=stride, padding=padding, bias=False),
            nn.BatchNorm2d(cout),
            nn.LeakyReLU(0.1),
        )

    def forward(self, x):
        return self.cbr_unit(x)


class OfficialResidual(nn.Module):  # residualBlock: no activation after the sum
    def __init__(self, cin, cout, stride, downsample):
        super().__init__()
        self.convbnrelu1 = OfficialConvBNReLU(cin, cout, 3, stride, 1)
        self.convbn2 = OfficialConvBN(cout, cout, 3, 1, 1)
        self.downsample = downsample

    def forward(self, x):
        out = self.convbn2(self.convbnrelu1(x))
        return out + (x if self.downsample is None else self.downsample(x))


class OfficialPyramidPooling(nn.Module):  # pyramidPooling(128, None, 'sum', 'icnet')
    def __init__(self, c):
        super().__init__()
        self.path_module_list = nn.ModuleList(OfficialConvBNReLU(c, c, 1, 1, 0) for _ in range(4))

    def forward(self, x):
        h, w = x.shape[2:]
        k = [(int(h / p), int(w / p)) for p in np.linspace(1, min(h, w) // 2, 4, dtype=int)][::-1]
        s = x
        for i, module in enumerate(self.path_module_list):
            out = module(F.avg_pool2d(x, k[i], stride=k[i], padding=0))
            s = s + 0.25 * F.interpolate(out, size=(h, w), mode="bilinear", align_corners=False)
        return F.relu(s / 2.0)


class OfficialUnet(nn.Module):
    def __init__(self):
        super().__init__()
        self.inplanes = 32
        self.convbnrelu1_1 = OfficialConvBNReLU(3, 16, 3, 2, 1)
        self.convbnrelu1_2 = OfficialConvBNReLU(16, 16, 3, 1, 1)
        self.convbnrelu1_3 = OfficialConvBNReLU(16, 32, 3, 1, 1)
        self.res_block3 = self._make_layer(64)
        self.res_block5 = self._make_layer(128)
        self.res_block6 = self._make_layer(128)
        self.res_block7 = self._make_layer(128)
        self.pyramid_pooling = OfficialPyramidPooling(128)
        self.upconv6 = nn.Sequential(
            nn.Upsample(scale_factor=2), OfficialConvBNReLU(128, 64, 3, 1, 1)
        )
        self.iconv5 = OfficialConvBNReLU(192, 128, 3, 1, 1)
        self.upconv5 = nn.Sequential(
            nn.Upsample(scale_factor=2), OfficialConvBNReLU(128, 64, 3, 1, 1)
        )
        self.iconv4 = OfficialConvBNReLU(192, 128, 3, 1, 1)
        self.upconv4 = nn.Sequential(
            nn.Upsample(scale_factor=2), OfficialConvBNReLU(128, 64, 3, 1, 1)
        )
        self.iconv3 = OfficialConvBNReLU(128, 64, 3, 1, 1)
        self.proj6 = OfficialConvBNReLU(128, 32, 1, 1, 0)
        self.proj5 = OfficialConvBNReLU(128, 16, 1, 1, 0)
        self.proj4 = OfficialConvBNReLU(128, 16, 1, 1, 0)
        self.proj3 = OfficialConvBNReLU(64, 16, 1, 1, 0)

    def _make_layer(self, planes):  # one residualBlock, stride 2, with a projection
        down = nn.Sequential(
            nn.Conv2d(self.inplanes, planes, 1, stride=2, bias=False), nn.BatchNorm2d(planes)
        )
        layer = nn.Sequential(OfficialResidual(self.inplanes, planes, 2, down))
        self.inplanes = planes
        return layer

    def forward(self, x):
        conv1 = self.convbnrelu1_3(self.convbnrelu1_2(self.convbnrelu1_1(x)))
        conv3 = self.res_block3(F.max_pool2d(conv1, 3, 2, 1))
        conv4 = self.res_block5(conv3)
        conv5 = self.res_block6(conv4)
        conv6 = self.pyramid_pooling(self.res_block7(conv5))
        conv5 = self.iconv5(torch.cat((conv5, self.upconv6(conv6)), dim=1))
        conv4 = self.iconv4(torch.cat((conv4, self.upconv5(conv5)), dim=1))
        conv3 = self.iconv3(torch.cat((conv3, self.upconv4(conv4)), dim=1))
        return (self.proj6(conv6), self.proj5(conv5), self.proj4(conv4), self.proj3(conv3),
                conv1, conv3, conv4, conv5)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The official 3D decoder (lib/backbone/HSMNet/submodule.py) and the simplified HSMNet (hsm.py).


def official_sep_conv3d(cin, cout, k, stride, pad, bias=False):  # sepConv3d
    conv = nn.Conv3d(cin, cout, k, padding=pad, stride=stride, bias=bias)
    return nn.Sequential(conv) if bias else nn.Sequential(conv, nn.BatchNorm3d(cout))


class OfficialProjFeat3d(nn.Module):  # projfeat3d: a 2D 1x1 conv over (d, h*w)
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.stride = stride
        self.conv1 = nn.Conv2d(cin, cout, (1, 1), padding=(0, 0), stride=stride[:2], bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x):
        b, c, d, h, w = x.size()
        x = self.bn(self.conv1(x.view(b, c, d, h * w)))
        return x.view(b, -1, d // self.stride[0], h, w)


class OfficialSepConv3dBlock(nn.Module):
    def __init__(self, cin, cout, stride=(1, 1, 1)):
        super().__init__()
        same = cin == cout and stride == (1, 1, 1)
        self.downsample = None if same else OfficialProjFeat3d(cin, cout, stride)
        self.conv1 = official_sep_conv3d(cin, cout, 3, stride, 1)
        self.conv2 = official_sep_conv3d(cout, cout, 3, (1, 1, 1), 1)

    def forward(self, x):
        out = F.relu(self.conv1(x))
        if self.downsample:
            x = self.downsample(x)
        return F.relu(x + self.conv2(out))


class OfficialDecoderBlock(nn.Module):
    def __init__(self, nconvs, cin, c, stride=(1, 1, 1), up=False, pool=False):
        super().__init__()
        strides = [stride] + [(1, 1, 1)] * (nconvs - 1)
        blocks = [OfficialSepConv3dBlock(cin, c, strides[0])]
        blocks += [OfficialSepConv3dBlock(c, c, strides[i]) for i in range(1, nconvs)]
        self.convs = nn.Sequential(*blocks)
        self.classify = nn.Sequential(
            official_sep_conv3d(c, c, 3, (1, 1, 1), 1),
            nn.ReLU(),
            official_sep_conv3d(c, 1, 3, (1, 1, 1), 1, bias=True),
        )
        self.up = False
        if up:
            self.up = nn.Sequential(
                nn.Upsample(scale_factor=(2, 2, 2), mode="trilinear"),
                official_sep_conv3d(c, c // 2, 3, (1, 1, 1), 1),
                nn.ReLU(),
            )
        self.pool = pool
        if pool:
            self.pool_convs = nn.ModuleList(
                official_sep_conv3d(c, c, 1, (1, 1, 1), 0) for _ in range(4)
            )

    def forward(self, fvl):  # only decoder3 runs (no pooling, no up): eval == train here
        assert not self.pool and not self.up
        fvl = self.convs(fvl)
        return fvl, self.classify(fvl).squeeze(1)


class OfficialDisparityRegression(nn.Module):  # its buffer is in the state dict
    def __init__(self, maxdisp, divisor):
        super().__init__()
        n = int(maxdisp / divisor)
        self.register_buffer("disp", torch.arange(n, dtype=torch.float32).reshape(1, n, 1, 1))


class OfficialHSMNet(nn.Module):
    def __init__(self, maxdisp):
        super().__init__()
        self.maxdisp = maxdisp
        self.feature_extraction = OfficialUnet()
        self.init_dim = 352 + maxdisp // 16
        self.decoder6 = OfficialDecoderBlock(6, 32, 32, up=True, pool=True)
        self.decoder5 = OfficialDecoderBlock(6, 32, 32, up=True, pool=True)
        self.decoder4 = OfficialDecoderBlock(6, 32, 32, up=True)
        self.decoder3 = OfficialDecoderBlock(5, 16, 32, stride=(2, 1, 1), up=False)
        self.disp_reg8 = OfficialDisparityRegression(maxdisp, 16)
        self.disp_reg16 = OfficialDisparityRegression(maxdisp, 16)
        self.disp_reg32 = OfficialDisparityRegression(maxdisp, 32)
        self.disp_reg64 = OfficialDisparityRegression(maxdisp, 64)

    @staticmethod
    def feature_vol(ref, target, maxdisp):
        width = ref.shape[-1]
        b, c, h, w = ref.shape
        cost = ref.new_zeros(b, c, maxdisp, h, w)
        for i in range(maxdisp):
            cost[:, :, i, :, i:] = torch.abs(ref[:, :, :, i:width] - target[:, :, :, : width - i])
        return cost.contiguous()

    def forward(self, left, right):
        n = left.shape[0]
        outs = self.feature_extraction(torch.cat([left, right], 0))
        conv1, enc = outs[3], outs[4:]
        feat3 = self.feature_vol(conv1[:n], conv1[n:], self.maxdisp // 8)
        _, cost3 = self.decoder3(feat3)
        return [cost3, *(e[:n] for e in enc)]


# ---------------------------------------------------------------------------------------------
# The official head (lib/model/SMDHead.py) on the official HSMNet.


class OfficialSMDHead(nn.Module):
    def __init__(self, maxdisp):
        super().__init__()
        self.maxdisp = maxdisp
        self.stereo_network = OfficialHSMNet(maxdisp)
        self.mlp = OfficialRegressor([self.stereo_network.init_dim, 1024, 512, 256, 128, 5])

    def query(self, feat_list, points, height, width):
        return official_query(self.mlp, feat_list, points, height, width)


# ---------------------------------------------------------------------------------------------

MAX_DISP = 64


@pytest.fixture(scope="module")
def official() -> OfficialSMDHead:
    model = randomized(OfficialSMDHead(MAX_DISP), seed=0)
    # Random weights on [0, 255] inputs give features up to ~700, which would saturate every
    # sigmoid of the head: scale the MLP's feature columns so that its outputs vary.
    with torch.no_grad():
        for i, f in enumerate(model.mlp.filters):
            f.weight[:, -model.stereo_network.init_dim :] /= 300.0 if i else 100.0
    return model


@pytest.fixture(scope="module")
def checkpoint(official) -> dict:
    """The official apps/train.py file layout."""
    return {"epoch": 9, "learning_rate": 1e-4, "state_dict": official.state_dict(),
            "optimizer": {}}  # fmt: skip


def test_layout_is_read_as_hsmnet(official, checkpoint):
    arch = inspect_official(checkpoint)
    assert (arch.backbone, arch.max_disp, arch.output, arch.in_dim) == ("hsm", 64, "bimodal", 356)
    assert arch.hidden == (1024, 512, 256, 128) and arch.backbone_name == "hsm-official"
    sd = checkpoint["state_dict"]
    dropped = [k for k in sd if map_name(k, "hsm")[1] == "drop"]
    # Exactly what the official forward never uses: the decoders at 1/64 .. 1/16, the unet's
    # projections at those scales and the regressions' buffers.
    net = official.stereo_network
    unused = [net.decoder6, net.decoder5, net.decoder4, net.feature_extraction.proj6,
              net.feature_extraction.proj5, net.feature_extraction.proj4, net.disp_reg8,
              net.disp_reg16, net.disp_reg32, net.disp_reg64]  # fmt: skip
    assert len(dropped) == sum(len(m.state_dict()) for m in unused) == 328
    assert not [k for k in dropped if re.search(r"decoder3|proj3|convbnrelu|iconv", k)]
    conv = official_to_smdnet(checkpoint)
    assert len(conv) == len(sd) - len(dropped)  # the rest: each tensor used exactly once
    # projfeat3d's 2D 1x1 kernel becomes a 1x1x1 3D one, the first conv takes RGB [0, 1].
    w2d = sd["stereo_network.decoder3.convs.0.downsample.conv1.weight"]
    assert torch.equal(conv["backbone.decoder3.convs.0.short.0.weight"], w2d[..., None])
    w = sd["stereo_network.feature_extraction.convbnrelu1_1.cbr_unit.0.weight"]
    assert torch.equal(conv["backbone.feature_extraction.stem.0.0.weight"], 255 * w[:, [2, 1, 0]])


def test_features_and_outputs_match_the_official_forward(official, checkpoint):
    ours = converted(checkpoint)
    g = torch.Generator().manual_seed(1)
    b, h, w = 2, 256, 320  # the 1/64 map is 4 x 5: the 2D pyramid pooling has two window sizes
    left = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    right = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    # Interior points: the two paddings differ within half a cell of the edge of the coarsest
    # (1/32) map, i.e. 16 px.
    p, coords = interior_points(b, h, w, 300, 16, g)
    with torch.no_grad():
        ref_feats = official.stereo_network(255 * left[:, [2, 1, 0]], 255 * right[:, [2, 1, 0]])
        feats = ours.backbone(left, right).features
        ref = official.query(ref_feats, p, h, w)
        params = ours(left, right, coords)
    assert [tuple(f.shape) for f in feats] == [tuple(f.shape) for f in ref_feats] == [
        (b, 4, 32, 40), (b, 32, 128, 160), (b, 64, 32, 40), (b, 128, 16, 20), (b, 128, 8, 10)
    ]  # fmt: skip
    feat_diff = max(float((f - r).abs().max()) for f, r in zip(feats, ref_feats, strict=True))
    scale = max(float(r.abs().max()) for r in ref_feats)
    out_diff = output_diff(params, ref, MAX_DISP)
    print(f"HSMNet: max |features diff| {feat_diff:.3g} (max |feature| {scale:.3g}), "
          f"max |output diff| {out_diff:.3g} px")  # fmt: skip
    # Not a degenerate comparison: large features, most outputs off the sigmoid's saturation.
    assert scale > 1.0 and not_saturated(ref)
    assert feat_diff < 1e-10 and out_diff < 1e-10


def test_errors_name_the_offending_parameter(checkpoint):
    sd = OrderedDict(checkpoint["state_dict"])
    bad = OrderedDict(sd)
    bad["stereo_network.decoder3.convs.1.conv1.0.weight"] = torch.zeros(32, 16, 3, 3, 3)
    with pytest.raises(ValueError, match=r"'stereo_network\.decoder3\.convs\.1\.conv1\.0\.weight'"
                       r".*\(32, 16, 3, 3, 3\)"):  # fmt: skip
        official_to_smdnet(bad)
    extra = OrderedDict(sd)
    extra["stereo_network.feature_extraction.iconv2.cbr_unit.0.weight"] = torch.zeros(3)
    with pytest.raises(ValueError, match=r"'stereo_network\.feature_extraction\.iconv2\.cbr_unit"
                       r"\.0\.weight'.*no counterpart.*HSMNet"):  # fmt: skip
        official_to_smdnet(extra)
    extra = OrderedDict(sd)
    extra["stereo_network.decoder3.convs.5.conv1.0.weight"] = torch.zeros(32, 32, 3, 3, 3)
    name = r"decoder3\.convs\.5\.conv1\.0\.weight"
    with pytest.raises(ValueError, match=rf"'stereo_network\.{name}' maps to 'backbone\.{name}'"):
        official_to_smdnet(extra)
    missing = OrderedDict((k, v) for k, v in sd.items() if ".iconv4." not in k)
    with pytest.raises(ValueError, match=r"'backbone\.feature_extraction\.fuse16\.0\.weight' has "
                       r"no official counterpart"):  # fmt: skip
        official_to_smdnet(missing)
    with pytest.raises(ValueError, match=r"max_disp=128.*352 \+ maxdisp // 16.*maxdisp 64"):
        official_to_smdnet(sd, max_disp=128)
    # The decoders the official forward never runs may be absent: nothing depends on them.
    lean = OrderedDict((k, v) for k, v in sd.items() if map_name(k, "hsm")[1] != "drop")
    full = official_to_smdnet(sd)
    assert all(torch.equal(v, full[k]) for k, v in official_to_smdnet(lean).items())


@pytest.mark.slow  # writes a checkpoint and builds the model twice
def test_cli_writes_an_hsm_official_checkpoint(tmp_path, checkpoint, capsys):
    src = tmp_path / "hsm_official.pth"
    state = OrderedDict((k, v.float()) for k, v in checkpoint["state_dict"].items())
    torch.save({**checkpoint, "state_dict": state}, src)
    out = tmp_path / "converted.pt"
    from smdnets.cli import main as smdnets_main

    assert smdnets_main(["convert", str(src), str(out)]) == 0  # = smdnets convert SRC OUT
    assert "HSMNet (official SMD-Nets variant) + bimodal head" in capsys.readouterr().out
    from smdnets.engine.predict import load_model_from_checkpoint

    loaded, config = load_model_from_checkpoint(out)
    m = config.model
    assert (m.backbone, m.output, m.max_disp, m.scale_map) == ("hsm-official", "bimodal", 64,
                                                                "clamp")  # fmt: skip
    conv = official_to_smdnet(state)
    assert all(torch.equal(v, conv[k]) for k, v in loaded.state_dict().items())
    assert main([str(tmp_path / "nope.pth"), str(out)]) == 2
    with pytest.raises(SystemExit):
        smdnets_main(["convert", "--help"])
    assert capsys.readouterr().out.startswith("usage: smdnets convert")
