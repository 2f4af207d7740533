r"""Sparse (COO) matrices of a sheaf on the flat cochains, assembled without Python loops.

Block rows and columns follow the flat layout: node ``w``'s block starts at
``node_offsets[w]``, edge ``e``'s at ``edge_offsets[e]``.

.. math::
    \delta = \big[\,\ldots\; -F_u \;\ldots\; F_v \;\ldots\,\big]_e, \qquad
    L = \delta^\top\delta:\quad L_{ww} = D_w = \sum_{e \ni w} F_{w}^\top F_{w},\quad
    L_{uv} = -F_u^\top F_v,

    \tilde L = D^{-1/2} L D^{-1/2} \quad(\text{pseudo-inverse root of each block } D_w;
    \text{spectrum in } [0, 2]).

The root has its own backward (:class:`_InverseSqrt`), finite where ``eigh``'s is not.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sheafpolicy.sheaf.operators import degree_blocks
from sheafpolicy.sheaf.stalks import StalkLayout


def block_coo(
    blocks: Tensor,
    row_offsets: Tensor,
    col_offsets: Tensor,
    row_mask: Tensor,
    col_mask: Tensor,
    shape: tuple[int, int],
) -> Tensor:
    """Sparse matrix from ``K`` padded blocks ``[K, R, C]`` placed at the given offsets.

    ``row_mask [K, R]`` / ``col_mask [K, C]`` mark which padded rows / columns exist.
    Duplicate positions are summed (``coalesce``). The indices are computed where the offsets
    live (the layout's CPU tensors); the matrix lives on the blocks' device.
    """
    k, r, c = blocks.shape
    rows = row_offsets[:, None, None] + torch.arange(r)[None, :, None]
    cols = col_offsets[:, None, None] + torch.arange(c)[None, None, :]
    keep = row_mask[:, :, None] & col_mask[:, None, :]
    index = torch.stack([rows.expand(k, r, c)[keep], cols.expand(k, r, c)[keep]]).to(blocks.device)
    values = blocks[keep.to(blocks.device)]
    return torch.sparse_coo_tensor(index, values, shape, check_invariants=False).coalesce()


def _maps_or_eye(maps: Tensor | None, layout: StalkLayout, num_edges: int, like: Tensor) -> Tensor:
    """Stacked maps ``[2, E, D_e, D]``, identities when ``maps`` is ``None``."""
    if maps is not None:
        return maps
    eye = torch.eye(layout.max_edge_dim, layout.max_node_dim, dtype=like.dtype, device=like.device)
    return eye.expand(2, num_edges, -1, -1)


def coboundary_matrix(layout: StalkLayout, edges: Tensor, maps, like: Tensor) -> Tensor:
    """``δ`` as a sparse ``[sum d_e, sum d_u]`` matrix."""
    f_u, f_v = _maps_or_eye(maps, layout, edges.shape[1], like)
    blocks = torch.cat([-f_u, f_v])
    edges = edges.cpu()  # index arithmetic with the layout's (CPU) offsets and masks
    nodes = torch.cat([edges[0], edges[1]])
    edge_ids = torch.arange(edges.shape[1]).repeat(2)
    return block_coo(
        blocks,
        layout.edge_offsets[edge_ids],
        layout.node_offsets[nodes],
        layout.edge_mask[edge_ids],
        layout.node_mask[nodes],
        (layout.edge_total, layout.node_total),
    )


class _InverseSqrt(torch.autograd.Function):
    r"""Pseudo-inverse square root :math:`f(D) = U f(\Lambda) U^\top`, :math:`f(\lambda) = \lambda^{-1/2}`
    (0 on the kernel), with the Daleckii-Krein backward

    .. math:: \bar D = U \big(K \circ (U^\top \bar F\, U)\big) U^\top, \qquad
              K_{ij} = \frac{f(\lambda_i) - f(\lambda_j)}{\lambda_i - \lambda_j}
                     = \frac{-1}{s_i s_j (s_i + s_j)}, \quad s = \sqrt{\lambda},

    whose closed form has no :math:`\lambda_i - \lambda_j` in a denominator: it stays finite and exact
    when eigenvalues repeat (``torch.linalg.eigh``'s own backward divides by their gaps, NaN at
    ``D = deg I``: identity-initialised and square orthogonal maps)."""

    @staticmethod
    def forward(ctx, blocks: Tensor, rtol: float) -> Tensor:
        values, vectors = torch.linalg.eigh(blocks)
        cutoff = rtol * values.abs().amax(dim=-1, keepdim=True).clamp_min(1e-30)
        kept = values > cutoff
        roots = torch.where(kept, values.clamp_min(1e-30).sqrt(), torch.zeros_like(values))
        inverse = torch.where(kept, 1.0 / roots.clamp_min(1e-30), torch.zeros_like(values))
        ctx.save_for_backward(values, vectors, roots, kept)
        return vectors @ torch.diag_embed(inverse) @ vectors.transpose(-1, -2)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        values, vectors, roots, kept = ctx.saved_tensors
        s_i, s_j = roots[..., :, None], roots[..., None, :]
        k_i, k_j = kept[..., :, None], kept[..., None, :]
        both = k_i & k_j
        kernel = torch.where(both, -1.0 / (s_i * s_j * (s_i + s_j)).clamp_min(1e-30), torch.zeros_like(s_i * s_j))
        # one eigenvalue kept, the other on the kernel (f = 0 there): a plain divided difference
        gap = values[..., :, None] - values[..., None, :]
        one = k_i ^ k_j
        inv_i = torch.where(k_i, 1.0 / s_i.clamp_min(1e-30), torch.zeros_like(s_i))
        inv_j = torch.where(k_j, 1.0 / s_j.clamp_min(1e-30), torch.zeros_like(s_j))
        safe_gap = torch.where(one, gap, torch.ones_like(gap))
        kernel = torch.where(one, (inv_i - inv_j) / safe_gap, kernel)
        inner = vectors.transpose(-1, -2) @ grad @ vectors
        return vectors @ (kernel * inner) @ vectors.transpose(-1, -2), None


def inverse_sqrt_blocks(blocks: Tensor, rtol: float = 1e-6) -> Tensor:
    """Pseudo-inverse square root of symmetric PSD blocks ``[N, D, D]`` (zero on their kernel);
    differentiable with finite gradients when eigenvalues repeat (:class:`_InverseSqrt`)."""
    return _InverseSqrt.apply(blocks, rtol)


def laplacian_matrix(layout: StalkLayout, edges: Tensor, maps, like: Tensor, normalized: bool = False) -> Tensor:
    """``L`` (or ``D^{-1/2} L D^{-1/2}``) as a sparse ``[sum d_u, sum d_u]`` matrix."""
    n = layout.node_mask.shape[0]
    diag = degree_blocks(edges, maps, n, layout.max_node_dim, like)
    f_u, f_v = _maps_or_eye(maps, layout, edges.shape[1], like)
    off = -f_u.transpose(-1, -2) @ f_v  # [E, D, D], block (u, v)
    if normalized:
        root = inverse_sqrt_blocks(diag)
        off = root[edges[0]] @ off @ root[edges[1]]
        diag = root @ diag @ root
    blocks = torch.cat([diag, off, off.transpose(-1, -2)])
    edges = edges.cpu()  # index arithmetic with the layout's (CPU) offsets and masks
    rows = torch.cat([torch.arange(n), edges[0], edges[1]])
    cols = torch.cat([torch.arange(n), edges[1], edges[0]])
    return block_coo(
        blocks,
        layout.node_offsets[rows],
        layout.node_offsets[cols],
        layout.node_mask[rows],
        layout.node_mask[cols],
        (layout.node_total, layout.node_total),
    )
