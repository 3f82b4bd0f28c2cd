"""An inference copy of a backbone: batch norm folded into its convolutions, 3D convolutions in
channels-last layout.

In eval mode a batch norm after a bias-free convolution is an affine map per output channel, so
it folds into the convolution's weight and bias: ``W' = W g / sqrt(v + eps)``,
``b' = beta + (b - m) g / sqrt(v + eps)`` (running mean m and variance v, weight g, bias beta;
:func:`torch.nn.utils.fusion.fuse_conv_bn_eval`). The folded network computes the same function up
to float rounding (relative differences ~1e-6 in float32) and saves the normalisation passes over
PSMNet's cost volumes; under bfloat16 autocast it also saves the float32 round trip of every batch
norm. 3D convolution weights are stored channels-last (``torch.channels_last_3d``), so oneDNN
keeps the cost volume in that layout from layer to layer instead of reordering it at each
convolution.

:func:`inference_copy` never changes the module it is given; :class:`InferenceCache` keeps one
copy per model and rebuilds it when any parameter or buffer changes (a training step, a loaded
state dict, a move to another device). Used by :meth:`smdnets.model.SMDNet.predict`; training
always runs the original modules.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = [
    "InferenceCache",
    "channels_last_3d",
    "fold_batchnorm",
    "inference_copy",
    "prefers_channels_last",
    "state_key",
]

_CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d)
_TRANSPOSED = (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)


def _foldable(conv: nn.Module, bn: nn.Module) -> bool:
    """A convolution followed by a batch norm over its output channels with running stats."""
    if not isinstance(conv, _CONVS + _TRANSPOSED):
        return False
    if not isinstance(bn, nn.modules.batchnorm._BatchNorm) or bn.running_mean is None:
        return False
    return bn.num_features == conv.out_channels and bn.affine


def fold_batchnorm(module: nn.Module) -> int:
    """Fold, IN PLACE, every batch norm that directly follows a convolution inside an
    ``nn.Sequential`` of ``module`` (eval mode; the batch norm becomes ``nn.Identity``).

    Args:
        module: a module in eval mode (batch norm with running statistics).

    Returns:
        the number of folded pairs.

    Raises:
        ValueError: ``module`` is in training mode (batch norm then uses batch statistics).
    """
    if any(m.training for m in module.modules()):
        raise ValueError("fold_batchnorm needs a module in eval mode; call .eval() first")
    folded = 0
    for seq in module.modules():
        if not isinstance(seq, nn.Sequential):
            continue
        names = list(seq._modules)
        for first, second in zip(names, names[1:]):
            conv, bn = seq._modules[first], seq._modules[second]
            if _foldable(conv, bn):
                transpose = isinstance(conv, _TRANSPOSED)
                seq._modules[first] = fuse_conv_bn_eval(conv, bn, transpose=transpose)
                seq._modules[second] = nn.Identity()
                folded += 1
    return folded


def inference_copy(module: nn.Module) -> nn.Module:
    """A deep copy of ``module`` for inference: eval mode, no gradients, batch norm folded
    (:func:`fold_batchnorm`) and, on CPU, 3D convolution weights in ``torch.channels_last_3d``
    (measured on oneDNN only; CUDA copies keep the default layout).

    Args:
        module: any module (left unchanged, in whatever mode it was).

    Returns:
        the copy (same device and dtype), whose outputs equal ``module.eval()``'s up to float
        rounding.
    """
    with torch.no_grad():
        fast = copy.deepcopy(module).eval()
        fold_batchnorm(fast)
        if all(prefers_channels_last(p.device) for p in fast.parameters()):
            channels_last_3d(fast)
    fast.requires_grad_(False)
    return fast


def prefers_channels_last(device: str | torch.device) -> bool:
    """Whether convolution weights are stored channels-last on ``device``: the one decision of
    the layout (training models, :func:`smdnets.engine.builders.build_model`, and inference
    copies, :func:`inference_copy`). CPU only: the layout was measured on oneDNN, not on
    cuDNN."""
    return torch.device(device).type == "cpu"


def channels_last_3d(module: nn.Module) -> int:
    """Store, IN PLACE, every 3D (transposed) convolution weight of ``module`` in
    ``torch.channels_last_3d`` layout (same values; the activations then follow that layout).

    On CPU (oneDNN) this spares the reorder of every cost volume at every 3D convolution:
    PSMNet's full-width training step takes ~20 % less time, its eval-mode forward ~20 % less.
    Call it before the optimizer is built, so that its state takes the same layout.

    Args:
        module: any module.

    Returns:
        the number of weights converted.
    """
    n = 0
    for m in module.modules():
        if isinstance(m, nn.Conv3d | nn.ConvTranspose3d):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last_3d)
            n += 1
    return n


def state_key(module: nn.Module) -> tuple:
    """What identifies the state of ``module``'s parameters and buffers: each tensor's storage,
    version counter (bumped by every in-place update, e.g. an optimizer step or
    ``load_state_dict``), dtype and device."""
    return tuple(
        (name, t.data_ptr(), t._version, t.dtype, t.device)
        for name, t in module.state_dict(keep_vars=True).items()
    )


class InferenceCache:
    """One :func:`inference_copy` of a module, rebuilt when the module's state changes.

    Kept outside ``nn.Module`` attributes (it is not a submodule: no state-dict entries, no
    ``.to()`` or ``.parameters()`` traversal).
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._copy: nn.Module | None = None

    def get(self, module: nn.Module) -> nn.Module:
        """The inference copy of ``module`` in its current state."""
        key = state_key(module)
        if self._copy is None or key != self._key:
            self._copy, self._key = inference_copy(module), key
        return self._copy
