"""Demonstration datasets: the zarr replay buffer, the sequence sampler and ``collect``."""

from sheafpolicy.data.replay_buffer import ReplayBuffer
from sheafpolicy.data.sequence import SequenceDataset

__all__ = ["ReplayBuffer", "SequenceDataset"]
