"""The official SMD-Nets checkpoint's layout: the name-mapping table onto our SMDNet and the
architecture read from an official state dict (shapes only).

Used by :mod:`smdnets.engine.convert` (which re-exports the public names; its module docstring
describes the mapping).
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
FIRST_CONV = "stereo_network.feature_extraction.firstconv.0.0.weight"
INPUT_FORMATS = ("rgb01", "bgr255")
#: Unimodal: the official sigma = sigmoid has no floor; ours must be positive.
_UNIMODAL_FLOOR = 1e-6


@dataclass(frozen=True)
class Rule:
    """One row of the name-mapping table: ``re.fullmatch(pattern)`` -> ``target`` (re.sub)."""

    pattern: str
    target: str | Callable[[re.Match], str]
    transform: str  # "copy", "fold_input" or "squeeze_kernel"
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


def _strip_wrappers(name: str) -> str:
    """Drop every ``module`` component (DataParallel / DistributedDataParallel wrappers)."""
    return ".".join(part for part in name.split(".") if part != "module")


def map_name(official_name: str) -> tuple[str, str]:
    """(our parameter name, transform) for an official name, by :data:`RULES`.

    Raises:
        ValueError: no rule matches (a layer our SMDNet does not have).
    """
    name = _strip_wrappers(official_name)
    for rule in RULES:
        m = re.fullmatch(rule.pattern, name)
        if m:
            target = rule.target(m) if callable(rule.target) else m.expand(rule.target)
            return target, rule.transform
    raise ValueError(
        f"official parameter {official_name!r} has no counterpart in our SMDNet (no mapping rule "
        "matches); only the official PSMNet backbone + SMD head (stereo_network.*, mlp.conv*) "
        "can be converted"
    )


@dataclass(frozen=True)
class OfficialArch:
    """Architecture read from an official state dict (shapes only).

    Attributes:
        max_disp: disparity range in input px (``opt.maxdisp``), 4 * (head input dim - 32).
        output: ours: "disparity" (official "standard"), "unimodal" or "bimodal".
        hidden: widths of the MLP's hidden layers (official: (1024, 512, 256, 128)).
        in_dim: head input dimension (official ``init_dim = 32 + maxdisp // 4``).
    """

    max_disp: int
    output: str
    hidden: tuple[int, ...]
    in_dim: int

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
        ValueError: not a PSMNet + SMD head state dict, or a head our SMDHead cannot represent.
    """
    sd = unwrap_state(state_dict)
    if "mlp.conv0.weight" not in sd:
        raise ValueError(
            "no SMD head in this state dict (official 'mlp.conv0.weight' missing); the converter "
            f"needs an official SMD-Nets checkpoint (first keys: {list(sd)[:3]})"
        )
    if not ("stereo_network.dres0.0.0.weight" in sd and FIRST_CONV in sd):
        other = [k for k in sd if k.startswith("stereo_network.")][:3]
        raise ValueError(
            "the backbone is not the official PSMNet (stereo_network.dres0 / feature_extraction."
            f"firstconv missing; first backbone keys {other}); HSMNet and Stereodepth checkpoints "
            "have other layer trees and cannot be mapped onto our backbones"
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
    if in_dim <= _FEATURE_CHANNELS:
        raise ValueError(
            f"official parameter 'mlp.conv0.weight' has input dim {in_dim}, expected "
            f"32 + maxdisp // 4 > 32"
        )
    return OfficialArch(
        max_disp=4 * (in_dim - _FEATURE_CHANNELS),
        output=_OUT_BY_DIM[out_dim],
        hidden=hidden,
        in_dim=in_dim,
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
        if _FEATURE_CHANNELS + max_disp // 4 != arch.in_dim:
            raise ValueError(
                f"max_disp={max_disp} does not fit the official head: 'mlp.conv0.weight' takes "
                f"{arch.in_dim} = 32 + maxdisp // 4 inputs, i.e. maxdisp {arch.max_disp} "
                f"(pass max_disp={arch.max_disp} or None)"
            )
        arch = OfficialArch(max_disp, arch.output, arch.hidden, arch.in_dim)
    if arch.max_disp % 16:
        raise ValueError(
            f"maxdisp {arch.max_disp} is not a multiple of 16, which our PSMNet needs (its "
            "hourglasses halve the max_disp/4 disparity levels twice); it cannot be mapped"
        )
    return arch
