r"""Matrix-free sheaf operators on padded cochains (gather + batched mat-vec + scatter).

With canonical edges ``e = (u, v)`` and stacked padded maps ``F = [F_u; F_v]: [2, E, D_e, D]``
(``None`` for identity maps):

.. math::
    (\delta x)_e = F_v x_v - F_u x_u, \qquad
    (\delta^\top y)_w = \sum_{e = (u, w)} F_v^\top y_e - \sum_{e = (w, v)} F_u^\top y_e, \qquad
    L x = \delta^\top \delta x.

Cochains carry any leading batch shape: ``x: [..., N, D]``, ``y: [..., E, D_e]``.
No matrix is ever built; cost is ``O(E D_e D)`` per apply. Maps and cochains of different
dtypes follow torch's promotion rules (float32 maps with a float64 cochain compute in float64).
"""

from __future__ import annotations

import torch
from torch import Tensor


def _promoted(maps: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """``maps`` and ``x`` in their common dtype (``torch.promote_types``), as any torch operator would."""
    if maps.dtype == x.dtype:
        return maps, x
    common = torch.promote_types(maps.dtype, x.dtype)
    return maps.to(common), x.to(common)


def _ends(x: Tensor, edges: Tensor) -> Tensor:
    """Both endpoints of every edge: ``[..., N, D] -> [..., 2, E, D]`` (tails, then heads)."""
    return x.index_select(-2, edges.reshape(-1)).unflatten(-2, tuple(edges.shape))


def coboundary(x: Tensor, edges: Tensor, maps: Tensor | None) -> Tensor:
    """``δx``: ``[..., N, D] -> [..., E, D_e]``."""
    ends = _ends(x, edges)
    if maps is not None:
        maps, ends = _promoted(maps, ends)
        ends = torch.einsum("seij,...sej->...sei", maps, ends)
    return ends[..., 1, :, :] - ends[..., 0, :, :]


def coboundary_transpose(y: Tensor, edges: Tensor, maps: Tensor | None, num_nodes: int) -> Tensor:
    """``δᵀy``: ``[..., E, D_e] -> [..., N, D]``."""
    signed = torch.stack([-y, y], dim=-3)  # [..., 2, E, D_e]: the tail gets -F_uᵀ y, the head F_vᵀ y
    if maps is not None:
        maps, signed = _promoted(maps, signed)
        signed = torch.einsum("seij,...sei->...sej", maps, signed)
    out = signed.new_zeros(*y.shape[:-2], num_nodes, signed.shape[-1])
    return out.index_add(-2, edges.reshape(-1), signed.flatten(-3, -2))


def laplacian(x: Tensor, edges: Tensor, maps: Tensor | None) -> Tensor:
    """``Lx = δᵀδx``: ``[..., N, D] -> [..., N, D]``."""
    return coboundary_transpose(coboundary(x, edges, maps), edges, maps, x.shape[-2])


def degree_blocks(edges: Tensor, maps: Tensor | None, num_nodes: int, dim: int, like: Tensor) -> Tensor:
    r"""Diagonal blocks of ``L``: :math:`D_w = \sum_{e \ni w} F_{w \trianglelefteq e}^\top F_{w \trianglelefteq e}`, ``[N, D, D]``."""
    if maps is None:
        eye = torch.eye(dim, dtype=like.dtype, device=like.device)
        flat = edges.reshape(-1)  # index_add, not bincount: runs on every device, meta included
        degree = like.new_zeros(num_nodes).index_add(0, flat, like.new_ones(flat.shape))
        return degree[:, None, None] * eye
    grams = maps.transpose(-1, -2) @ maps  # [2, E, D, D]
    return like.new_zeros(num_nodes, dim, dim).index_add(0, edges.reshape(-1), grams.flatten(0, 1))
