"""Tests of the official-checkpoint converter (smdnets.engine.convert).

The official layout below is written from the official code (github.com/fabiotosi92/SMD-Nets:
lib/backbone/PSMNet/submodule.py + stackhourglass.py, lib/model/Regressor.py, SMDHead.py), NOT
from our modules, so the tests check our mapping against an independent description.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections import OrderedDict

import pytest
import torch
import torch.nn.functional as F

from smdnets import mixture
from smdnets.engine.convert import load_official_checkpoint, main, official_to_smdnet
from smdnets.engine.official_arch import inspect_official, map_name

# ---------------------------------------------------------------------------------------------
# The official layout: (name, shape) in registration order.


def _bn(prefix: str, c: int) -> list:
    return [(f"{prefix}.{k}", (c,)) for k in ("weight", "bias", "running_mean", "running_var")] + [
        (f"{prefix}.num_batches_tracked", ())
    ]


def _convbn(prefix: str, cin: int, cout: int, k: int) -> list:  # submodule.convbn
    return [(f"{prefix}.0.weight", (cout, cin, k, k)), *_bn(f"{prefix}.1", cout)]


def _convbn3d(prefix: str, cin: int, cout: int) -> list:  # submodule.convbn_3d, kernel 3
    return [(f"{prefix}.0.weight", (cout, cin, 3, 3, 3)), *_bn(f"{prefix}.1", cout)]


def _feature_extraction(p: str) -> list:
    t = _convbn(f"{p}.firstconv.0", 3, 32, 3)
    t += _convbn(f"{p}.firstconv.2", 32, 32, 3) + _convbn(f"{p}.firstconv.4", 32, 32, 3)
    inplanes = 32
    for li, (planes, blocks, stride) in enumerate(
        ((32, 3, 1), (64, 16, 2), (128, 3, 1), (128, 3, 1))
    ):
        for b in range(blocks):
            q = f"{p}.layer{li + 1}.{b}"
            cin = inplanes if b == 0 else planes
            t += _convbn(f"{q}.conv1.0", cin, planes, 3) + _convbn(f"{q}.conv2", planes, planes, 3)
            if b == 0 and (stride != 1 or inplanes != planes):
                t += [(f"{q}.downsample.0.weight", (planes, inplanes, 1, 1))]
                t += _bn(f"{q}.downsample.1", planes)
        inplanes = planes
    for k in range(1, 5):  # Sequential(AvgPool2d, convbn, ReLU)
        t += _convbn(f"{p}.branch{k}.1", 128, 32, 1)
    t += _convbn(f"{p}.lastconv.0", 320, 128, 3) + [(f"{p}.lastconv.2.weight", (32, 128, 1, 1))]
    return t


def _hourglass(p: str, c: int = 32) -> list:
    t = _convbn3d(f"{p}.conv1.0", c, 2 * c) + _convbn3d(f"{p}.conv2", 2 * c, 2 * c)
    t += _convbn3d(f"{p}.conv3.0", 2 * c, 2 * c) + _convbn3d(f"{p}.conv4.0", 2 * c, 2 * c)
    # ConvTranspose3d weights are (in, out, k, k, k).
    t += [(f"{p}.conv5.0.weight", (2 * c, 2 * c, 3, 3, 3)), *_bn(f"{p}.conv5.1", 2 * c)]
    t += [(f"{p}.conv6.0.weight", (2 * c, c, 3, 3, 3)), *_bn(f"{p}.conv6.1", c)]
    return t


def official_layout(max_disp: int = 256, out_dim: int = 5, residual: bool = True) -> list:
    """(name, shape) of the official SMDHead(opt) state dict with the PSMNet backbone."""
    p = "stereo_network"
    t = _feature_extraction(f"{p}.feature_extraction")
    t += _convbn3d(f"{p}.dres0.0", 64, 32) + _convbn3d(f"{p}.dres0.2", 32, 32)
    t += _convbn3d(f"{p}.dres1.0", 32, 32) + _convbn3d(f"{p}.dres1.2", 32, 32)
    for k in (2, 3, 4):
        t += _hourglass(f"{p}.dres{k}")
    for k in (1, 2, 3):
        t += _convbn3d(f"{p}.classif{k}.0", 32, 32) + [
            (f"{p}.classif{k}.2.weight", (1, 32, 3, 3, 3))
        ]
    init_dim = 32 + max_disp // 4
    fc = [init_dim, 1024, 512, 256, 128, out_dim]
    for lay in range(len(fc) - 1):
        cin = fc[lay] + (fc[0] if lay and residual else 0)
        t += [
            (f"mlp.conv{lay}.weight", (fc[lay + 1], cin, 1)),
            (f"mlp.conv{lay}.bias", (fc[lay + 1],)),
        ]
    return t


def official_state(max_disp: int = 256, out_dim: int = 5, seed: int = 0, **kw) -> OrderedDict:
    """Random tensors in the official layout (distinct per tensor; BN variances positive)."""
    g = torch.Generator().manual_seed(seed)
    sd = OrderedDict()
    for i, (name, shape) in enumerate(official_layout(max_disp, out_dim, **kw)):
        if name.endswith("num_batches_tracked"):
            sd[name] = torch.tensor(1000 + i, dtype=torch.long)
        elif name.endswith("running_var") or name.endswith(".1.weight") and len(shape) == 1:
            sd[name] = 0.5 + torch.rand(shape, generator=g)
        else:
            fan_in = math.prod(shape[1:]) if len(shape) > 1 else 1
            sd[name] = torch.randn(shape, generator=g) / math.sqrt(fan_in)
    return sd


@pytest.fixture(scope="module")
def sd256() -> OrderedDict:
    return official_state(256)


# ---------------------------------------------------------------------------------------------


def converted_model(sd, **kw):
    """Our model built like load_official_checkpoint, ``sd`` converted and loaded strictly."""
    from smdnets.engine.convert import _build
    from smdnets.engine.official_arch import resolve_arch

    arch = resolve_arch(inspect_official(sd), kw.get("max_disp"), kw.get("output"))
    state = official_to_smdnet(sd, **kw)
    model = _build(arch)
    model.load_state_dict(state, strict=True)
    return model, state


def test_layout_has_official_counts(sd256):
    # 5,224,768 PSMNet parameters (stackhourglass) + the head; BN running stats are buffers.
    psm = sum(
        v.numel()
        for k, v in sd256.items()
        if k.startswith("stereo_network") and not k.split(".")[-1].startswith(("running", "num"))
    )
    assert psm == 5_224_768
    arch = inspect_official(sd256)
    assert (arch.max_disp, arch.output, arch.hidden, arch.in_dim) == (
        256, "bimodal", (1024, 512, 256, 128), 96,
    )  # fmt: skip


def test_every_official_tensor_used_exactly_once(sd256):
    model, conv = converted_model(sd256, input_format="bgr255")  # no value transform
    assert list(conv) == list(model.state_dict())  # strict load already passed
    assert len(conv) == len(sd256)

    # Fingerprint by values (independent of the name map): a bijection official <-> ours.
    def key(t):
        t = t.double().flatten()
        return (t.numel(), round(float(t.sum()), 6), round(float((t * t).sum()), 6))

    official = {key(v): k for k, v in sd256.items()}
    assert len(official) == len(sd256)
    used = [official[key(v)] for v in conv.values()]
    assert sorted(used) == sorted(sd256)


def test_values_land_at_the_expected_places(sd256):
    model, conv = converted_model(sd256)
    w = sd256["stereo_network.feature_extraction.firstconv.0.0.weight"]
    ours = conv["backbone.feature_extraction.firstconv.0.0.weight"]
    torch.testing.assert_close(ours, 255.0 * w[:, [2, 1, 0]])
    # The fold is exact: our RGB [0, 1] input gives the official BGR [0, 255] activations.
    x = torch.rand(1, 3, 9, 11, dtype=torch.float64)
    ref = F.conv2d(255.0 * x[:, [2, 1, 0]], w.double(), stride=2, padding=1)
    out = F.conv2d(x, ours.double(), stride=2, padding=1)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-4)  # float32 rounding of 255 W
    raw = official_to_smdnet(sd256, input_format="bgr255")
    assert torch.equal(raw["backbone.feature_extraction.firstconv.0.0.weight"], w)

    assert torch.equal(conv["head.layers.4.bias"], sd256["mlp.conv4.bias"])
    assert torch.equal(conv["head.layers.2.weight"], sd256["mlp.conv2.weight"][..., 0])
    assert torch.equal(
        conv["backbone.dres4.conv5.0.weight"], sd256["stereo_network.dres4.conv5.0.weight"]
    )
    # SPP: official branch1 is the 64-cell window, branch4 the 8-cell one.
    fe = model.backbone.feature_extraction
    assert [b.size for b in fe.branches] == [64, 32, 16, 8]
    for k in range(1, 5):
        src = sd256[f"stereo_network.feature_extraction.branch{k}.1.1.running_mean"]
        assert torch.equal(fe.branches[k - 1].conv[0][1].running_mean, src)
    assert map_name("stereo_network.feature_extraction.branch3.1.0.weight") == (
        "backbone.feature_extraction.branches.2.conv.0.0.weight", "copy",
    )  # fmt: skip


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def test_head_output_order_and_official_semantics():
    md = 256
    sd = official_state(md)
    probs = [0.1, 0.6, 0.001, 0.3, 0.8]  # mu0, mu1, sigma0 (below eps: clamped), sigma1, pi0
    sd["mlp.conv4.weight"].zero_()
    sd["mlp.conv4.bias"].copy_(torch.tensor([_logit(p) for p in probs]))
    model, _ = converted_model(sd)
    params = model.head(torch.randn(2, 7, 32 + md // 4))
    assert params.kind == "bimodal"
    expect = dict(mu1=0.1 * md, mu2=0.6 * md, b1=0.01 * md, b2=0.3 * md, pi=0.8)
    for field, value in expect.items():
        torch.testing.assert_close(getattr(params, field), torch.full((2, 7), value))
    # Official estimate: pi0 / sigma0 > pi1 / sigma1 -> mu0 (the "peak" rule).
    torch.testing.assert_close(mixture.mode(params, rule="peak"), torch.full((2, 7), 0.1 * md))


def _official_head(sd: dict, feat: torch.Tensor, max_disp: int, kind: str) -> list:
    """The official Regressor + SMDHead.query math, written from the paper/code description.

    feat: (B, D, N) (official layout). Returns official outputs rescaled to input px.
    """
    n = sum(1 for k in sd if k.startswith("mlp.conv") and k.endswith(".weight"))
    y = feat
    for i in range(n):
        w, b = sd[f"mlp.conv{i}.weight"], sd[f"mlp.conv{i}.bias"]
        y = F.conv1d(y if i == 0 else torch.cat([y, feat], 1), w, b)
        if i != n - 1:
            y = torch.sin(y)
    s = torch.sigmoid(y)
    if kind == "unimodal":
        return [s[:, 0] * max_disp, s[:, 1] * max_disp]
    sig = s[:, 2:4].clamp(1e-2, 1.0)
    return [s[:, 0] * max_disp, s[:, 1] * max_disp, sig[:, 0] * max_disp, sig[:, 1] * max_disp,
            s[:, 4]]  # fmt: skip


@pytest.mark.parametrize("kind,out_dim", [("bimodal", 5), ("unimodal", 2)])
def test_head_matches_official_math(kind, out_dim):
    md = 64
    sd = official_state(md, out_dim, seed=3)
    model, _ = converted_model(sd, output=kind)
    assert model.head.output == kind
    feat = torch.randn(2, 32 + md // 4, 50)
    ref = _official_head(sd, feat, md, kind)
    params = model.head(feat.transpose(1, 2))
    fields = ("mu1", "mu2", "b1", "b2", "pi") if kind == "bimodal" else ("mu1", "b1")
    for field, r in zip(fields, ref, strict=True):
        torch.testing.assert_close(getattr(params, field), r, rtol=1e-5, atol=1e-5)


@pytest.mark.slow  # a full PSMNet forward (~10-30 s on 2 shared cores)
def test_full_model_feature_order_and_forward():
    # Head input order: official cat([cost3 (max_disp/4 channels), left features (32)]).
    md = 64
    sd = official_state(md, seed=5)
    model = converted_model(sd)[0].eval()
    g = torch.Generator().manual_seed(0)
    left, right = torch.rand(1, 3, 64, 128, generator=g), torch.rand(1, 3, 64, 128, generator=g)
    coords = torch.rand(1, 40, 2, generator=g) * torch.tensor([128.0, 64.0])
    with torch.no_grad():
        feats = model.backbone(left, right).features
        assert [f.shape[1] for f in feats] == [md // 4, 32]
        from smdnets.query import sample_features

        point = sample_features(feats, coords, (64, 128))
        ref = _official_head(sd, point.transpose(1, 2), md, "bimodal")
        params = model(left, right, coords)
    for field, r in zip(("mu1", "mu2", "b1", "b2", "pi"), ref, strict=True):
        torch.testing.assert_close(getattr(params, field), r, rtol=1e-4, atol=1e-4)


def test_module_prefix_and_checkpoint_wrapper(sd256):
    ref = official_to_smdnet(sd256)
    wrapped = {"epoch": 3, "state_dict": OrderedDict((f"module.{k}", v) for k, v in sd256.items())}
    got = official_to_smdnet(wrapped)
    assert list(got) == list(ref)
    assert all(torch.equal(got[k], ref[k]) for k in ref)
    inner = OrderedDict(
        (k.replace("stereo_network.", "stereo_network.module."), v) for k, v in sd256.items()
    )
    assert list(official_to_smdnet(inner)) == list(ref)


def test_shape_mismatch_names_the_parameter(sd256):
    bad = OrderedDict(sd256)
    bad["stereo_network.dres1.0.0.weight"] = torch.zeros(32, 32, 3, 3, 1)
    with pytest.raises(
        ValueError, match=r"'stereo_network\.dres1\.0\.0\.weight'.*\(32, 32, 3, 3, 1\)"
    ):
        official_to_smdnet(bad)
    with pytest.raises(ValueError, match=r"max_disp=192.*mlp\.conv0\.weight.*maxdisp 256"):
        official_to_smdnet(sd256, max_disp=192)
    with pytest.raises(ValueError, match=r"output='unimodal'.*mlp\.conv4\.weight"):
        official_to_smdnet(sd256, output="unimodal")


def test_unmappable_checkpoints_are_refused(sd256):
    extra = OrderedDict(sd256)
    extra["stereo_network.extra_layer.weight"] = torch.zeros(3)
    with pytest.raises(ValueError, match=r"'stereo_network\.extra_layer\.weight'.*does not have"):
        official_to_smdnet(extra)
    missing = OrderedDict((k, v) for k, v in sd256.items() if "classif2.2" not in k)
    with pytest.raises(ValueError, match=r"backbone\.classif2\.2\.weight"):
        official_to_smdnet(missing)
    with pytest.raises(ValueError, match="no_residual"):
        official_to_smdnet(official_state(64, residual=False))
    hsm = OrderedDict((k, v) for k, v in sd256.items() if "dres" not in k)
    with pytest.raises(ValueError, match="HSMNet"):
        official_to_smdnet(hsm)
    with pytest.raises(ValueError, match="no SMD head"):
        official_to_smdnet({k: v for k, v in sd256.items() if not k.startswith("mlp")})
    old = OrderedDict((k, v) for k, v in sd256.items() if not k.endswith("num_batches_tracked"))
    conv = official_to_smdnet(old)  # pre-0.4.1 checkpoints: filled with 0
    assert int(conv["backbone.dres0.0.1.num_batches_tracked"]) == 0


@pytest.mark.slow  # writes two ~30 MB checkpoints
def test_load_official_checkpoint_and_cli(tmp_path, sd256):
    src = tmp_path / "net_latest"
    torch.save({"epoch": 7, "learning_rate": 1e-4, "state_dict": sd256, "optimizer": {}}, src)
    model = load_official_checkpoint(src)
    assert not model.training and model.head.scale_map == "clamp"
    assert torch.equal(model.head.layers[0].bias, sd256["mlp.conv0.bias"])
    with pytest.raises(FileNotFoundError):
        load_official_checkpoint(tmp_path / "nope.pth")

    out = tmp_path / "converted.pt"
    assert main([str(src), str(out)]) == 0
    from smdnets.engine.predict import load_model_from_checkpoint

    loaded, config = load_model_from_checkpoint(out)
    assert (config.model.backbone, config.model.output, config.model.max_disp) == (
        "psm", "bimodal", 256,
    )  # fmt: skip
    ref = model.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in loaded.state_dict().items())
    assert main([str(tmp_path / "nope.pth"), str(out)]) == 2


@pytest.mark.slow
def test_cli_module_entry(tmp_path):
    src = tmp_path / "official.pth"
    torch.save({"state_dict": official_state(64, 2)}, src)
    out = tmp_path / "out.pt"
    res = subprocess.run(
        [sys.executable, "-m", "smdnets.engine.convert", str(src), str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "unimodal" in res.stdout and out.is_file()
