"""Load the official SMD-Nets checkpoints (PSMNet or HSMNet + SMD head) into :class:`SMDNet`.

The official code (github.com/fabiotosi92/SMD-Nets, ``apps/train.py``) saves
``{"epoch", "learning_rate", "state_dict", "optimizer"}`` with ``torch.save``; ``state_dict`` is
that of ``lib/model/SMDHead.SMDHead`` (no DataParallel wrapper in the official scripts, but a
``module.`` component anywhere in a name is dropped, so wrapped copies load too). Its modules are
``stereo_network`` (``lib/backbone/PSMNet/stackhourglass.PSMNet`` or
``lib/backbone/HSMNet/hsm.HSMNet``) and ``mlp`` (``lib/model/Regressor.Regressor``, whose layers
are registered as ``conv0 .. conv4``; its ``filters`` attribute is a plain list, so no
``filters.N`` names exist). The three released checkpoints (the official README's "Pretrained
models": PSMNet + SMD head, the same fine-tuned on KITTI, HSMNet + SMD head) all convert; the
backbone is read from the names (:func:`~smdnets.engine.official_arch.inspect_official`).

PSMNet name mapping (:data:`~smdnets.engine.official_arch.RULES`, applied in order, first match
wins; ``module.`` dropped first), official name -> our name [transform]:

1. ``stereo_network.feature_extraction.firstconv.0.0.weight`` ->
   ``backbone.feature_extraction.firstconv.0.0.weight`` [input fold, see below].
2. ``stereo_network.feature_extraction.branch{k}.1.{rest}`` (k = 1..4: Sequential(AvgPool2d,
   convbn, ReLU), windows 64, 32, 16, 8) -> ``backbone.feature_extraction.branches.{k-1}.conv.0.
   {rest}`` [copy].
3. ``stereo_network.{rest}`` (firstconv, layer1-4 incl. downsample, lastconv, dres0-dres4,
   classif1-3: identical module trees) -> ``backbone.{rest}`` [copy].
4. ``mlp.conv{l}.weight`` (Conv1d, (out, in, 1)) -> ``head.layers.{l}.weight`` (Linear,
   (out, in)) [squeeze the kernel dim].
5. ``mlp.conv{l}.bias`` -> ``head.layers.{l}.bias`` [copy].

HSMNet (:data:`~smdnets.engine.official_arch.HSM_RULES`). The official SMD-Nets HSMNet is a
"simplified version of the original HSM": HSM's 2D U-Net, then only ``decoder3`` on the
absolute-difference volume of the 1/8 features (``maxdisp / 8`` shifts, stride 2 along the
disparity: ``maxdisp / 16`` bins), its input 16 channels (our ``hsm`` concatenates the up-sampled
1/16 volume there, 32). That tree is our registered backbone ``hsm-official``
(:mod:`smdnets.backbones.hsm_official`); ``hsm`` and its presets are unchanged. Mapping, all under
``stereo_network.`` -> ``backbone.``, ``feature_extraction.`` on both sides unless noted:

1. ``convbnrelu1_1.cbr_unit.0.weight`` -> ``stem.0.0.weight`` [input fold, see below];
   ``convbnrelu1_{k}.cbr_unit.{j}.*`` -> ``stem.{k-1}.{j}.*`` [copy].
2. ``res_block{3,5,6,7}.0.{convbnrelu1.cbr_unit, convbn2.cb_unit, downsample}.{j}.*`` ->
   ``res{8,16,32,64}.{body.0, body.1, short}.{j}.*``; ``pyramid_pooling.path_module_list.{i}.
   cbr_unit.{j}.*`` -> ``spp.paths.{i}.{j}.*`` (same branch order: branch 0 the smallest
   window); ``upconv{6,5,4}.1.cbr_unit.{j}.*`` -> ``up{64,32,16}.1.{j}.*``; ``iconv{5,4,3}.
   cbr_unit.{j}.*`` -> ``fuse{32,16,8}.{j}.*``; ``proj3.cbr_unit.{j}.*`` -> ``proj8.{j}.*``
   [copy].
3. ``decoder3.convs.{b}.conv{1,2}.{j}.*`` -> ``decoder3.convs.{b}.conv{1,2}.{j}.*`` [copy];
   ``decoder3.convs.0.downsample.conv1.weight`` (projfeat3d: a 1x1 Conv2d over (d, h*w) with
   stride (2, 1), shape (32, 16, 1, 1)) -> ``decoder3.convs.0.short.0.weight`` (a 1x1x1 Conv3d
   with stride (2, 1, 1), (32, 16, 1, 1, 1)) [unsqueeze the kernel: the same linear map];
   ``downsample.bn.*`` -> ``short.1.*``; ``decoder3.classify.0.{j}.*`` -> the same;
   ``decoder3.classify.2.0.{weight,bias}`` -> ``decoder3.classify.1.{weight,bias}`` [copy].
4. Dropped: ``decoder6``, ``decoder5``, ``decoder4`` (with their pooling convs), the U-Net's
   ``proj6``, ``proj5``, ``proj4`` and the ``disp_reg{8,16,32,64}.disp`` buffers. The official
   class builds them, but its forward never uses their outputs, so they never receive a
   gradient and hold their random initialisation; they may also be absent.
5. The head: PSMNet rules 4 and 5. Head input order, as the official ``SMDHead.query``:
   ``[cost3 logits (maxdisp/16), stem (32, 1/2), iconv3 (64, 1/8), iconv4 (128, 1/16), iconv5
   (128, 1/32)]`` = our ``HSMNetOfficial`` features, ``init_dim = 352 + maxdisp // 16``.

BatchNorm ``num_batches_tracked`` buffers missing from very old checkpoints are filled with 0
(they do not affect eval-mode outputs). Every official tensor must be used exactly once (except
the dropped HSMNet ones above), every parameter of our model must be filled, and every shape must
agree; otherwise a ValueError names the first offending official parameter (or ours, if one is
left unfilled).

What matches exactly (architecture): the whole PSMNet (feature extractor with SPP, concatenation
cost volume with max_disp/4 levels, dres0/dres1, the three hourglasses with the official
``pre1`` skip into the third, classif1-3 with accumulated logits); the official HSMNet variant
(U-Net with ICNet pyramid pooling, LeakyReLU(0.1) 2D layers, nearest x2 up-convolutions, the
1/8 difference volume, decoder3's residual 3D blocks and classifier); the head input order
``[cost3 logits (max_disp/4 channels), left features (32)]`` for PSMNet, the five maps above for
HSMNet (all sampled bilinearly), the residual MLP ``cat(hidden, feature)`` at every layer after
the first (the last included), sine with ``w0 = 1``, sigmoid outputs, and the raw output order:
bimodal ``(mu0, mu1, sigma0, sigma1, pi0)`` = our ``(mu1, mu2, b1, b2, pi)``, unimodal ``(mu,
sigma)``, standard ``(d,)`` (our ``"disparity"``). Units: official mu and sigma are normalized by
``maxdisp``; ours are ``max_disp *`` those (input px), with the official clamp ``sigma in [1e-2,
1]`` reproduced by ``SMDHead(scale_map="clamp")`` and the default scale floor ``0.01 *
max_disp``. The official unimodal sigma has no floor; we use ``1e-6 * max_disp`` (identical
unless sigmoid < 1e-6). Checked in float64 against re-implementations of the official module
trees (``tests/test_convert_psm_official.py``, ``tests/test_convert_hsm.py``).

Input convention (folded into the weights, exact): the official loaders feed ``cv2.imread``
images, i.e. BGR in [0, 255], unnormalized; this package feeds RGB in [0, 1]. Because the first
layer of both backbones is a bias-free, zero-padded convolution, ``conv(255 * x[:, ::-1], W) ==
conv(x, 255 * W[:, ::-1])``, so ``input_format="rgb01"`` (default) stores ``255 * W[:, [2, 1, 0]]``;
``input_format="bgr255"`` copies ``W`` unchanged for callers that feed official-format images.

Refused, with an error (no faithful mapping): Stereodepth backbones (another layer tree); heads
trained with ``--no_residual`` (our head always re-concatenates the feature); first
convolutions with other than 3 input channels; a ``maxdisp`` that is not a multiple of 16.
``--no_sine`` heads (LeakyReLU) load only through :func:`load_official_checkpoint` with
``activation="leaky_relu"`` (weights cannot tell).

Differences outside the weights (outputs agree only where these agree; not converted):

- Query coordinates: the official test queries output pixel indices p = 0 .. W_out - 1 at
  ``u = 2 p / (W_out - 1) - 1`` with ``grid_sample(align_corners=False)``, i.e. at our
  ``x = p * W / (W_out - 1)`` input px (W: padded input width, W_out = W * superes_factor);
  :meth:`smdnets.model.SMDNet.predict` queries pixel centres ``x = (p + 0.5) * W / W_out``. Query
  :meth:`smdnets.model.SMDNet.forward` at those x to reproduce official samples.
- Feature sampling at the border: the official ``grid_sample`` pads with zeros, ours
  (:func:`smdnets.query.sample_features`) with the border value; they differ within half a cell
  of a map's edge: 2 input px for PSMNet (1/4 maps), 16 px for HSMNet (its 1/32 map).
- Padding: official test pads to a multiple of 64 at the top/right by edge replication; ours
  pads to the backbone's stride (PSMNet 16, HSMNet 64) at the bottom/right. SPP windows (PSMNet):
  ours are clamped on maps smaller than a window (where the official code fails); identical when
  every window fits with > 1 cell. HSMNet's pyramid pooling: identical whenever the official one
  runs (its 1/64 map at least 2 x 2 cells, i.e. inputs of at least 128 x 128).
- The final estimate: official ``pi0 / sigma0 > pi1 / sigma1`` is ``mixture.mode(rule="peak")``;
  ``SMDNet.predict`` uses the paper's density rule (Eq. 6).
- The converted checkpoint's config sets ``model.scale_map="clamp"`` (and ``model.backbone``
  ``"psm"`` or ``"hsm-official"``), so ``build_model`` (and ``smdnets predict``) reproduce the
  official Laplacian scales b exactly.

The name-mapping tables (:data:`~smdnets.engine.official_arch.RULES`,
:data:`~smdnets.engine.official_arch.HSM_RULES`) and the reading of an official architecture
(:func:`~smdnets.engine.official_arch.inspect_official`) live in
:mod:`smdnets.engine.official_arch`.

CLI: ``smdnets convert OFFICIAL.pth OUT.pt [--max-disp N] [--trust]`` (also ``python -m
smdnets.engine.convert``) writes a checkpoint of this package (``smdnets.engine.checkpoint``
format; config of the ``psm-<output>`` preset, or ``hsm-bimodal-dda10`` with ``model.backbone=
"hsm-official"``, in the ``paper`` profile) that ``smdnets predict --checkpoint OUT.pt`` reads.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from smdnets.engine.official_arch import (
    INPUT_FORMATS,
    OfficialArch,
    inspect_official,
    map_name,
    resolve_arch,
    unwrap_state,
)

__all__ = ["load_official_checkpoint", "main", "official_to_smdnet"]


def _build(arch: OfficialArch, *, activation: str = "sine", scale_map: str = "clamp"):
    """Our SMDNet with the official architecture (PSMNet or hsm-official full + SMDHead)."""
    from smdnets.backbones import create_backbone
    from smdnets.head import SMDHead
    from smdnets.model import SMDNet

    backbone = create_backbone(
        arch.backbone_name, width="full", max_disp=arch.max_disp, mode="binocular"
    )
    head = SMDHead(
        backbone.feature_dim,
        output=arch.output,
        hidden=arch.hidden,
        activation=activation,
        max_disp=float(arch.max_disp),
        scale_floor=arch.scale_floor,
        init="official",
        scale_map=scale_map,
    )
    return SMDNet(backbone, head)


@functools.lru_cache(maxsize=8)
def _target_layout(arch: OfficialArch) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """{name: (shape, dtype)} of our model's state dict, in order (built on the CPU: the meta
    device would be slower, its normal_ init is decomposed op by op)."""
    return {k: (tuple(v.shape), v.dtype) for k, v in _build(arch).state_dict().items()}


def _transform(kind: str, value: Tensor, input_format: str) -> Tensor:
    value = value.detach()
    if kind == "squeeze_kernel":
        return value.squeeze(-1).clone() if value.ndim == 3 and value.shape[-1] == 1 else value
    if kind == "unsqueeze_kernel":
        # A 1x1 Conv2d over (d, h*w) with stride (s, 1) is a 1x1x1 Conv3d with stride (s, 1, 1).
        return value.unsqueeze(-1).clone() if value.ndim == 4 else value
    if kind == "fold_input" and input_format == "rgb01":
        if value.ndim != 4 or value.shape[1] != 3:
            return value  # the shape check below names the problem
        # conv(255 * bgr(x), W) == conv(x, 255 * W[:, bgr]) for a bias-free zero-padded conv.
        return value[:, [2, 1, 0]] * 255.0
    return value.clone()


def official_to_smdnet(
    state_dict: Mapping[str, Any],
    *,
    max_disp: int | None = None,
    output: str | None = "bimodal",
    input_format: str = "rgb01",
) -> OrderedDict[str, Tensor]:
    """Convert an official SMD-Nets (PSMNet or HSMNet + SMD head) state dict to our SMDNet's.

    Args:
        state_dict: ``checkpoint["state_dict"]`` of the official code, or the checkpoint dict
            itself; ``module.`` components in names are ignored.
        max_disp: the official ``--maxdisp`` (input px); None reads it from the head's input
            dimension (PSMNet 4 * (in_dim - 32), HSMNet 16 * (in_dim - 352)). A value that
            disagrees raises.
        output: "bimodal", "unimodal" or "disparity" (official "standard"); it must agree with
            the head's output width. None accepts whatever the checkpoint holds.
        input_format: "rgb01" (default: our RGB [0, 1] inputs, the official BGR [0, 255]
            convention folded into the first conv) or "bgr255" (weights copied unchanged).

    Returns:
        OrderedDict in the order of ``SMDNet.state_dict()`` of the model built by
        :func:`load_official_checkpoint`; loads with ``strict=True``.

    Raises:
        ValueError: naming the first official parameter without a counterpart, mapped twice,
            of another shape, or the first of our parameters left unfilled. Official HSMNet
            tensors its forward never uses (decoder6/5/4, disp_reg*) are dropped.
    """
    if input_format not in INPUT_FORMATS:
        raise ValueError(f"input_format must be one of {INPUT_FORMATS}, got {input_format!r}")
    sd = unwrap_state(state_dict)
    arch = resolve_arch(inspect_official(sd), max_disp, output)
    first = sd[arch.first_conv]
    net = "HSMNet" if arch.backbone == "hsm" else "PSMNet"
    if first.ndim != 4 or first.shape[1] != 3:
        raise ValueError(
            f"official parameter {arch.first_conv!r} has shape {tuple(first.shape)}; the "
            f"official {net} takes 3-channel images (expected ({first.shape[0]}, 3, 3, 3))"
        )
    target = _target_layout(arch)

    out: dict[str, Tensor] = {}
    source: dict[str, str] = {}
    for name, value in sd.items():
        ours, kind = map_name(name, arch.backbone)
        if kind == "drop":
            continue  # built by the official class, never run by its forward
        if ours not in target:
            raise ValueError(
                f"official parameter {name!r} maps to {ours!r}, which our SMDNet "
                f"({arch.backbone_name} full, max_disp {arch.max_disp}, {arch.output} head "
                f"{arch.hidden}) does not have"
            )
        if ours in out:
            raise ValueError(
                f"official parameters {source[ours]!r} and {name!r} both map to {ours!r}"
            )
        converted = _transform(kind, value, input_format)
        want = target[ours][0]
        if tuple(converted.shape) != want:
            raise ValueError(
                f"shape mismatch at official parameter {name!r}: {tuple(value.shape)} cannot "
                f"fill our {ours!r} {want} (max_disp {arch.max_disp}, output {arch.output!r}, "
                f"hidden {arch.hidden}); is this a checkpoint of another configuration?"
            )
        out[ours] = converted
        source[ours] = name
    result: OrderedDict[str, Tensor] = OrderedDict()
    for ours, ref in target.items():
        if ours in out:
            result[ours] = out[ours]
        elif ours.endswith("num_batches_tracked"):
            result[ours] = torch.zeros((), dtype=ref[1])  # older checkpoints lack it
        else:
            missing = [k for k in target if k not in out and not k.endswith("num_batches_tracked")]
            raise ValueError(
                f"our parameter {ours!r} has no official counterpart in this state dict "
                f"({len(missing)} missing, first {missing[:3]}); the checkpoint is incomplete"
            )
    return result


def _read_official(path: str | Path, *, trust: bool = False) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"official checkpoint not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=not trust)
    except Exception as exc:  # any unpickling problem: reported with the fix
        hint = "" if trust else "; if you trust the file, retry with trust=True (--trust)"
        raise ValueError(
            f"cannot read official checkpoint {path} ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}){hint}"
        ) from exc


def load_official_checkpoint(
    path: str | Path,
    *,
    max_disp: int | None = None,
    output: str | None = None,
    device: str | torch.device = "cpu",
    input_format: str = "rgb01",
    activation: str = "sine",
    trust: bool = False,
):
    """Build our SMDNet with the official architecture and load an official checkpoint strictly.

    Args:
        path: the official file (``torch.save`` of {"state_dict": ..., ...} or a state dict).
        max_disp: official ``--maxdisp``; None reads it from the weights.
        output: expected output kind; None reads it from the weights.
        device: where the model goes.
        input_format: see :func:`official_to_smdnet`.
        activation: "sine" (official default) or "leaky_relu" (heads trained with --no_sine).
        trust: load with ``weights_only=False`` (only for files you trust).

    Returns:
        SMDNet in eval mode: ``create_backbone("psm" or "hsm-official", width="full",
        max_disp=...)`` + ``SMDHead(feature_dim, output, hidden, max_disp=..., scale_map="clamp")``.
    """
    from smdnets.engine.checkpoint import load_model_state

    raw = _read_official(path, trust=trust)
    state = official_to_smdnet(raw, max_disp=max_disp, output=output, input_format=input_format)
    arch = resolve_arch(inspect_official(raw), max_disp, output)
    model = _build(arch, activation=activation, scale_map="clamp")
    load_model_state(model, state)
    return model.to(device).eval()


_PRESETS = {
    "bimodal": "psm-bimodal-dda10",
    "unimodal": "psm-unimodal-random",
    "disparity": "psm-disparity-random",
}
#: HSMNet: the bimodal row has an HSM preset; the other outputs take the PSM row's settings.
_HSM_PRESETS = {**_PRESETS, "bimodal": "hsm-bimodal-dda10"}
_NET_NAME = {"psm": "PSMNet", "hsm": "HSMNet (official SMD-Nets variant)"}


def main(argv: list[str] | None = None, *, prog: str = "python -m smdnets.engine.convert") -> int:
    """``smdnets convert OFFICIAL.pth OUT.pt`` (or ``python -m smdnets.engine.convert``): write a
    checkpoint of ours.

    Args:
        argv: the arguments after the command (default ``sys.argv[1:]``).
        prog: the command's name in its help and usage lines.

    Returns:
        The exit status: 0, or 2 with one ``error:`` line on stderr.
    """
    from smdnets.engine.builders import build_model
    from smdnets.engine.checkpoint import load_model_state, save_checkpoint
    from smdnets.engine.config import get_preset, override, to_dict

    p = argparse.ArgumentParser(
        prog=prog,
        description="Convert an official SMD-Nets checkpoint (PSMNet or HSMNet + SMD head) for "
        "'smdnets predict --checkpoint OUT.pt'.",
    )
    p.add_argument("official", help="official checkpoint (apps/train.py's net_latest / .pth)")
    p.add_argument("out", help="output checkpoint (smdnets format)")
    p.add_argument("--max-disp", type=int, default=None, help="official --maxdisp (default: read)")
    p.add_argument("--trust", action="store_true", help="torch.load with weights_only=False")
    args = p.parse_args(argv)
    try:
        raw = _read_official(args.official, trust=args.trust)
        arch = resolve_arch(inspect_official(raw), args.max_disp, None)
        state = official_to_smdnet(raw, max_disp=arch.max_disp, output=arch.output)
        presets = _HSM_PRESETS if arch.backbone == "hsm" else _PRESETS
        config = override(
            get_preset(presets[arch.output], "paper"),
            {
                "model.backbone": arch.backbone_name,
                "model.width": "full",
                "model.mode": "binocular",
                "model.max_disp": arch.max_disp,
                "model.output": arch.output,
                "model.head_hidden": arch.hidden,
                "model.scale_floor": arch.scale_floor,
                "model.scale_map": "clamp",
            },
        )
        load_model_state(build_model(config), state)  # exactly what `smdnets predict` builds
        meta = raw if isinstance(raw, Mapping) and "state_dict" in raw else {}
        save_checkpoint(
            args.out,
            {
                "model": state,
                "config": to_dict(config),
                "step": 0,
                "source": {
                    "official": str(Path(args.official).resolve()),
                    "epoch": int(meta["epoch"]) if "epoch" in meta else -1,
                    "input_format": "rgb01",
                },
            },
        )
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    n = sum(v.numel() for k, v in state.items() if not k.endswith("num_batches_tracked"))
    print(
        f"wrote {args.out}: {_NET_NAME[arch.backbone]} + {arch.output} head {arch.hidden}, "
        f"max_disp {arch.max_disp}, {len(state)} tensors, {n:,} values"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
