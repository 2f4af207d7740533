"""Demonstration datasets: the zarr replay buffer, the sequence sampler and ``collect``.

The dataset classes are loaded on first use, so ``sheafpolicy.data.errors`` (the user errors
every sub-command reports) and ``sheafpolicy.data.lock`` import without zarr: a robot's
``sheafpolicy agent`` process needs neither zarr nor a dataset.
"""

from importlib import import_module

_LAZY = {"ReplayBuffer": "sheafpolicy.data.replay_buffer", "SequenceDataset": "sheafpolicy.data.sequence"}

__all__ = ["ReplayBuffer", "SequenceDataset"]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sheafpolicy.data' has no attribute {name!r}")
