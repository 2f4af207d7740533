"""``ConditionalUnet1D``: Diffusion Policy's noise-prediction network (Chi et al., 2023).

A 1-D U-Net over the action horizon. Every residual block applies FiLM conditioning
``y = scale(c) * x + bias(c)`` with ``c = [emb(k), global_cond]``, the sinusoidal
embedding of the diffusion step ``k`` (passed through an MLP) concatenated with the
observation features. Blocks are Conv1d -> GroupNorm -> Mish.

Shapes: ``sample [B, T, A]``, ``timestep [B]`` or a scalar, ``global_cond [B, G]`` ->
``[B, T, A]``. ``T`` must be divisible by ``2 ** (len(down_dims) - 1)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch._C._functorch import is_batchedtensor  # is x a vmapped tensor; private, in torch since 2.0

__all__ = ["ConditionalUnet1D", "Conv1d", "SinusoidalPosEmb", "diffusion_step_encoder"]


class SinusoidalPosEmb(nn.Module):
    """``emb(k) = [sin(k w_j), cos(k w_j)]``, ``w_j = 10000^(-j / (dim/2 - 1))``: ``[B] -> [B, dim]``."""

    def __init__(self, dim: int):
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"SinusoidalPosEmb needs an even dim >= 4, got {dim}")
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=k.device) * (-math.log(10000.0) / (half - 1)))
        angles = k.to(freqs.dtype)[:, None] * freqs[None, :]
        return torch.cat((angles.sin(), angles.cos()), dim=-1)


def diffusion_step_encoder(dim: int) -> nn.Sequential:
    """Diffusion Policy's step embedding ``Linear(Mish(Linear(emb(k))))``: ``[B] -> [B, dim]``."""
    return nn.Sequential(SinusoidalPosEmb(dim), nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))


class Conv1d(nn.Conv1d):
    """``nn.Conv1d`` (groups=1, dilation=1) that runs small inputs under ``vmap``
    (``B * T_out <= matmul_limit``) as unfold + matmul. Same result; under ``vmap`` over agents the
    convolution becomes a slow grouped convolution on this CPU, the matmul one ``bmm``. Outside
    ``vmap`` (inference runs standalone member copies, ``ModuleStack``) the plain convolution is
    faster at batch 1 (0.66x the matmul path's time for the [32, 64] U-Net, docs/benchmarks.md)."""

    matmul_limit = 128

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        t_out = (x.shape[-1] + 2 * pad - k) // stride + 1
        if (self.groups != 1 or self.dilation != (1,) or x.shape[0] * t_out > self.matmul_limit
                or not is_batchedtensor(x)):
            return super().forward(x)
        cols = F.pad(x, (pad, pad)).unfold(-1, k, stride)  # [B, C, T_out, k]
        cols = cols.transpose(-2, -3).flatten(-2)  # [B, T_out, C*k]
        out = cols @ self.weight.flatten(1).T  # [B, T_out, O]
        if self.bias is not None:
            out = out + self.bias
        return out.transpose(-1, -2)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length-preserving: ``[B, C_in, T] -> [B, C_out, T]``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        super().__init__(
            Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # the functions directly: two module calls fewer per block (batch-1 inference is call-bound)
        norm = self[1]
        return F.mish(F.group_norm(self[0](x), norm.num_groups, norm.weight, norm.bias, norm.eps))


class ConditionalResidualBlock1D(nn.Module):
    """``out = conv2(scale(c) * conv1(x) + bias(c)) + res(x)``: ``[B, C_in, T], [B, D] -> [B, C_out, T]``."""

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.residual = Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.conv2(scale * self.conv1(x) + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's conditional 1-D U-Net (see the module docstring)."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 256,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
    ):
        super().__init__()
        down_dims = tuple(int(d) for d in down_dims)
        if not down_dims:
            raise ValueError("down_dims must name at least one level")
        bad = [d for d in down_dims if d % n_groups]
        if bad:
            raise ValueError(f"every down_dims entry must be divisible by n_groups={n_groups}; got {bad}")
        dsed = diffusion_step_embed_dim
        self.step_encoder = diffusion_step_encoder(dsed)
        cond_dim = dsed + global_cond_dim
        block = lambda i, o: ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups)  # noqa: E731
        dims = (input_dim, *down_dims)
        levels = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList(
            nn.ModuleList([block(i, o), block(o, o), Conv1d(o, o, 3, 2, 1) if n < len(levels) - 1 else nn.Identity()])
            for n, (i, o) in enumerate(levels)
        )
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        up_levels = list(reversed(levels[1:]))  # as in DP, every up level upsamples; the first skip is unused
        self.up = nn.ModuleList(
            nn.ModuleList([block(2 * o, i), block(i, i), nn.ConvTranspose1d(i, i, 4, 2, 1)]) for i, o in up_levels
        )
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups), Conv1d(down_dims[0], input_dim, 1))
        self.horizon_multiple = 2 ** (len(down_dims) - 1)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        if sample.shape[-2] % self.horizon_multiple:
            raise ValueError(f"horizon {sample.shape[-2]} is not divisible by {self.horizon_multiple} (2^(levels-1))")
        timestep = torch.as_tensor(timestep, device=sample.device).reshape(-1).expand(sample.shape[0])
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        x = sample.transpose(-1, -2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, cond), cond))
        return self.final(x).transpose(-1, -2)
