"""Build the objects of a run from its :class:`~smdnets.engine.config.ExperimentConfig`: model,
optimizer, loss and DDP BatchNorm (its data: :mod:`smdnets.engine.training_data`).

- :func:`build_model`: backbone (``create_backbone``) + SMD head (``SMDHead``) as an ``SMDNet``.
  Baseline methods (``original``, ``ce``) get the same SMDNet (their head is unused in training),
  so every run stores the same state-dict layout and ``evaluate`` reads the backbone's own
  output through ``SMDNet.predict_original``.
- :func:`build_loss`: the training objective of the method, ``objective(model, batch) -> loss``.
- :func:`sync_batchnorm`: global-batch BatchNorm statistics under DDP (also on CPU / gloo).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from smdnets.engine.config import ExperimentConfig
from smdnets.engine.training_data import gt_at_input
from smdnets.fusion import prefers_channels_last
from smdnets.model import pad_to_stride

__all__ = [
    "AllReduceBatchNorm",
    "Objective",
    "build_loss",
    "build_model",
    "build_optimizer",
    "channels_last",
    "sync_batchnorm",
]


def build_model(config: ExperimentConfig, device: str | torch.device | None = None) -> nn.Module:
    """``SMDNet(create_backbone(...), SMDHead(...))`` as described by ``config.model``, laid
    out for ``device`` (None: CUDA if available, else the CPU): convolution weights
    channels-last where :func:`smdnets.fusion.prefers_channels_last` says so (the model is
    not moved)."""
    from smdnets.backbones import create_backbone
    from smdnets.head import SMDHead
    from smdnets.model import SMDNet

    m = config.model
    extra = {"correlation_groups": m.correlation_groups} if m.correlation_groups else {}
    backbone = create_backbone(m.backbone, max_disp=m.max_disp, width=m.width, mode=m.mode, **extra)
    head = SMDHead(
        backbone.feature_dim,
        output=m.output,
        hidden=tuple(m.head_hidden),
        max_disp=float(m.max_disp),
        scale_floor=m.scale_floor,
        scale_map=m.scale_map,
    )
    model = SMDNet(backbone, head)
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return channels_last(model) if prefers_channels_last(device) else model


def build_optimizer(config: ExperimentConfig, params: list) -> torch.optim.Optimizer:
    """Adam of ``config.optim`` (betas 0.9 / 0.999) over ``params`` (already on their device).

    On CPU the fused kernel (``fused=True``): one pass over every parameter instead of a dozen
    tensor ops each, ~8x less optimiser time for the tiny widths, the same update up to float
    rounding. The fused kernel walks a parameter, its gradient and its moments as flat arrays,
    so they must share one memory layout: autograd gives gradients the parameter's layout, and
    moments loaded from a checkpoint (e.g. one written before :func:`channels_last`) are
    re-laid out like their parameter after ``load_state_dict``. Elsewhere PyTorch's default
    implementation.
    """
    o = config.optim
    params = list(params)
    fused = bool(params) and all(p.device.type == "cpu" for p in params)
    optimizer = torch.optim.Adam(
        params, lr=o.lr, betas=(0.9, 0.999), weight_decay=o.weight_decay, fused=fused or None
    )
    if fused:
        optimizer.register_load_state_dict_post_hook(_match_state_layout)
    return optimizer


def _match_state_layout(optimizer: torch.optim.Optimizer) -> None:
    """Give every per-parameter state tensor its parameter's strides (values unchanged)."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            state = optimizer.state.get(p, {})
            for key, value in state.items():
                if (
                    torch.is_tensor(value)
                    and value.shape == p.shape
                    and value.stride() != p.stride()
                ):
                    state[key] = torch.empty_like(p, dtype=value.dtype).copy_(value)


def channels_last(model: nn.Module) -> nn.Module:
    """Store the convolution weights channels-last (2D: NHWC, 3D: NDHWC), in place.

    A layout only (values and state-dict keys unchanged; checkpoints load either way): the
    convolutions' outputs follow their weights' layout, and oneDNN's channels-last kernels are
    much faster on CPU for the small channel counts of the tiny widths (PSMNet's 3D cost-volume
    convolutions forward + backward ~2x, ``smdnets.bench.train_profile``). BatchNorm layers
    get their input in the default layout (``_contiguous_input``): PyTorch's channels-last
    CPU batch norm is ~10x less accurate where a channel's mean is large against its spread
    (measured: relative gradient errors up to 3e-2 in the tiny PSMNet vs 7e-6 in the default
    layout, against float64), which would change results beyond float rounding.
    """
    for module in model.modules():
        if isinstance(module, nn.Conv3d | nn.ConvTranspose3d):
            module.to(memory_format=torch.channels_last_3d)
        elif isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
            module.to(memory_format=torch.channels_last)
        elif isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.register_forward_pre_hook(_contiguous_input)
    return model


def _contiguous_input(module: nn.Module, args: tuple) -> tuple:
    """Forward pre-hook: the first input in the default (contiguous) layout."""
    return (args[0].contiguous(), *args[1:])


class AllReduceBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose batch statistics are summed over all ranks (differentiably).

    ``nn.SyncBatchNorm`` refuses CPU tensors; this one works on gloo, so that DDP on CPU
    normalises with the statistics of the GLOBAL batch, exactly as one process would.
    """

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"expected at least 2D input, got {x.dim()}D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training and self.track_running_stats:
            return nn.functional.batch_norm(
                x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps
            )
        from torch.distributed.nn.functional import all_reduce

        c, dims = x.shape[1], [0, *range(2, x.dim())]
        count = torch.full((1,), x.numel() / c, dtype=x.dtype, device=x.device)
        stats = all_reduce(torch.cat([x.sum(dims), (x * x).sum(dims), count]))
        n = stats[-1]
        mean, var = stats[:c] / n, stats[c : 2 * c] / n - (stats[:c] / n) ** 2
        if self.training and self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = (
                    self.momentum
                    if self.momentum is not None
                    else 1 / float(self.num_batches_tracked)
                )
                self.running_mean.mul_(1 - m).add_(m * mean)
                self.running_var.mul_(1 - m).add_(m * var * n / max(float(n) - 1, 1.0))
        shape = (1, c) + (1,) * (x.dim() - 2)
        y = (x - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        return y * self.weight.view(shape) + self.bias.view(shape) if self.affine else y


def sync_batchnorm(module: nn.Module, device: torch.device) -> nn.Module:
    """Make every BatchNorm of ``module`` use global-batch statistics under DDP."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in module.named_children():
        if isinstance(child, nn.modules.batchnorm._BatchNorm):
            new = AllReduceBatchNorm(
                child.num_features,
                child.eps,
                child.momentum,
                child.affine,
                child.track_running_stats,
            )
            if child.affine:
                new.weight, new.bias = child.weight, child.bias  # the same Parameters
            if child.track_running_stats:
                new.running_mean, new.running_var = child.running_mean, child.running_var
                new.num_batches_tracked = child.num_batches_tracked
            setattr(module, name, new)
        else:
            sync_batchnorm(child, device)
    return module


# ---------------------------------------------------------------------------------------------
# Objectives


class Objective(nn.Module):
    """The training loss of a method, ``objective(model, batch) -> scalar`` (float32).

    - ``smd``: :func:`smdnets.losses.nll` of the head's mixture at the sampled points (Eq. 8;
      L1 for the ``disparity`` output).
    - ``original``: the backbone's regression(s) vs the GT sampled at the input pixel centres:
      :func:`smdnets.losses.psm_multi_loss` (smooth-L1, deep supervision) when the backbone
      class says ``original_loss = "smooth_l1"`` (PSM/HSM), L1 on the final output otherwise
      (the U-Net); GT >= max_disp is ignored, as PSMNet does.
    - ``ce``: :func:`smdnets.losses.cost_volume_ce` on each cost-logit volume, with the same
      deep-supervision weights.

    Args:
        method: ``smd`` | ``original`` | ``ce``.
        supervision_weights: the backbone class's weights of its outputs, coarse to final.
        original_loss: the backbone class's ``original_loss``.
        selects_original: the backbone class's ``selects_original``: ask it only for the
            output the loss reads (``original`` the disparities, ``ce`` the cost logits).
        max_disp: disparity range in input px.
    """

    def __init__(
        self,
        *,
        method: str,
        max_disp: int,
        supervision_weights: tuple[float, ...] = (1.0,),
        original_loss: str = "l1",
        selects_original: bool = False,
    ) -> None:
        super().__init__()
        self.method = method
        # what the loss reads of the backbone's own outputs (all of them if it cannot select)
        wanted = "disparity" if method == "original" else "cost_logits"
        self.original_request = wanted if selects_original else True
        self.max_disp = max_disp
        self.supervision_weights = tuple(supervision_weights)
        self.original_loss = original_loss

    def forward(self, model: nn.Module, batch: dict) -> Tensor:
        from smdnets import losses

        left, right = batch["left"], batch.get("right")
        if self.method == "smd":
            params = model(left, right, batch["coords"])
            params = params.map(lambda t: t.float())
            return losses.nll(params, batch["values"].float())
        h, w = left.shape[-2:]
        stride = int(getattr(model.backbone, "stride", 1))
        out = model.backbone(
            pad_to_stride(left, stride),
            pad_to_stride(right, stride),
            original=self.original_request,
        )
        target, valid = gt_at_input(batch["disp"], batch["valid"], (h, w))
        valid = valid & (target < self.max_disp)
        if self.method == "original":
            preds = [p[..., :h, :w].float() for p in out.disparity]
            if self.original_loss == "l1":
                return losses.l1(preds[-1], target, valid)
            weights = self.supervision_weights[-len(preds) :]
            return losses.psm_multi_loss(preds, target, valid, weights=weights)
        logits = [c[..., :h, :w].float() for c in (out.cost_logits or [])]
        if not logits:
            raise ValueError("method 'ce' needs a cost volume; this backbone returned none")
        weights = self.supervision_weights[-len(logits) :]
        if len(weights) < len(logits):
            weights = (1.0,) * len(logits)
        return sum(wt * losses.cost_volume_ce(c, target, valid) for wt, c in zip(weights, logits))


def build_loss(config: ExperimentConfig) -> Objective:
    """The :class:`Objective` of ``config.model.method``."""
    from smdnets.backbones import get_backbone_class, list_backbones

    m = config.model
    cls = get_backbone_class(m.backbone)
    if m.method == "ce" and not cls.has_cost_volume:
        with_volume = [n for n in list_backbones() if get_backbone_class(n).has_cost_volume]
        raise ValueError(
            f"method 'ce' needs a cost volume; backbone {m.backbone!r} has none "
            f"(has_cost_volume is False); use one of {with_volume}"
        )
    if cls.original_loss not in ("l1", "smooth_l1"):
        raise ValueError(
            f"backbone {m.backbone!r}: original_loss must be 'l1' or 'smooth_l1', "
            f"got {cls.original_loss!r}"
        )
    return Objective(
        method=m.method,
        max_disp=m.max_disp,
        supervision_weights=cls.supervision_weights,
        original_loss=cls.original_loss,
        selects_original=bool(getattr(cls, "selects_original", False)),
    )
