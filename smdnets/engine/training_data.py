"""What a run reads: its data root, the dataset of a split, and the training stream.

- :func:`build_dataset`: the dataset of a split; with ``train=True`` the training pipeline
  (crop at GT resolution, augmentation, flips, optional GT subsampling, point sampling), each
  item drawn with its own seeded generator (:class:`TrainItems`).
- :class:`ResumableSampler`: the seeded, resumable, rank-sharded stream of training draws.
- :func:`data_root`: where a config's data lives (``data.root`` or the generated store).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch
from torch import Tensor
from torch.utils.data import Dataset, Sampler

from smdnets.engine.config import ExperimentConfig

__all__ = [
    "LowResGT",
    "ResumableSampler",
    "TrainItems",
    "build_dataset",
    "build_train_transforms",
    "data_root",
    "gt_at_input",
    "item_seed",
]


def data_root(config: ExperimentConfig) -> Path:
    """``data.root``, else ``$SMDNETS_DATA/<dataset>-<profile>`` (or ``./data/...``).

    Synthetic data for a ``model.mode`` other than binocular get their own folder (``-<mode>``),
    because a synthetic root holds one mode.
    """
    d = config.data
    if d.root is not None:
        return Path(d.root)
    name = f"{d.dataset}-{config.profile}"
    if d.dataset == "synthetic" and config.model.mode != "binocular":
        name += f"-{config.model.mode}"
    return Path(os.environ.get("SMDNETS_DATA") or "data") / name


def _base_dataset(config: ExperimentConfig, split: str, *, train: bool = False) -> Dataset:
    from smdnets.data import create_dataset

    d = config.data
    root = data_root(config)
    kwargs: dict = {}
    if d.dataset == "synthetic":
        # Generated on first use (atomic, resumable); the data seed is fixed so that training
        # seeds share one benchmark.
        profile = config.profile if config.profile in ("tiny", "cpu", "paper") else "cpu"
        kwargs = {"profile": profile, "mode": config.model.mode}
        if train:  # TrainItems drops nocc: do not compute it (a left-right check per item)
            kwargs["nocc"] = False
    elif d.dataset == "unrealstereo4k":
        mode = config.model.mode
        kwargs = {"grey": mode == "active", "require_right": mode != "monocular"}
    if d.input_scale != 1.0:
        kwargs["input_scale"] = d.input_scale
    return create_dataset(d.dataset, root, split, **kwargs)


def gt_at_input(disp: Tensor, valid: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """GT nearest-sampled at the centres of an (h, w) input grid (half-pixel convention).

    Input pixel (i, j) has its centre at GT coordinates ((j + 0.5) W / w, (i + 0.5) H / h);
    the GT pixel containing it is ``floor`` of that. Works on (H, W) or (B, H, W).
    """
    H, W = disp.shape[-2:]
    h, w = size
    rows = ((torch.arange(h, device=disp.device) + 0.5) * (H / h)).floor().long().clamp_(max=H - 1)
    cols = ((torch.arange(w, device=disp.device) + 0.5) * (W / w)).floor().long().clamp_(max=W - 1)
    return disp[..., rows[:, None], cols], valid[..., rows[:, None], cols]


def item_seed(seed: int, draw: int) -> int:
    """A 63-bit seed for the ``draw``-th item of a run (splitmix-style mixing of two ints)."""
    x = (int(seed) * 0x9E3779B97F4A7C15 + int(draw) * 0xBF58476D1CE4E5B9 + 1) % (1 << 64)
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) % (1 << 64)
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) % (1 << 64)
    return (x ^ (x >> 31)) >> 1


class TrainItems(Dataset):
    """Training view of a dataset: crop, augment, flip, (low-res GT), sample N points.

    Indexed by ``(index, draw)`` (from :class:`ResumableSampler`) or by a plain
    ``index`` (then ``draw = index``). Every random choice of an item comes from a generator
    seeded by ``(seed, draw)``, so an item does not depend on the worker that loads it or on
    what was drawn before: a resumed run draws exactly the batches of an uninterrupted one.
    """

    def __init__(self, dataset: Dataset, *, transforms: list, seed: int) -> None:
        self.dataset = dataset
        self.transforms = list(transforms)
        self.seed = int(seed)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        index, draw = key if isinstance(key, tuple) else (key, key)
        generator = torch.Generator().manual_seed(item_seed(self.seed, draw))
        sample = self.dataset[int(index)]
        for transform in self.transforms:
            sample = transform(sample, generator=generator)
        # Training reads images, GT and points only; optional maps that some transforms drop
        # (a flip-swap drops nocc/edges) would make a batch of mixed None/tensor uncollatable.
        return dataclasses.replace(
            sample, disp_right=None, valid_right=None, nocc=None, edges=None, calib=None
        )


class LowResGT:
    """Replace the GT by its nearest samples at the input pixel centres (Table 3, "low")."""

    def __call__(self, sample, generator=None):
        disp, valid = gt_at_input(sample.disp, sample.valid, tuple(sample.left.shape[-2:]))
        # The other GT maps are not needed after this point; dropping them keeps shapes coherent.
        return dataclasses.replace(
            sample,
            disp=disp,
            valid=valid,
            disp_right=None,
            valid_right=None,
            nocc=None,
            edges=None,
            scale=1.0,
        )


def build_train_transforms(config: ExperimentConfig) -> list:
    """The training transforms of ``config`` in order (see :class:`TrainItems`)."""
    from smdnets.data import transforms as T

    d, s = config.data, config.sampling
    out = [T.RandomCrop(tuple(d.crop))]
    if d.augment:
        out.append(T.ChromaticAugment())
    if d.flip:
        out.append(T.HorizontalFlipSwap())
    if d.vflip:
        out.append(T.VerticalFlip())
    if d.gt_resolution == "low":
        out.append(LowResGT())
    out.append(T.SamplePoints(n=s.n_points, method=s.method, rho=s.rho, threshold=s.threshold))
    return out


def build_dataset(config: ExperimentConfig, split: str | None = None, *, train: bool = False):
    """The dataset of ``split`` (default: train split if ``train`` else the test split).

    ``train=False``: full images and GT, no randomness (for ``evaluate``). ``train=True``: a
    :class:`TrainItems` with the training transforms, seeded by ``config.optim.seed``.
    """
    d = config.data
    split = split or (d.train_split if train else d.test_split)
    base = _base_dataset(config, split, train=train)
    if not train:
        return base
    return TrainItems(base, transforms=build_train_transforms(config), seed=config.optim.seed)


class ResumableSampler(Sampler):
    """Infinite, stateless-by-position stream of ``(index, draw)`` keys for one DDP rank.

    Draw k (k = 0, 1, ...) of the global stream is item ``perm_e[k % n]`` of epoch
    ``e = k // n``, ``perm_e = randperm(n)`` seeded by ``(seed, e)``. Global step s consumes
    draws ``[s B, (s + 1) B)``; rank r of W takes the r-th contiguous slice of B / W of them.
    """

    def __init__(
        self,
        n: int,
        *,
        batch_size: int,
        seed: int,
        start_step: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if n <= 0:
            raise ValueError("the training dataset is empty")
        self.n, self.batch, self.seed = n, batch_size, seed
        self.start, self.rank, self.world = start_step, rank, world_size
        self.local = batch_size // world_size

    def permutation(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(item_seed(self.seed, -1 - epoch))
        return torch.randperm(self.n, generator=g)

    def __iter__(self):
        step, epoch, perm = self.start, -1, None
        while True:
            first = step * self.batch + self.rank * self.local
            for draw in range(first, first + self.local):
                if draw // self.n != epoch:
                    epoch = draw // self.n
                    perm = self.permutation(epoch)
                yield int(perm[draw % self.n]), draw
            step += 1
