"""Tensor-or-array inputs as numpy: the one conversion the plotting and analysis helpers use."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["to_numpy"]


def to_numpy(a, dtype=None) -> np.ndarray:
    """``a`` (a tensor, array, list or scalar) as a numpy array of ``dtype`` (None: as is).

    A tensor is detached and moved to the CPU first; a bfloat16 tensor (which numpy cannot
    hold) becomes float32.
    """
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu()
        a = (a.float() if a.dtype == torch.bfloat16 else a).numpy()
    return np.asarray(a, dtype=dtype)
