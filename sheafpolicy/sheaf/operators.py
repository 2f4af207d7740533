r"""Matrix-free sheaf operators on padded cochains (gather + batched mat-vec + scatter).

With canonical edges ``e = (u, v)`` and padded maps ``F_u, F_v: [E, D_e, D]``
(``None`` for identity maps):

.. math::
    (\delta x)_e = F_v x_v - F_u x_u, \qquad
    (\delta^\top y)_w = \sum_{e = (u, w)} F_v^\top y_e - \sum_{e = (w, v)} F_u^\top y_e, \qquad
    L x = \delta^\top \delta x.

Cochains carry any leading batch shape: ``x: [..., N, D]``, ``y: [..., E, D_e]``.
No matrix is ever built; cost is ``O(E D_e D)`` per apply.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _apply(maps: Tensor | None, x: Tensor) -> Tensor:
    """``[E, D_e, D] x [..., E, D] -> [..., E, D_e]``."""
    return x if maps is None else torch.einsum("eij,...ej->...ei", maps, x)


def _apply_transpose(maps: Tensor | None, y: Tensor) -> Tensor:
    """``[E, D_e, D]^T x [..., E, D_e] -> [..., E, D]``."""
    return y if maps is None else torch.einsum("eij,...ei->...ej", maps, y)


def coboundary(x: Tensor, edges: Tensor, maps: tuple[Tensor, Tensor] | None) -> Tensor:
    """``δx``: ``[..., N, D] -> [..., E, D_e]``."""
    f_u, f_v = maps if maps is not None else (None, None)
    return _apply(f_v, x.index_select(-2, edges[1])) - _apply(f_u, x.index_select(-2, edges[0]))


def coboundary_transpose(y: Tensor, edges: Tensor, maps: tuple[Tensor, Tensor] | None, num_nodes: int) -> Tensor:
    """``δᵀy``: ``[..., E, D_e] -> [..., N, D]``."""
    f_u, f_v = maps if maps is not None else (None, None)
    to_v, to_u = _apply_transpose(f_v, y), _apply_transpose(f_u, y)
    out = y.new_zeros(*y.shape[:-2], num_nodes, to_v.shape[-1])
    return out.index_add(-2, edges[1], to_v).index_add(-2, edges[0], -to_u)


def laplacian(x: Tensor, edges: Tensor, maps: tuple[Tensor, Tensor] | None) -> Tensor:
    """``Lx = δᵀδx``: ``[..., N, D] -> [..., N, D]``."""
    return coboundary_transpose(coboundary(x, edges, maps), edges, maps, x.shape[-2])


def degree_blocks(edges: Tensor, maps: tuple[Tensor, Tensor] | None, num_nodes: int, dim: int, like: Tensor) -> Tensor:
    r"""Diagonal blocks of ``L``: :math:`D_w = \sum_{e \ni w} F_{w \trianglelefteq e}^\top F_{w \trianglelefteq e}`, ``[N, D, D]``."""
    if maps is None:
        eye = torch.eye(dim, dtype=like.dtype, device=like.device)
        degree = torch.bincount(edges.reshape(-1), minlength=num_nodes).to(like.dtype)
        return degree[:, None, None] * eye
    f_u, f_v = maps
    out = like.new_zeros(num_nodes, dim, dim)
    out = out.index_add(0, edges[0], f_u.transpose(-1, -2) @ f_u)
    return out.index_add(0, edges[1], f_v.transpose(-1, -2) @ f_v)
