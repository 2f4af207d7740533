"""A batch sampler whose order is a pure function of ``(seed, step)``, so resuming is exact.

The sample stream is the concatenation of per-epoch permutations,
``perm_e = randperm(n, generator=seed_e)`` with ``seed_e`` derived from ``(seed, e)``; batch
``k`` is ``stream[k*B : (k+1)*B]`` (a batch may straddle two epochs). A run resumed at step
``s`` starts at batch ``s`` and sees exactly the batches an uninterrupted run would have seen,
with no sampler state to save.

Distributed (``world_size`` W > 1, the sampler of every rank of a torchrun job): ``B`` is the
global batch and rank ``r`` takes ``batch(k)[r*B/W : (r+1)*B/W]``, so the W ranks together see
exactly the batches of one process at batch ``B`` -- on any number of ranks, and across a resume
on another number of them. (torch's ``DistributedSampler`` deals sample ``i`` of an epoch to
rank ``i mod W``, and pads the epoch, so its stream depends on W.)
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Sampler

__all__ = ["StepBatchSampler"]


class StepBatchSampler(Sampler[list[int]]):
    """Yields index lists (this rank's shards) for steps ``start_step, start_step + 1, ..., total_steps - 1``."""

    def __init__(self, num_samples: int, batch_size: int, seed: int, total_steps: int, start_step: int = 0,
                 rank: int = 0, world_size: int = 1):
        if num_samples < 1:
            raise ValueError(f"the dataset is empty (num_samples={num_samples})")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= start_step <= total_steps:
            raise ValueError(f"start_step {start_step} outside [0, {total_steps}]")
        if batch_size % world_size:
            raise ValueError(f"batch_size={batch_size} is the global batch and must be divisible by the "
                             f"{world_size} processes (each takes batch_size / {world_size})")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside [0, {world_size})")
        self.num_samples = num_samples
        self.batch_size = batch_size
        self.seed = seed
        self.total_steps = total_steps
        self.start_step = start_step
        self.rank, self.world_size = rank, world_size
        self._cached: tuple[int, torch.Tensor | None] = (-1, None)

    def _permutation(self, epoch: int) -> torch.Tensor:
        if self._cached[0] != epoch:
            generator = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            self._cached = (epoch, torch.randperm(self.num_samples, generator=generator))
        return self._cached[1]

    def batch(self, step: int) -> list[int]:
        """The sample indices of batch ``step``."""
        start = step * self.batch_size
        indices: list[int] = []
        while len(indices) < self.batch_size:
            epoch, offset = divmod(start + len(indices), self.num_samples)
            take = min(self.batch_size - len(indices), self.num_samples - offset)
            indices.extend(self._permutation(epoch)[offset : offset + take].tolist())
        return indices

    def shard(self, step: int) -> list[int]:
        """This rank's part of batch ``step`` (the whole batch in a single process)."""
        size = self.batch_size // self.world_size
        return self.batch(step)[self.rank * size : (self.rank + 1) * size]

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start_step, self.total_steps):
            yield self.shard(step)

    def __len__(self) -> int:
        return self.total_steps - self.start_step
