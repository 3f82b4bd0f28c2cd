"""Numeric precision of inference: float32 (the default, as the official code) or bfloat16.

``bfloat16`` is an opt-in speed/accuracy trade: the backbone runs under
:func:`torch.autocast` (convolutions and matmuls in bfloat16, on oneDNN AMX / AVX512-BF16
kernels on CPUs that have them, tensor cores on CUDA) and the SMD head's hidden layers run in
bfloat16 (:meth:`smdnets.head.SMDHead.raw`); the head's last layer, the sigmoid, the mixture
parameters, the entropy and the bilinear feature lookup stay in float32, so that neither the
disparity (8-bit mantissa: ~1 px steps at 256 px) nor the query coordinates are quantized.
The outputs differ from float32 by bfloat16 rounding: ``smdnets bench --only precision``
measures what that changes on a trained model (the metrics, the disparity per pixel) and
``--only full_predict`` / ``--only full_train`` what it saves.

On a CPU without native bfloat16 (no AVX512-BF16 / AMX) the bfloat16 kernels are emulated and
usually slower than float32: :func:`native_bf16` says which case applies.
"""

from __future__ import annotations

from contextlib import nullcontext

import torch

__all__ = ["PRECISIONS", "backbone_autocast", "check_precision", "native_bf16"]

#: Accepted values of the ``precision`` arguments (``SMDNet.predict``, ``smdnets predict``).
PRECISIONS = ("float32", "bfloat16")
_ALIASES = {"fp32": "float32", "bf16": "bfloat16"}


def check_precision(precision: str) -> str:
    """The canonical name of ``precision`` (``"fp32"``/``"bf16"`` accepted), or a clear error.

    Args:
        precision: one of :data:`PRECISIONS` or an alias (``"fp32"``, ``"bf16"``).

    Returns:
        ``"float32"`` or ``"bfloat16"``.

    Raises:
        ValueError: any other value (the message lists the valid ones).
    """
    name = _ALIASES.get(precision, precision) if isinstance(precision, str) else precision
    if name not in PRECISIONS:
        raise ValueError(
            f"unknown precision {precision!r}; valid ones are {PRECISIONS} "
            f"(or the aliases {sorted(_ALIASES)})"
        )
    return name


def backbone_autocast(device: torch.device | str, precision: str):
    """The context the backbone runs in: autocast to bfloat16, or nothing for float32.

    Args:
        device: the model's device (its type picks the autocast backend: "cpu" or "cuda").
        precision: see :func:`check_precision`.

    Returns:
        a context manager.
    """
    if check_precision(precision) == "float32":
        return nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` runs bfloat16 matmuls natively (CPU: AVX512-BF16 or AMX; CUDA: sm80+).

    Args:
        device: "cpu" or a CUDA device.

    Returns:
        True when bfloat16 kernels are native (and so faster than float32), else False.
    """
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    # private probes of torch.cpu (present since torch 2.3); a missing one counts as "no"
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in checks)
