"""Tensor-or-array conversions: inputs as tensors (with checks) and as zero-copy numpy views.

Internal helpers shared by the core modules (sampling, boundaries, metrics, the bench's
references); ``to_numpy`` is the one meant for users too.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "as_mask",
    "as_tensor",
    "check_2d",
    "cpu_view",
    "isfinite",
    "to_numpy",
    "valid_map",
]


def to_numpy(a, dtype=None) -> np.ndarray:
    """``a`` (a tensor, array, list or scalar) as a numpy array of ``dtype`` (None: as is).

    A tensor is detached and moved to the CPU first; a bfloat16 tensor (which numpy cannot
    hold) becomes float32.
    """
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu()
        a = (a.float() if a.dtype == torch.bfloat16 else a).numpy()
    return np.asarray(a, dtype=dtype)


def as_tensor(x, name: str) -> Tensor:
    """Convert a numpy array (or tensor) to a tensor without copying where possible."""
    if isinstance(x, Tensor):
        return x
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.array(x, copy=not x.flags.writeable))
    raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}")


#: dtypes whose CPU maps are processed through numpy views (see ``cpu_view``)
_NUMPY_DTYPES = (torch.float32, torch.float64, torch.bool, torch.uint8)


def cpu_view(t: Tensor) -> np.ndarray | None:
    """Zero-copy numpy view of a CPU tensor that autograd does not track, else None.

    Why: at one thread, numpy's comparison / ``isfinite`` / masked-reduction loops run 3-9x
    faster than torch's CPU kernels on the bool-producing ops these maps need (measured by
    ``smdnets bench --only kernels``), and OpenCV's morphology works on numpy arrays. CUDA
    tensors, other dtypes and tensors that require grad take the torch path.
    """
    if t.device.type != "cpu" or t.dtype not in _NUMPY_DTYPES:
        return None
    if t.requires_grad and torch.is_grad_enabled():
        return None
    if type(t) not in (Tensor, torch.nn.Parameter):  # traced (torch.export, ONNX) or a subclass
        return None
    return t.detach().numpy()


def isfinite(x: Tensor) -> Tensor:
    """``torch.isfinite(x)``, through a numpy view where ``cpu_view`` allows one (~20x
    faster for a 256x512 float32 map on one CPU thread): sample validation, backbone inputs."""
    a = cpu_view(x)
    return torch.isfinite(x) if a is None else torch.from_numpy(np.isfinite(a))


def valid_map(disp: Tensor, valid, name: str = "disp") -> Tensor:
    """Validity = finite GT AND the optional ``valid`` mask (same shape, bool)."""
    if not disp.is_floating_point():
        disp = disp.float()
    valid = as_mask(valid, disp, name)
    ok = isfinite(disp)
    return ok if valid is None else ok & valid


def check_2d(disp, name: str = "disp") -> Tensor:
    disp = as_tensor(disp, name)
    if disp.dim() != 2:
        raise ValueError(f"{name} must be a single (H, W) map, got shape {tuple(disp.shape)}")
    return disp


def as_mask(valid, like: Tensor, name: str = "disp") -> Tensor | None:
    """``valid`` as a bool tensor on ``like``'s device with its shape (None stays None)."""
    if valid is None:
        return None
    valid = as_tensor(valid, "valid").to(device=like.device)
    if valid.shape != like.shape:
        raise ValueError(
            f"valid must have the same shape as {name}, got {tuple(valid.shape)} "
            f"and {tuple(like.shape)}"
        )
    return valid.bool()
