"""Checkpoints that survive crashes: atomic writes, integrity digests, clear load errors.

A checkpoint is a plain ``torch.save`` dict (readable with ``torch.load``) holding at least
``format``, ``digest`` and whatever the caller stores (train.py: model, optimizer, scheduler,
step, config, rng). Guarantees:

- **Atomic**: written through :func:`smdnets.files.atomic_write` (a temporary name in the SAME
  folder, flushed and fsynced, then ``os.replace``-d over the target, and the folder fsynced). A
  crash or SIGKILL at any moment leaves either the previous checkpoint or the new one, never a
  half-written file; a temporary file a killed writer left behind is deleted by the next save.
- **Verified**: ``digest`` is a sha256 over every tensor's bytes and every other value, computed
  before saving and checked on load, so a truncated or bit-flipped file is rejected (torch's zip
  reader loads a flipped tensor byte silently).
- **Compatible**: :func:`check_config` compares the stored config with the requested one and
  names the differing keys (a PSM checkpoint is refused by a U-Net config, bimodal by unimodal).

Loading uses ``torch.load(weights_only=True)``: a checkpoint cannot run code when opened.
"""

from __future__ import annotations

import collections
import hashlib
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from smdnets.files import atomic_write

__all__ = [
    "CheckpointError",
    "FORMAT",
    "MODEL_KEYS",
    "check_config",
    "load_checkpoint",
    "load_model_state",
    "save_checkpoint",
]

FORMAT = "smdnets-checkpoint-v1"
#: Config keys that decide the architecture: a checkpoint only loads into the same values.
MODEL_KEYS = (
    "model.backbone",
    "model.width",
    "model.mode",
    "model.method",
    "model.output",
    "model.max_disp",
    "model.head_hidden",
    "model.scale_floor",
    "model.scale_map",
)


class CheckpointError(ValueError):
    """A checkpoint file is truncated, corrupt, of an unknown format or incompatible."""


def _digest(obj: Any) -> str:
    """sha256 over a nested structure of dicts/lists/tensors/arrays/scalars (order-sensitive)."""
    h = hashlib.sha256()

    def visit(x: Any) -> None:
        if isinstance(x, torch.Tensor):
            t = x.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            if t.numel():
                h.update(t.reshape(-1).view(torch.uint8).numpy().data)
        elif isinstance(x, np.ndarray):
            h.update(f"A{x.dtype}{x.shape}".encode())
            h.update(np.ascontiguousarray(x).data)
        elif isinstance(x, dict):
            h.update(f"D{len(x)}".encode())
            for k, v in x.items():
                visit(k)
                visit(v)
        elif isinstance(x, list | tuple):
            h.update(f"L{len(x)}".encode())
            for v in x:
                visit(v)
        else:
            h.update(f"S{type(x).__name__}:{x!r};".encode())

    visit(obj)
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Atomically save ``state`` (a dict of tensors, numbers, strings, lists) with a digest."""
    if not isinstance(state, dict):
        raise TypeError(f"state must be a dict, got {type(state).__name__}")
    payload = {k: v for k, v in state.items() if k not in ("format", "digest")}
    full = {"format": FORMAT, "digest": _digest(payload), **payload}
    # writers of one checkpoint are serialised (rank 0 under the run lock): a temporary file
    # beside it is what a killed writer left (up to the model's size), so it is deleted
    return atomic_write(path, lambda f: torch.save(full, f), remove_stale=True)


def load_checkpoint(
    path: str | os.PathLike,
    *,
    map_location: str | torch.device = "cpu",
    config: Any = None,
    keys: tuple[str, ...] = MODEL_KEYS,
) -> dict[str, Any]:
    """Load and verify a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the checkpoint file.
        map_location: where tensors go (default CPU).
        config: optional ExperimentConfig (or its ``to_dict``); the stored config must agree
            on ``keys`` (see :func:`check_config`).
    Raises:
        FileNotFoundError: no file. CheckpointError (a ValueError): truncated, corrupt,
        not an smdnets checkpoint, or trained with another architecture.
    """
    from smdnets.engine.runtime import check_device

    path = Path(path)
    if not isinstance(map_location, dict | type(None)) and not callable(map_location):
        check_device(map_location)  # a missing device is not a corrupt checkpoint
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    size = path.stat().st_size
    try:
        with torch.serialization.safe_globals([collections.Counter]):
            state = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, pickle.UnpicklingError, OSError) as exc:
        raise CheckpointError(
            f"checkpoint {path} ({size} bytes) is truncated or corrupt and cannot be read "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); delete it "
            "to retrain, or restore a good copy"
        ) from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(
            f"{path} is not an smdnets checkpoint (format {found!r}, expected {FORMAT!r}); "
            "official SMD-Nets weights need the converter, plain state dicts load_state_dict"
        )
    payload = {k: v for k, v in state.items() if k not in ("format", "digest")}
    if _digest(payload) != state.get("digest"):
        raise CheckpointError(
            f"checkpoint {path} is corrupt: its content does not match the stored sha256 digest "
            "(a damaged disk or copy); delete it to retrain, or restore a good copy"
        )
    if config is not None:
        check_config(state.get("config"), config, keys=keys, where=str(path))
    return payload


def _flat(config: Any) -> dict[str, Any]:
    if config is None:
        return {}
    if not isinstance(config, dict):
        from smdnets.engine.config import to_dict

        config = to_dict(config)
    out = {}
    for section, values in config.items():
        if isinstance(values, dict):
            out.update({f"{section}.{k}": v for k, v in values.items()})
        else:
            out[section] = values
    return out


def check_config(
    stored: Any, requested: Any, *, keys: tuple[str, ...] = MODEL_KEYS, where: str = "checkpoint"
) -> None:
    """Raise CheckpointError if ``stored`` and ``requested`` configs differ on any of ``keys``.

    Both may be ExperimentConfig objects or their nested dicts; tuples and lists compare equal.
    """
    if stored is None:
        raise CheckpointError(f"{where} stores no config; it cannot be checked against this run")
    a, b = _flat(stored), _flat(requested)
    norm = lambda v: list(v) if isinstance(v, tuple | list) else v  # noqa: E731
    diff = [k for k in keys if norm(a.get(k)) != norm(b.get(k))]
    if diff:
        lines = ", ".join(f"{k}: stored {a.get(k)!r} vs requested {b.get(k)!r}" for k in diff)
        raise CheckpointError(
            f"{where} was made with another configuration ({lines}); use a checkpoint of "
            "this architecture/run or a new run directory"
        )


def load_model_state(model: torch.nn.Module, state_dict: dict[str, Any]) -> None:
    """``model.load_state_dict(strict=True)`` with an error that names the mismatch."""
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        own = model.state_dict()
        missing = [k for k in own if k not in state_dict]
        extra = [k for k in state_dict if k not in own]
        shapes = [
            f"{k} {tuple(state_dict[k].shape)} vs {tuple(v.shape)}"
            for k, v in own.items()
            if k in state_dict
            and hasattr(state_dict[k], "shape")
            and state_dict[k].shape != v.shape
        ]
        raise CheckpointError(
            "checkpoint weights do not fit this model (another backbone, width, output or "
            f"max_disp?): {len(missing)} missing keys {missing[:3]}, {len(extra)} unexpected "
            f"keys {extra[:3]}, {len(shapes)} shape mismatches {shapes[:3]}"
        ) from exc
