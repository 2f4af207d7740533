"""Exponential moving average of model weights, as in Diffusion Policy's ``EMAModel``.

After the ``k``-th update the decay is ``d_k = clamp(1 - (1 + k / inv_gamma)^(-power), min_value, max_value)``
and every floating parameter follows ``theta_ema <- d_k theta_ema + (1 - d_k) theta``; buffers
(e.g. normaliser statistics) are copied. Diffusion Policy uses ``power=0.75``, ``max_value=0.9999``.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["EMA"]


class EMA(nn.Module):
    """``EMA(model)`` keeps ``self.model``, an averaged copy; call ``update(model)`` after each optimiser step.

    ``state_dict()`` holds the averaged weights (``model.*``) and ``num_updates``, all tensors
    (safetensors-friendly), so a resumed run continues the same decay schedule.
    """

    def __init__(self, model: nn.Module, power: float = 0.75, inv_gamma: float = 1.0,
                 min_value: float = 0.0, max_value: float = 0.9999):
        super().__init__()
        if not 0.0 <= min_value <= max_value <= 1.0:
            raise ValueError(f"need 0 <= min_value <= max_value <= 1, got {min_value}, {max_value}")
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.inv_gamma, self.min_value, self.max_value = power, inv_gamma, min_value, max_value
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.int64))

    def decay(self, step: int) -> float:
        """``d_k`` above for update number ``step`` (0-based)."""
        value = 1.0 - (1.0 + step / self.inv_gamma) ** (-self.power)
        return min(max(value, self.min_value), self.max_value)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay(int(self.num_updates))
        source = dict(model.named_parameters())
        for name, p_ema in self.model.named_parameters():
            p = source[name]
            if p.dtype.is_floating_point and p.requires_grad:
                p_ema.mul_(d).add_(p.detach(), alpha=1.0 - d)
            else:
                p_ema.copy_(p)
        source_buffers = dict(model.named_buffers())
        for name, b_ema in self.model.named_buffers():
            b_ema.copy_(source_buffers[name])
        self.num_updates += 1

    def forward(self, *args, **kwargs):
        return self.model(*args, **kwargs)
