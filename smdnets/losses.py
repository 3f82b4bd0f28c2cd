"""Training losses: L1, unimodal and bimodal NLL (Eq. 8), cost-volume CE, PSM smooth-L1.

Every loss returns the scalar MEAN over valid points. A point is valid when its ``valid`` mask
entry is True (``valid=None`` means all) AND its target is finite: NaN/inf targets are treated
as invalid and are removed BEFORE the loss is computed, so they never reach the value or the
gradient. An empty valid set raises ValueError (a mean over nothing has no meaning). Masks are
bool tensors of the target's shape. Units: the caller's disparity units (input pixels, or the
normalised [0, 1] range; the NLL of a Laplacian shifts by log(s) under a unit change s).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from .mixture import MixtureParams, bimodal_log_prob, laplace_log_prob

CE_KINDS = ("laplacian", "gaussian")


def _valid(target: Tensor, valid: Tensor | None, where: str) -> Tensor:
    """Bool mask of usable points: ``valid`` (if given) AND finite target; raises if empty."""
    if not isinstance(target, Tensor):
        raise TypeError(f"{where}: target must be a torch.Tensor, got {type(target).__name__}")
    mask = torch.isfinite(target)
    if valid is not None:
        if not isinstance(valid, Tensor) or valid.dtype != torch.bool:
            kind = valid.dtype if isinstance(valid, Tensor) else type(valid).__name__
            raise TypeError(f"{where}: valid must be a bool tensor (e.g. gt > 0), got {kind}")
        if valid.shape != target.shape:
            raise ValueError(
                f"{where}: valid mask shape {tuple(valid.shape)} must equal the target shape "
                f"{tuple(target.shape)}"
            )
        mask = mask & valid
    if not bool(mask.any()):
        raise ValueError(
            f"{where}: no valid target points (the valid mask is empty or every target is "
            "NaN/inf); skip this sample or check the ground truth and its mask"
        )
    return mask


def _same_shape(where: str, target: Tensor, **tensors: Tensor) -> None:
    for name, t in tensors.items():
        if t.shape != target.shape:
            raise ValueError(
                f"{where}: {name} shape {tuple(t.shape)} must equal the target shape "
                f"{tuple(target.shape)}"
            )


def l1(pred: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean absolute error over valid points (the "disparity" output's loss, Table 1).

    Args:
        pred, target: (...) disparities (same units); valid: (...) bool or None.
    """
    _same_shape("l1", target, pred=pred)
    m = _valid(target, valid, "l1")
    return (pred[m] - target[m]).abs().mean()


def smooth_l1(pred: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean smooth-L1 (Huber, beta = 1 px) over valid points, as in PSMNet's training loss.

    Args:
        pred, target: (...) disparities in pixels; valid: (...) bool or None.
    """
    _same_shape("smooth_l1", target, pred=pred)
    m = _valid(target, valid, "smooth_l1")
    return F.smooth_l1_loss(pred[m], target[m], beta=1.0, reduction="mean")


def psm_multi_loss(
    preds: Sequence[Tensor],
    target: Tensor,
    valid: Tensor | None = None,
    weights: Sequence[float] = (0.5, 0.7, 1.0),
) -> Tensor:
    """PSMNet's stacked-hourglass loss: ``sum_i weights[i] * smooth_l1(preds[i], target)``.

    Args:
        preds: outputs (B, H, W) of the hourglasses, first to last (last = final estimate).
        target: (B, H, W) disparities in pixels; valid: (B, H, W) bool or None.
        weights: one weight per prediction (PSMNet: 0.5, 0.7, 1.0).
    """
    if len(preds) != len(weights):
        raise ValueError(
            f"psm_multi_loss: got {len(preds)} predictions but {len(weights)} weights; "
            "pass one weight per hourglass output"
        )
    return sum(w * smooth_l1(p, target, valid) for w, p in zip(weights, preds))


def unimodal_nll(mu: Tensor, b: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean NLL of a Laplacian, ``log(2 b) + |d - mu| / b`` over valid points (Eq. 8).

    Args:
        mu, b: (...) mean and scale (> 0) of the predicted Laplacian; target: (...) GT
        disparities d (same units); valid: (...) bool or None.
    """
    _same_shape("unimodal_nll", target, mu=mu, b=b)
    m = _valid(target, valid, "unimodal_nll")
    return -laplace_log_prob(target[m], mu[m], b[m]).mean()


def bimodal_nll(params: MixtureParams, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean NLL of the bimodal Laplacian mixture (Eqs. 4 and 8) over valid points.

    Args:
        params: bimodal MixtureParams with fields of the target's shape (...).
        target: (...) GT disparities (same units); valid: (...) bool or None.
    """
    if not isinstance(params, MixtureParams) or params.kind != "bimodal":
        got = params.kind if isinstance(params, MixtureParams) else type(params).__name__
        raise ValueError(f"bimodal_nll needs a bimodal MixtureParams, got {got}")
    _same_shape("bimodal_nll", target, mu1=params.mu1)
    m = _valid(target, valid, "bimodal_nll")
    return -bimodal_log_prob(target[m], params.map(lambda t: t[m])).mean()


def nll(params: MixtureParams, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Loss of an SMD head output by kind: L1 ("disparity"), Laplacian or bimodal NLL (Eq. 8).

    Args:
        params: MixtureParams (...); target: (...) GT disparities; valid: (...) bool or None.
    """
    if not isinstance(params, MixtureParams):
        raise TypeError(f"nll needs a MixtureParams, got {type(params).__name__}")
    if params.kind == "disparity":
        return l1(params.mu1, target, valid)
    if params.kind == "unimodal":
        return unimodal_nll(params.mu1, params.b1, target, valid)
    return bimodal_nll(params, target, valid)


def cost_volume_target(
    target: Tensor, num_bins: int, sigma: float = 1.0, kind: str = "laplacian"
) -> Tensor:
    """Discretised target distribution over disparity bins 0..D-1 (Chen et al. 2019).

    ``q_k ∝ exp(-|k - d| / sigma)`` ("laplacian") or ``exp(-(k - d)^2 / (2 sigma^2))``
    ("gaussian"), normalised over the bins.

    Args:
        target: (B, H, W) GT disparities d in pixels (finite); num_bins: D; sigma: width in px.
    Returns:
        (B, D, H, W) distribution summing to 1 over dim 1.
    """
    if kind not in CE_KINDS:
        raise ValueError(f"unknown target kind {kind!r}; valid kinds are {list(CE_KINDS)}")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 px, got {sigma}")
    return (
        _target_rows(target.reshape(-1), num_bins, sigma, kind)
        .view(*target.shape, num_bins)
        .movedim(-1, 1)
    )


def _target_rows(target: Tensor, num_bins: int, sigma: float, kind: str) -> Tensor:
    """(N, D) target distributions of N disparities: the softmax runs along the contiguous
    last axis (faster on CPU than along dim 1 of a (N, D, 1, 1) volume; the ce loss 1.1x)."""
    bins = torch.arange(num_bins, dtype=target.dtype, device=target.device)
    diff = bins - target.unsqueeze(-1)
    logits = -diff.abs() / sigma if kind == "laplacian" else -0.5 * (diff / sigma) ** 2
    return torch.softmax(logits, dim=-1)


def cost_volume_ce(
    logits: Tensor,
    target: Tensor,
    valid: Tensor | None = None,
    sigma: float = 1.0,
    kind: str = "laplacian",
) -> Tensor:
    """Cross-entropy between a cost volume and a unimodal target over disparity bins ("CE").

    Chen et al. 2019 ("Over-smoothing"): loss = mean over valid pixels of
    ``-sum_k q_k log softmax(logits)_k``, q from :func:`cost_volume_target`. Pixels whose
    target lies outside the bin range [0, D - 1] are treated as invalid (as PSMNet masks
    ``d < max_disp``).

    Args:
        logits: (B, D, H, W) scores over integer disparity bins 0..D-1 (input px).
        target: (B, H, W) GT disparities in px; valid: (B, H, W) bool or None.
        sigma: target width in px; kind: "laplacian" or "gaussian".
    """
    if logits.dim() != 4 or target.dim() != 3:
        raise ValueError(
            f"cost_volume_ce: logits must be (B, D, H, W) and target (B, H, W), got "
            f"{tuple(logits.shape)} and {tuple(target.shape)}"
        )
    if logits.shape[:1] + logits.shape[2:] != target.shape:
        raise ValueError(
            f"cost_volume_ce: logits {tuple(logits.shape)} and target {tuple(target.shape)} "
            "must share B, H, W"
        )
    d = logits.shape[1]
    in_range = (target >= 0) & (target <= d - 1)  # NaN compares False: excluded too
    m = _valid(target, in_range if valid is None else valid & in_range, "cost_volume_ce")
    logp = torch.log_softmax(logits.movedim(1, -1)[m], dim=-1)  # (N, D)
    if kind not in CE_KINDS:
        raise ValueError(f"unknown target kind {kind!r}; valid kinds are {list(CE_KINDS)}")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 px, got {sigma}")
    q = _target_rows(target[m], d, sigma, kind)  # (N, D)
    return -(q * logp).sum(-1).mean()


__all__ = [
    "CE_KINDS",
    "bimodal_nll",
    "cost_volume_ce",
    "cost_volume_target",
    "l1",
    "nll",
    "psm_multi_loss",
    "smooth_l1",
    "unimodal_nll",
]
