"""The official SMD-Nets checkpoints' layout: the name-mapping tables onto our SMDNet (PSMNet
and HSMNet backbones) and the architecture read from an official state dict (shapes only).

Used by :mod:`smdnets.engine.convert` (its module docstring describes both mappings).
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from torch import Tensor

__all__ = [
    "FIRST_CONV",
    "HSM_FIRST_CONV",
    "HSM_RULES",
    "INPUT_FORMATS",
    "RULES",
    "OfficialArch",
    "Rule",
    "inspect_official",
    "map_name",
    "resolve_arch",
    "unwrap_state",
]

#: Official ``output_representation`` -> number of MLP outputs, and our name for it.
_OUT_BY_DIM = {1: "disparity", 2: "unimodal", 5: "bimodal"}
_OFFICIAL_OUT_NAME = {"disparity": "standard", "unimodal": "unimodal", "bimodal": "bimodal"}
#: Channels of the official left features (``feature_extraction.lastconv``): init_dim = 32 + D/4.
_FEATURE_CHANNELS = 32
#: HSMNet: stem (32) + iconv3 (64) + iconv4 (128) + iconv5 (128) maps; init_dim = 352 + D/16.
_HSM_FEATURE_CHANNELS = 352
#: Input px per cost-volume channel of the head input: PSMNet D/4 levels, HSMNet D/16 bins.
_DISP_PER_CHANNEL = {"psm": 4, "hsm": 16}
FIRST_CONV = "stereo_network.feature_extraction.firstconv.0.0.weight"
HSM_FIRST_CONV = "stereo_network.feature_extraction.convbnrelu1_1.cbr_unit.0.weight"
INPUT_FORMATS = ("rgb01", "bgr255")
#: Unimodal: the official sigma = sigmoid has no floor; ours must be positive.
_UNIMODAL_FLOOR = 1e-6


@dataclass(frozen=True)
class Rule:
    """One row of the name-mapping table: ``re.fullmatch(pattern)`` -> ``target`` (re.sub)."""

    pattern: str
    target: str | Callable[[re.Match], str]
    transform: str  # "copy", "fold_input", "squeeze_kernel", "unsqueeze_kernel" or "drop"
    note: str


#: The mapping table (see the module docstring), first match wins.
RULES: tuple[Rule, ...] = (
    Rule(
        re.escape(FIRST_CONV),
        "backbone.feature_extraction.firstconv.0.0.weight",
        "fold_input",
        "first conv: official BGR [0, 255] input folded into the weights (rgb01)",
    ),
    Rule(
        r"stereo_network\.feature_extraction\.branch([1-4])\.1\.(.+)",
        lambda m: f"backbone.feature_extraction.branches.{int(m[1]) - 1}.conv.0.{m[2]}",
        "copy",
        "SPP branch k (Sequential(AvgPool, convbn, ReLU)) -> branches[k-1].conv[0]",
    ),
    Rule(r"stereo_network\.(.+)", r"backbone.\1", "copy", "PSMNet layers: same module tree"),
    Rule(r"mlp\.conv(\d+)\.weight", r"head.layers.\1.weight", "squeeze_kernel", "Conv1d k=1"),
    Rule(r"mlp\.conv(\d+)\.bias", r"head.layers.\1.bias", "copy", "MLP bias"),
)

_FE = r"stereo_network\.feature_extraction\."
_OURS_FE = "backbone.feature_extraction."
#: Official unet stage -> ours (res_block3/5/6/7 work at 1/8, 1/16, 1/32, 1/64; upconv6/5/4 and
#: iconv5/4/3 produce 1/32, 1/16, 1/8; proj3 gives the 1/8 matching features, the only ones the
#: official forward uses).
_HSM_STAGE = {
    "res_block3": "res8",
    "res_block5": "res16",
    "res_block6": "res32",
    "res_block7": "res64",
    "upconv6": "up64",
    "upconv5": "up32",
    "upconv4": "up16",
    "iconv5": "fuse32",
    "iconv4": "fuse16",
    "iconv3": "fuse8",
    "proj3": "proj8",
}

#: The HSMNet table (official ``lib/backbone/HSMNet`` -> :mod:`smdnets.backbones.hsm_official`),
#: first match wins; the official ``cbr_unit`` / ``cb_unit`` Sequential wrappers collapse into
#: our conv-BN Sequentials. Names that no rule matches are refused.
HSM_RULES: tuple[Rule, ...] = (
    Rule(
        re.escape(HSM_FIRST_CONV),
        _OURS_FE + "stem.0.0.weight",
        "fold_input",
        "first conv: official BGR [0, 255] input folded into the weights (rgb01)",
    ),
    Rule(
        _FE + r"convbnrelu1_([1-3])\.cbr_unit\.([01])\.(.+)",
        lambda m: f"{_OURS_FE}stem.{int(m[1]) - 1}.{m[2]}.{m[3]}",
        "copy",
        "stem conv k -> stem[k-1]",
    ),
    Rule(
        _FE + r"(res_block[3567])\.0\.convbnrelu1\.cbr_unit\.([01])\.(.+)",
        lambda m: f"{_OURS_FE}{_HSM_STAGE[m[1]]}.body.0.{m[2]}.{m[3]}",
        "copy",
        "residual block: first conv-BN-LReLU",
    ),
    Rule(
        _FE + r"(res_block[3567])\.0\.convbn2\.cb_unit\.([01])\.(.+)",
        lambda m: f"{_OURS_FE}{_HSM_STAGE[m[1]]}.body.1.{m[2]}.{m[3]}",
        "copy",
        "residual block: second conv-BN",
    ),
    Rule(
        _FE + r"(res_block[3567])\.0\.downsample\.([01])\.(.+)",
        lambda m: f"{_OURS_FE}{_HSM_STAGE[m[1]]}.short.{m[2]}.{m[3]}",
        "copy",
        "residual block: strided 1x1 projection",
    ),
    Rule(
        _FE + r"pyramid_pooling\.path_module_list\.([0-3])\.cbr_unit\.([01])\.(.+)",
        _OURS_FE + r"spp.paths.\1.\2.\3",
        "copy",
        "2D pyramid pooling branch",
    ),
    Rule(
        _FE + r"(upconv[654])\.1\.cbr_unit\.([01])\.(.+)",
        lambda m: f"{_OURS_FE}{_HSM_STAGE[m[1]]}.1.{m[2]}.{m[3]}",
        "copy",
        "decoder up-convolution (after the nearest x2 up-sampling)",
    ),
    Rule(
        _FE + r"(iconv[543]|proj3)\.cbr_unit\.([01])\.(.+)",
        lambda m: f"{_OURS_FE}{_HSM_STAGE[m[1]]}.{m[2]}.{m[3]}",
        "copy",
        "decoder fusion / matching-feature projection",
    ),
    Rule(
        r"stereo_network\.decoder3\.convs\.(\d+)\.downsample\.conv1\.weight",
        r"backbone.decoder3.convs.\1.short.0.weight",
        "unsqueeze_kernel",
        "projfeat3d: Conv2d over (d, h*w) with stride (2, 1) == Conv3d 1x1x1, stride (2, 1, 1)",
    ),
    Rule(
        r"stereo_network\.decoder3\.convs\.(\d+)\.downsample\.bn\.(.+)",
        r"backbone.decoder3.convs.\1.short.1.\2",
        "copy",
        "projfeat3d BatchNorm",
    ),
    Rule(
        r"stereo_network\.decoder3\.convs\.(\d+)\.(conv[12])\.([01])\.(.+)",
        r"backbone.decoder3.convs.\1.\2.\3.\4",
        "copy",
        "residual 3D block",
    ),
    Rule(
        r"stereo_network\.decoder3\.classify\.0\.([01])\.(.+)",
        r"backbone.decoder3.classify.0.\1.\2",
        "copy",
        "classifier conv-BN",
    ),
    Rule(
        r"stereo_network\.decoder3\.classify\.2\.0\.(weight|bias)",
        r"backbone.decoder3.classify.1.\1",
        "copy",
        "classifier output conv (with bias)",
    ),
    Rule(
        r"stereo_network\.(decoder[654]\..+|disp_reg(8|16|32|64)\.disp|"
        r"feature_extraction\.proj[654]\..+)",
        "",
        "drop",
        "built by the official HSMNet, never run by its forward (weights stay at init)",
    ),
    *RULES[3:],  # the SMD head: same as with PSMNet
)
_RULES_BY_BACKBONE = {"psm": RULES, "hsm": HSM_RULES}


def _strip_wrappers(name: str) -> str:
    """Drop every ``module`` component (DataParallel / DistributedDataParallel wrappers)."""
    return ".".join(part for part in name.split(".") if part != "module")


def map_name(official_name: str, backbone: str = "psm") -> tuple[str, str]:
    """(our parameter name, transform) for an official name, by :data:`RULES` or :data:`HSM_RULES`.

    Args:
        official_name: a key of the official state dict (``module.`` components are ignored).
        backbone: "psm" (official PSMNet) or "hsm" (official HSMNet).

    Returns:
        (our name, transform); transform "drop" (our name "") marks tensors the official forward
        never uses.

    Raises:
        ValueError: no rule matches (a layer our SMDNet does not have).
    """
    name = _strip_wrappers(official_name)
    for rule in _RULES_BY_BACKBONE[backbone]:
        m = re.fullmatch(rule.pattern, name)
        if m:
            target = rule.target(m) if callable(rule.target) else m.expand(rule.target)
            return target, rule.transform
    raise ValueError(
        f"official parameter {official_name!r} has no counterpart in our SMDNet (no mapping rule "
        f"of the official {'HSMNet' if backbone == 'hsm' else 'PSMNet'} table matches); only "
        "the official PSMNet or HSMNet backbone + SMD head (stereo_network.*, mlp.conv*) can be "
        "converted"
    )


@dataclass(frozen=True)
class OfficialArch:
    """Architecture read from an official state dict (shapes only).

    Attributes:
        max_disp: disparity range in input px (``opt.maxdisp``): PSMNet 4 * (head input dim -
            32), HSMNet 16 * (head input dim - 352).
        output: ours: "disparity" (official "standard"), "unimodal" or "bimodal".
        hidden: widths of the MLP's hidden layers (official: (1024, 512, 256, 128)).
        in_dim: head input dimension (official ``init_dim``: PSMNet ``32 + maxdisp // 4``,
            HSMNet ``352 + maxdisp // 16``).
        backbone: "psm" (official PSMNet) or "hsm" (official HSMNet).
    """

    max_disp: int
    output: str
    hidden: tuple[int, ...]
    in_dim: int
    backbone: str = "psm"

    @property
    def first_conv(self) -> str:
        """Official name of the first (image) convolution's weight."""
        return HSM_FIRST_CONV if self.backbone == "hsm" else FIRST_CONV

    @property
    def feature_channels(self) -> int:
        """Head input channels that are not cost-volume channels (32 PSMNet, 352 HSMNet)."""
        return _HSM_FEATURE_CHANNELS if self.backbone == "hsm" else _FEATURE_CHANNELS

    @property
    def backbone_name(self) -> str:
        """Our registered backbone that has the official layer tree."""
        return "hsm-official" if self.backbone == "hsm" else "psm"

    @property
    def scale_floor(self) -> float | None:
        """Our head's scale floor reproducing the official one (None = 0.01 * max_disp)."""
        return _UNIMODAL_FLOOR * self.max_disp if self.output == "unimodal" else None


def unwrap_state(state_dict: Any) -> OrderedDict[str, Tensor]:
    """The flat tensor dict, names without ``module.``, from a checkpoint or a state dict."""
    if not isinstance(state_dict, Mapping):
        raise TypeError(
            f"expected an official state dict or checkpoint dict, got {type(state_dict).__name__}"
        )
    if "state_dict" in state_dict and isinstance(state_dict["state_dict"], Mapping):
        state_dict = state_dict["state_dict"]  # the official checkpoint file
    out: OrderedDict[str, Tensor] = OrderedDict()
    for key, value in state_dict.items():
        if not isinstance(key, str) or not isinstance(value, Tensor):
            raise TypeError(
                f"official state dict entries must be str -> Tensor, got {key!r}: "
                f"{type(value).__name__} (pass checkpoint['state_dict'])"
            )
        name = _strip_wrappers(key)
        if name in out:
            raise ValueError(
                f"official parameters {name!r} appear twice once 'module.' is dropped "
                f"(second: {key!r}); pass one model's state dict"
            )
        out[name] = value
    return out


def inspect_official(state_dict: Any) -> OfficialArch:
    """Read max_disp, output kind and MLP widths from an official state dict (no copies).

    Raises:
        ValueError: not a PSMNet / HSMNet + SMD head state dict, or a head our SMDHead cannot
            represent.
    """
    sd = unwrap_state(state_dict)
    if "mlp.conv0.weight" not in sd:
        raise ValueError(
            "no SMD head in this state dict (official 'mlp.conv0.weight' missing); the converter "
            f"needs an official SMD-Nets checkpoint (first keys: {list(sd)[:3]})"
        )
    if HSM_FIRST_CONV in sd and "stereo_network.decoder3.classify.2.0.weight" in sd:
        backbone = "hsm"
    elif "stereo_network.dres0.0.0.weight" in sd and FIRST_CONV in sd:
        backbone = "psm"
    else:
        other = [k for k in sd if k.startswith("stereo_network.")][:3]
        raise ValueError(
            "the backbone is neither the official PSMNet (stereo_network.dres0 / "
            "feature_extraction.firstconv missing) nor the official HSMNet (feature_extraction."
            f"convbnrelu1_1 / decoder3.classify missing; first backbone keys {other}); "
            "Stereodepth checkpoints have another layer tree and cannot be mapped"
        )
    n_layers = 0
    while f"mlp.conv{n_layers}.weight" in sd:
        n_layers += 1
    shapes = [tuple(sd[f"mlp.conv{i}.weight"].shape) for i in range(n_layers)]
    for i, shape in enumerate(shapes):
        if len(shape) != 3 or shape[2] != 1:
            raise ValueError(
                f"official parameter 'mlp.conv{i}.weight' has shape {shape}, expected a Conv1d "
                "weight (out, in, 1)"
            )
    in_dim = shapes[0][1]
    if n_layers < 2:
        raise ValueError(f"the official MLP has {n_layers} layer(s); expected at least 2")
    hidden = tuple(s[0] for s in shapes[:-1])
    if shapes[1][1] == hidden[0]:
        raise ValueError(
            f"official parameter 'mlp.conv1.weight' has shape {shapes[1]}: the head was trained "
            f"with --no_residual (input {hidden[0]}, not {hidden[0]} + {in_dim}); our SMDHead "
            "always re-concatenates the feature, so this head cannot be mapped"
        )
    out_dim = shapes[-1][0]
    if out_dim not in _OUT_BY_DIM:
        raise ValueError(
            f"official parameter 'mlp.conv{n_layers - 1}.weight' has {out_dim} outputs; "
            "expected 1 (standard), 2 (unimodal) or 5 (bimodal)"
        )
    base, per = OfficialArch(0, "", (), 0, backbone).feature_channels, _DISP_PER_CHANNEL[backbone]
    if in_dim <= base:
        raise ValueError(
            f"official parameter 'mlp.conv0.weight' has input dim {in_dim}, expected "
            f"{base} + maxdisp // {per} > {base}"
        )
    return OfficialArch(
        max_disp=per * (in_dim - base),
        output=_OUT_BY_DIM[out_dim],
        hidden=hidden,
        in_dim=in_dim,
        backbone=backbone,
    )


def resolve_arch(arch: OfficialArch, max_disp: int | None, output: str | None) -> OfficialArch:
    """Check the caller's max_disp / output against the shapes; return the architecture used."""
    if output is not None and output != arch.output:
        raise ValueError(
            f"output={output!r} does not fit the official head: 'mlp.conv{len(arch.hidden)}."
            f"weight' has {({v: k for k, v in _OUT_BY_DIM.items()})[arch.output]} outputs "
            f"(official '{_OFFICIAL_OUT_NAME[arch.output]}' = our {arch.output!r}); pass "
            f"output={arch.output!r} or None"
        )
    if max_disp is not None:
        if isinstance(max_disp, bool) or not isinstance(max_disp, int) or max_disp <= 0:
            raise ValueError(f"max_disp must be a positive int (input px), got {max_disp!r}")
        base, per = arch.feature_channels, _DISP_PER_CHANNEL[arch.backbone]
        if base + max_disp // per != arch.in_dim:
            raise ValueError(
                f"max_disp={max_disp} does not fit the official head: 'mlp.conv0.weight' takes "
                f"{arch.in_dim} = {base} + maxdisp // {per} inputs, i.e. maxdisp "
                f"{arch.max_disp} (pass max_disp={arch.max_disp} or None)"
            )
        arch = OfficialArch(max_disp, arch.output, arch.hidden, arch.in_dim, arch.backbone)
    if arch.max_disp % 16:
        why = (
            "the official HSMNet's stride-2 projection needs an even number of max_disp/8 shifts"
            if arch.backbone == "hsm"
            else "our PSMNet's hourglasses halve the max_disp/4 disparity levels twice"
        )
        raise ValueError(
            f"maxdisp {arch.max_disp} is not a multiple of 16, which {why}; it cannot be mapped"
        )
    return arch
