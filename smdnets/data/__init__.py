"""Datasets, the common sample type, file I/O and downloads.

Create any dataset by name::

    from smdnets.data import create_dataset, list_datasets
    ds = create_dataset("middlebury", "/data/middlebury2014", "trainingQ")
    sample = ds[0]          # smdnets.data.StereoSample

Names: ``unrealstereo4k`` (also reads the synthetic benchmark written in its layout),
``kitti2015``, ``kitti2012``, ``middlebury`` (MiddEval3), ``eth3d`` and ``synthetic``
(registered by :mod:`smdnets.data.synthetic`). New datasets register with
:func:`register_dataset`.
"""

from __future__ import annotations

from collections.abc import Callable

from torch.utils.data import Dataset

_REGISTRY: dict[str, Callable[..., Dataset]] = {}


def register_dataset(name: str) -> Callable:
    """Decorator registering a dataset class or factory ``f(root, split, **kw)`` under ``name``."""
    key = name.lower()

    def decorator(factory: Callable[..., Dataset]) -> Callable[..., Dataset]:
        if key in _REGISTRY and _REGISTRY[key] is not factory:
            raise ValueError(f"dataset name {name!r} is already registered")
        _REGISTRY[key] = factory
        return factory

    return decorator


def list_datasets() -> list[str]:
    """Sorted names accepted by :func:`create_dataset`."""
    return sorted(_REGISTRY)


def create_dataset(name: str, root, split: str | None = None, **kwargs) -> Dataset:
    """Instantiate the dataset registered as ``name`` (case-insensitive).

    Args:
        name: one of :func:`list_datasets`.
        root: dataset root folder (see each loader for the expected layout).
        split: split name (e.g. ``"train"``, ``"val"``, ``"trainingQ"``); None = the loader's
            default.
        **kwargs: loader-specific keyword arguments.
    Raises:
        ValueError: unknown name (the message lists the valid names).
    """
    key = name.lower()
    if key not in _REGISTRY:
        raise ValueError(f"unknown dataset {name!r}; valid names: {', '.join(list_datasets())}")
    factory = _REGISTRY[key]
    return factory(root, **kwargs) if split is None else factory(root, split, **kwargs)


# The loaders register themselves on import; they need the registry defined above.
# synthetic.py (the synthetic benchmark) registers "synthetic" as an UnrealStereo4K subclass.
from . import eth3d, folder, kitti, middlebury, synthetic, unrealstereo4k  # noqa: E402
from .eth3d import ETH3D  # noqa: E402
from .folder import FolderStereo  # noqa: E402
from .io import (  # noqa: E402
    read_calib,
    read_disparity,
    read_image,
    read_pfm,
    write_kitti_png,
    write_pfm,
)
from .kitti import KITTI, instance_edges  # noqa: E402
from .middlebury import Middlebury  # noqa: E402
from .sample import StereoSample, check_pair, collate  # noqa: E402
from .unrealstereo4k import UnrealStereo4K, read_split_file  # noqa: E402

__all__ = [
    "ETH3D",
    "FolderStereo",
    "KITTI",
    "Middlebury",
    "StereoSample",
    "UnrealStereo4K",
    "check_pair",
    "collate",
    "create_dataset",
    "eth3d",
    "folder",
    "instance_edges",
    "kitti",
    "list_datasets",
    "middlebury",
    "read_calib",
    "read_disparity",
    "read_image",
    "read_pfm",
    "read_split_file",
    "register_dataset",
    "synthetic",
    "unrealstereo4k",
    "write_kitti_png",
    "write_pfm",
]
