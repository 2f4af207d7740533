r"""``ConditionalResidualMLP``: a denoiser for action chunks that is cheaper than the U-Net.

The chunk ``[T, A]`` is flattened and mapped to a ``width``-d hidden state; ``n_blocks`` residual
blocks with FiLM conditioning follow, then a projection back to ``[T, A]``:

.. math::
    z_0 = W_{in} \operatorname{vec}(a_k), \qquad
    z_{j+1} = z_j + W_{2,j}\, \mathrm{Mish}\big(\gamma_j(c) \odot \mathrm{LN}(W_{1,j} z_j) + \beta_j(c)\big), \qquad
    \hat\epsilon = W_{out}\, \mathrm{Mish}(\mathrm{LN}(z_n)),

with :math:`[\gamma_j(c), \beta_j(c)] = W_{c,j} \mathrm{Mish}(c)` and ``c = [emb(k), global_cond]``, the
diffusion-step embedding of the U-Net (:func:`~sheafpolicy.nn.unet.diffusion_step_encoder`) beside
the observation features. Every layer is a matmul, which this CPU runs several times faster per
FLOP than the U-Net's small ``Conv1d`` s, and it has no horizon-divisibility constraint.

Shapes: ``sample [B, T, A]``, ``timestep [B]`` or a scalar, ``global_cond [B, G]`` -> ``[B, T, A]``.
"""

from __future__ import annotations

import torch
from torch import nn

from sheafpolicy.nn.unet import diffusion_step_encoder

__all__ = ["ConditionalResidualMLP"]


class FiLMResidualBlock(nn.Module):
    r"""``z + W_2 Mish(gamma(c) * LN(W_1 z) + beta(c))``: ``[B, W], [B, D] -> [B, W]``."""

    def __init__(self, width: int, cond_dim: int):
        super().__init__()
        self.inner = nn.Linear(width, width)
        self.norm = nn.LayerNorm(width)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * width))
        self.outer = nn.Linear(width, width)

    def forward(self, z: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).chunk(2, dim=-1)
        return z + self.outer(nn.functional.mish(scale * self.norm(self.inner(z)) + bias))


class ConditionalResidualMLP(nn.Module):
    """The residual-MLP denoiser of the module docstring."""

    def __init__(self, input_dim: int, horizon: int, global_cond_dim: int, diffusion_step_embed_dim: int = 64,
                 width: int = 256, n_blocks: int = 3):
        super().__init__()
        if width < 1 or n_blocks < 1:
            raise ValueError(f"ConditionalResidualMLP needs width >= 1 and n_blocks >= 1, got {width}, {n_blocks}")
        self.input_dim, self.horizon = int(input_dim), int(horizon)
        self.step_encoder = diffusion_step_encoder(diffusion_step_embed_dim)
        cond_dim = diffusion_step_embed_dim + global_cond_dim
        self.inp = nn.Linear(self.horizon * self.input_dim, width)
        self.blocks = nn.ModuleList(FiLMResidualBlock(width, cond_dim) for _ in range(n_blocks))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Mish(), nn.Linear(width, self.horizon * self.input_dim))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        if tuple(sample.shape[-2:]) != (self.horizon, self.input_dim):
            raise ValueError(f"sample must be [B, {self.horizon}, {self.input_dim}], got {tuple(sample.shape)}")
        timestep = torch.as_tensor(timestep, device=sample.device).reshape(-1).expand(sample.shape[0])
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        z = self.inp(sample.flatten(-2))
        for block in self.blocks:
            z = block(z, cond)
        return self.out(z).unflatten(-1, (self.horizon, self.input_dim))
