"""The official PSMNet + SMD head checkpoint through smdnets.engine.convert, against an
independent re-implementation of the official module tree (float64 forward).

``Official*`` below re-implement, module for module with the official attribute names, the
official SMD-Nets code (github.com/fabiotosi92/SMD-Nets: ``lib/backbone/PSMNet/
{stackhourglass,submodule}.py``, ``lib/model/{SMDHead,Regressor}.py``, ``lib/utils.py``), written
from reading it, not from our modules. The official code allocates its cost volume on CUDA; here
it follows the features' device and dtype. The KITTI fine-tuned release has the same architecture
(only other weights), so this test covers both PSMNet checkpoints.
"""

from __future__ import annotations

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


def official_convbn(cin, cout, k, stride, pad, dilation):  # submodule.convbn
    padding = dilation if dilation > 1 else pad
    conv = nn.Conv2d(cin, cout, k, stride=stride, padding=padding, dilation=dilation, bias=False)
    return nn.Sequential(conv, nn.BatchNorm2d(cout))


def official_convbn_3d(cin, cout, k, stride, pad):  # submodule.convbn_3d
    conv = nn.Conv3d(cin, cout, k, padding=pad, stride=stride, bias=False)
    return nn.Sequential(conv, nn.BatchNorm3d(cout))


class OfficialBasicBlock(nn.Module):  # no activation after the sum
    def __init__(self, cin, planes, stride, downsample, pad, dilation):
        super().__init__()
        self.conv1 = nn.Sequential(
            official_convbn(cin, planes, 3, stride, pad, dilation), nn.ReLU()
        )
        self.conv2 = official_convbn(planes, planes, 3, 1, pad, dilation)
        self.downsample = downsample

    def forward(self, x):
        out = self.conv2(self.conv1(x))
        return out + (x if self.downsample is None else self.downsample(x))


class OfficialFeatureExtraction(nn.Module):
    def __init__(self):
        super().__init__()
        self.inplanes = 32
        self.firstconv = nn.Sequential(
            official_convbn(3, 32, 3, 2, 1, 1), nn.ReLU(),
            official_convbn(32, 32, 3, 1, 1, 1), nn.ReLU(),
            official_convbn(32, 32, 3, 1, 1, 1), nn.ReLU(),
        )  # fmt: skip
        self.layer1 = self._make_layer(32, 3, 1, 1, 1)
        self.layer2 = self._make_layer(64, 16, 2, 1, 1)
        self.layer3 = self._make_layer(128, 3, 1, 1, 1)
        self.layer4 = self._make_layer(128, 3, 1, 1, 2)
        for k, size in enumerate((64, 32, 16, 8), start=1):
            branch = nn.Sequential(
                nn.AvgPool2d((size, size), stride=(size, size)),
                official_convbn(128, 32, 1, 1, 0, 1),
                nn.ReLU(),
            )
            self.add_module(f"branch{k}", branch)
        self.lastconv = nn.Sequential(
            official_convbn(320, 128, 3, 1, 1, 1), nn.ReLU(), nn.Conv2d(128, 32, 1, bias=False)
        )

    def _make_layer(self, planes, blocks, stride, pad, dilation):
        down = None
        if stride != 1 or self.inplanes != planes:
            down = nn.Sequential(
                nn.Conv2d(self.inplanes, planes, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes),
            )
        layers = [OfficialBasicBlock(self.inplanes, planes, stride, down, pad, dilation)]
        self.inplanes = planes
        layers += [OfficialBasicBlock(planes, planes, 1, None, pad, dilation)
                   for _ in range(1, blocks)]  # fmt: skip
        return nn.Sequential(*layers)

    def forward(self, x):
        raw = self.layer2(self.layer1(self.firstconv(x)))
        skip = self.layer4(self.layer3(raw))
        size = skip.shape[2:]
        up = [F.interpolate(getattr(self, f"branch{k}")(skip), size, mode="bilinear",
                            align_corners=False) for k in (4, 3, 2, 1)]  # fmt: skip
        return self.lastconv(torch.cat((raw, skip, *up), 1))


class OfficialHourglass(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv1 = nn.Sequential(official_convbn_3d(c, 2 * c, 3, 2, 1), nn.ReLU())
        self.conv2 = official_convbn_3d(2 * c, 2 * c, 3, 1, 1)
        self.conv3 = nn.Sequential(official_convbn_3d(2 * c, 2 * c, 3, 2, 1), nn.ReLU())
        self.conv4 = nn.Sequential(official_convbn_3d(2 * c, 2 * c, 3, 1, 1), nn.ReLU())
        self.conv5 = nn.Sequential(
            nn.ConvTranspose3d(2 * c, 2 * c, 3, padding=1, output_padding=1, stride=2, bias=False),
            nn.BatchNorm3d(2 * c),
        )
        self.conv6 = nn.Sequential(
            nn.ConvTranspose3d(2 * c, c, 3, padding=1, output_padding=1, stride=2, bias=False),
            nn.BatchNorm3d(c),
        )

    def forward(self, x, presqu, postsqu):
        out = self.conv1(x)
        pre = self.conv2(out)
        pre = F.relu(pre + postsqu) if postsqu is not None else F.relu(pre)
        out = self.conv4(self.conv3(pre))
        post = F.relu(self.conv5(out) + (presqu if presqu is not None else pre))
        return self.conv6(post), pre, post


class OfficialPSMNet(nn.Module):
    def __init__(self, maxdisp):
        super().__init__()
        self.maxdisp = maxdisp
        self.init_dim = 32 + maxdisp // 4
        self.feature_extraction = OfficialFeatureExtraction()
        self.dres0 = nn.Sequential(official_convbn_3d(64, 32, 3, 1, 1), nn.ReLU(),
                                   official_convbn_3d(32, 32, 3, 1, 1), nn.ReLU())  # fmt: skip
        self.dres1 = nn.Sequential(official_convbn_3d(32, 32, 3, 1, 1), nn.ReLU(),
                                   official_convbn_3d(32, 32, 3, 1, 1))  # fmt: skip
        self.dres2, self.dres3, self.dres4 = (OfficialHourglass(32) for _ in range(3))
        for k in (1, 2, 3):
            classif = nn.Sequential(official_convbn_3d(32, 32, 3, 1, 1), nn.ReLU(),
                                    nn.Conv3d(32, 1, 3, padding=1, bias=False))  # fmt: skip
            self.add_module(f"classif{k}", classif)

    def forward(self, left, right):
        ref, target = self.feature_extraction(left), self.feature_extraction(right)
        b, c, h, w = ref.shape
        cost = ref.new_zeros(b, 2 * c, self.maxdisp // 4, h, w)
        for i in range(self.maxdisp // 4):
            cost[:, :c, i, :, i:] = ref[:, :, :, i:]
            cost[:, c:, i, :, i:] = target[:, :, :, : w - i]
        cost0 = self.dres0(cost)
        cost0 = self.dres1(cost0) + cost0
        out1, pre1, post1 = self.dres2(cost0, None, None)
        out1 = out1 + cost0
        out2, _, post2 = self.dres3(out1, pre1, post1)
        out2 = out2 + cost0
        out3, _, _ = self.dres4(out2, pre1, post2)
        out3 = out3 + cost0
        cost1 = self.classif1(out1)
        cost2 = self.classif2(out2) + cost1
        cost3 = self.classif3(out3) + cost2
        return [cost3.squeeze(1), ref]


class OfficialSMDHead(nn.Module):
    def __init__(self, maxdisp):
        super().__init__()
        self.stereo_network = OfficialPSMNet(maxdisp)
        self.mlp = OfficialRegressor([self.stereo_network.init_dim, 1024, 512, 256, 128, 5])

    def query(self, feat_list, points, height, width):
        return official_query(self.mlp, feat_list, points, height, width)


MAX_DISP = 16  # 4 levels at 1/4: the smallest range the hourglasses (two halvings) take


@pytest.mark.slow  # two float64 PSMNet forwards at 256 x 512 (~1 min on 2 shared cores)
def test_features_and_outputs_match_the_official_forward():
    official = randomized(OfficialSMDHead(MAX_DISP), seed=0)
    g = torch.Generator().manual_seed(1)
    # 1/4 map 64 x 128: the official 64-cell SPP window fits with 2 cells (ours: the same).
    b, h, w = 1, 256, 512
    left = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    right = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    # Interior points: the two paddings differ within 2 px of the edge.
    p, coords = interior_points(b, h, w, 300, 2, g)
    with torch.no_grad():
        ref_feats = official.stereo_network(255 * left[:, [2, 1, 0]], 255 * right[:, [2, 1, 0]])
        # Random PSMNet weights on [0, 255] inputs give features in the thousands, which would
        # saturate every sigmoid: scale the MLP's feature columns so the outputs vary.
        scale = max(float(r.abs().max()) for r in ref_feats)
        for i, f in enumerate(official.mlp.filters):
            f.weight[:, -official.stereo_network.init_dim :] /= scale
            if i == 0:
                f.weight *= 3.0
        ref = official.query(ref_feats, p, h, w)
    checkpoint = {"epoch": 3, "learning_rate": 1e-3, "state_dict": official.state_dict(),
                  "optimizer": {}}  # fmt: skip
    ours = converted(checkpoint)
    with torch.no_grad():
        feats = ours.backbone(left, right).features
        params = ours(left, right, coords)
    assert [tuple(f.shape) for f in feats] == [tuple(f.shape) for f in ref_feats] == [
        (b, 4, 64, 128), (b, 32, 64, 128)
    ]  # fmt: skip
    feat_diff = max(float((f - r).abs().max()) for f, r in zip(feats, ref_feats, strict=True))
    out_diff = output_diff(params, ref, MAX_DISP)
    print(f"PSMNet: max |features diff| {feat_diff:.3g} (max |feature| {scale:.3g}), "
          f"max |output diff| {out_diff:.3g} px")  # fmt: skip
    # Not a degenerate comparison: large features, most outputs off the sigmoid's saturation.
    assert scale > 1.0 and not_saturated(ref)
    # Relative for the features: random PSMNet weights on [0, 255] inputs reach ~1e4, where
    # float64 rounding over ~60 layers in another summation order is ~1e-13 relative.
    assert feat_diff < 1e-12 * scale and out_diff < 1e-10
