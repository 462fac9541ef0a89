"""The training batches: which samples every step draws, and what augmentation makes of them.

The batch of step ``s`` (dataset indices and augmentation seeds) is a pure function of (seed, s): a resumed run
draws the same batches as an uninterrupted one, and under DistributedDataParallel the ranks' batches are
slices of the batch one process would draw with ``batch_size x world``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..data.augment import PhotometricAugmentation, random_geometric
from .config import AugmentConfig

__all__ = ["step_batch", "StepBatches", "AugmentedPairs"]


def step_batch(length: int, batch: int, seed: int, step: int, rank: int = 0, world: int = 1) -> list[tuple[int, int]]:
    """The (dataset index, augmentation seed) pairs of ``rank`` at ``step``: the global batch of
    ``batch * world`` samples is a pure function of (seed, step), and rank r takes its r-th slice."""
    rng = np.random.default_rng([seed, step, 0])
    idx = rng.integers(0, length, size=batch * world)
    seeds = rng.integers(0, 2**31, size=batch * world)
    part = slice(rank * batch, (rank + 1) * batch)
    return [(int(i), int(s)) for i, s in zip(idx[part], seeds[part])]


class StepBatches(Sampler):
    """Yields :func:`step_batch` for every step in [start, stop)."""

    def __init__(self, length: int, batch: int, seed: int, start: int, stop: int, rank: int, world: int) -> None:
        self.args = (length, batch, seed)
        self.start, self.stop, self.rank, self.world = start, stop, rank, world

    def __iter__(self):
        for step in range(self.start, self.stop):
            yield step_batch(*self.args, step, self.rank, self.world)

    def __len__(self) -> int:
        return self.stop - self.start


class AugmentedPairs(Dataset):
    """Training view of a dataset: geometric augmentation, then the photometric one (what the network sees,
    ``net_images``), both seeded by the sample's own seed (the second item of a :func:`step_batch` pair).

    With ``targets``, every item also has ``flow`` (2, H, W) px and ``valid`` (1, H, W) float: the sample's own
    flow, transformed with its frames, or zeros and nothing valid for a sample without one (so that parts with
    and without targets share a batch).

    Args:
        dataset: the training pairs.
        augment: the configuration's ``augment`` section (:class:`nccflow.training.config.AugmentConfig`).
        targets: pass the samples' flows on (``data.flow_targets``).
    """

    def __init__(self, dataset: Dataset, augment: AugmentConfig, targets: bool = False) -> None:
        self.dataset, self.augment, self.targets = dataset, augment, targets
        self.photometric = PhotometricAugmentation(augment.photometric_options) if augment.photometric else None

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item):
        index, seed = item
        sample = random_geometric(self.dataset[index], self.augment.geometric, np.random.default_rng(seed))
        out = {"images": sample["images"]}
        if self.photometric is not None:
            a, b = self.photometric(sample["images"][0:1], sample["images"][1:2], torch.Generator().manual_seed(seed))
            out["net_images"] = torch.cat([a, b])
        if self.targets:
            images = sample["images"]
            flow = sample.get("flow")
            if flow is None:
                out["flow"] = images.new_zeros(2, *images.shape[-2:])
                out["valid"] = images.new_zeros(1, *images.shape[-2:])
            else:
                valid = sample.get("valid")
                out["flow"] = flow.float()
                out["valid"] = (valid.float() if valid is not None else images.new_ones(images.shape[-2:]))[None]
        return out
