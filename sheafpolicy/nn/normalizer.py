"""Per-key normalisation stored as buffers (so it lives in the model's ``state_dict``).

Low-dimensional keys and actions: per-coordinate min-max to [-1, 1],
``y = scale * x + offset`` with ``scale = 2 / (max - min)``, ``offset = -1 - scale * min``;
a coordinate whose range is below ``range_eps`` maps to 0 (Diffusion Policy's rule).
Images (keys ending in ``rgb``): fixed ``y = 2 x - 1`` for ``x`` in [0, 1].
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

__all__ = ["Normalizer", "is_image_key"]


def is_image_key(key: str) -> bool:
    """Image observations are the subkeys that end in ``rgb`` (see docs/architecture.md)."""
    return key.endswith("rgb")


class Normalizer(nn.Module):
    """``Normalizer({key: dim})`` for low-dim keys; image keys (``is_image_key``) need no statistics.

    Buffers ``"<key>:scale"`` and ``"<key>:offset"`` (``[dim]``) start as the identity;
    ``fit({key: array [T, dim]})`` fills them. ``normalize(key, x)`` / ``unnormalize(key, y)``
    act on the last axis of ``x [..., dim]``.
    """

    def __init__(self, dims: Mapping[str, int], range_eps: float = 1e-4):
        super().__init__()
        self.range_eps = range_eps
        self.keys = tuple(dims)
        for key, dim in dims.items():
            if is_image_key(key):
                raise ValueError(f"image key {key!r} uses the fixed image normalisation; do not give it a dim")
            self.register_buffer(f"{key}:scale", torch.ones(int(dim)))
            self.register_buffer(f"{key}:offset", torch.zeros(int(dim)))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def _stats(self, key: str) -> tuple[torch.Tensor, torch.Tensor]:
        if key not in self.keys:
            raise KeyError(f"normalizer has no key {key!r}; known: {list(self.keys)}")
        return getattr(self, f"{key}:scale"), getattr(self, f"{key}:offset")

    @torch.no_grad()
    def fit(self, data: Mapping[str, np.ndarray | torch.Tensor]) -> None:
        missing = [k for k in self.keys if k not in data]
        if missing:
            raise ValueError(f"normalizer data lacks keys {missing}")
        for key in self.keys:
            x = torch.as_tensor(np.asarray(data[key]), dtype=torch.float32)
            scale, offset = self._stats(key)
            if x.ndim != 2 or x.shape[1] != scale.numel() or x.shape[0] == 0:
                raise ValueError(f"normalizer data for {key!r} must be [T>0, {scale.numel()}], got {tuple(x.shape)}")
            if not torch.isfinite(x).all():
                raise ValueError(f"normalizer data for {key!r} contains non-finite values")
            lo, hi = x.min(0).values, x.max(0).values
            constant = (hi - lo) < self.range_eps
            new_scale = torch.where(constant, torch.ones_like(lo), 2.0 / (hi - lo).clamp_min(self.range_eps))
            new_offset = torch.where(constant, -lo, -1.0 - new_scale * lo)
            scale.copy_(new_scale)
            offset.copy_(new_offset)
        self.fitted.fill_(True)

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        if is_image_key(key):
            return 2.0 * x - 1.0
        scale, offset = self._stats(key)
        return x * scale + offset

    def unnormalize(self, key: str, y: torch.Tensor) -> torch.Tensor:
        if is_image_key(key):
            return (y + 1.0) / 2.0
        scale, offset = self._stats(key)
        return (y - offset) / scale

    def subset(self, keys: Mapping[str, str]) -> "Normalizer":
        """A new normaliser holding the statistics of ``{new_key: old_key}`` (for one agent's module)."""
        out = Normalizer({new: self._stats(old)[0].numel() for new, old in keys.items()}, self.range_eps)
        with torch.no_grad():
            for new, old in keys.items():
                for mine, theirs in zip(out._stats(new), self._stats(old)):
                    mine.copy_(theirs)
            out.fitted.copy_(self.fitted)
        return out
