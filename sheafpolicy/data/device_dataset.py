"""A low-dimensional dataset held on the training device: copied there once, batches gathered there.

    windows = DeviceDataset(SequenceDataset(...), device)   # every item stacked: {"obs": {a: {k: [N, T, D]}}, ...}
    batch = windows.batch([4, 17, 9])                        # == default_collate([ds[4], ds[17], ds[9]]), on device

A training step on a GPU then makes no host-to-device copy and runs no Python per sample
(a ``DataLoader`` collates ``B`` items in Python and copies the batch every step). The cost is
memory: each window is stored whole, ``N x horizon`` rows instead of the store's ``T`` (about
16 x for the default windows; a few MB to a few hundred MB for state-observation datasets).
Image datasets (uint8 items) stay with a ``DataLoader`` (pinned memory, workers): see
:meth:`DeviceDataset.suits`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch.utils._pytree import tree_flatten, tree_map
from torch.utils.data import Dataset, default_collate

__all__ = ["DeviceDataset"]


class DeviceDataset(Dataset):
    """Every item of ``dataset`` (nested dicts of tensors) stacked along a new first axis on ``device``."""

    def __init__(self, dataset: Dataset, device: torch.device | str):
        if len(dataset) < 1:
            raise ValueError("DeviceDataset: the dataset is empty")
        self.device = torch.device(device)
        stacked = default_collate([dataset[k] for k in range(len(dataset))])
        self.data = tree_map(lambda t: t.to(self.device), stacked)
        self.size = len(dataset)

    @staticmethod
    def suits(item: Any) -> bool:
        """Whether items like ``item`` belong on the device: every leaf a floating-point tensor
        (images are uint8 and go through a DataLoader instead)."""
        leaves, _ = tree_flatten(item)
        return bool(leaves) and all(isinstance(x, torch.Tensor) and x.is_floating_point() for x in leaves)

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, k: int) -> Any:
        return tree_map(lambda t: t[k], self.data)

    def batch(self, indices: Sequence[int]) -> Any:
        """The items ``indices`` stacked (the batch a DataLoader would collate), gathered on the device."""
        index = torch.as_tensor(indices, dtype=torch.long).to(self.device)
        return tree_map(lambda t: t.index_select(0, index), self.data)

    def nbytes(self) -> int:
        """Bytes held on the device."""
        leaves, _ = tree_flatten(self.data)
        return sum(t.numel() * t.element_size() for t in leaves)
