r"""Stalk dimensions of a cellular sheaf and the padded layout its operators work in.

Node ``u`` has a stalk :math:`\mathcal{F}(u) = \mathbb{R}^{d_u}`, edge ``e`` a stalk
:math:`\mathcal{F}(e) = \mathbb{R}^{d_e}`. Operators work on a *padded* layout: a
0-cochain is ``[..., N, D]`` with ``D = max d_u`` and zeros past ``d_u``; a 1-cochain is
``[..., E, D_e]``. For uniform stalks the padded layout is the public one. For
heterogeneous stalks the public layout is the flat cochain ``[..., sum_u d_u]``
(node ``0``'s coordinates first), and :meth:`StalkLayout.pack` /
:meth:`StalkLayout.unpack` convert between a list of per-node tensors and it.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import torch
from torch import Tensor


def _dims(value: int | Sequence[int], count: int, what: str) -> list[int]:
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        dims = [int(value)] * count
    else:
        dims = [int(v) for v in value]
        if len(dims) != count:
            raise ValueError(f"CellularSheaf: {what} has {len(dims)} entries, expected {count}")
    if any(d <= 0 for d in dims):
        raise ValueError(f"CellularSheaf: every {what} entry must be a positive int, got {dims}")
    return dims


class StalkLayout:
    """Node and edge stalk dimensions, with the padding between flat and padded cochains.

    Args:
        node_dims (int or list[int]): ``d_u`` for every node, or one int for all.
        edge_dims (int or list[int], optional): ``d_e`` for every edge; defaults to
            ``min(d_u, d_v)`` per edge (equal to ``d`` for uniform stalks).
        edges (Tensor): canonical edges ``[2, E]``.
        num_nodes (int): ``N``.
    """

    def __init__(self, node_dims, edge_dims, edges: Tensor, num_nodes: int):
        self.node_dims = _dims(node_dims, num_nodes, "node_dim")
        if edge_dims is None:
            edge_dims = torch.tensor(self.node_dims)[edges].amin(dim=0).tolist() if edges.numel() else []
        self.edge_dims = _dims(edge_dims, edges.shape[1], "edge_dim")
        # an int edge_dim holds even without edges: the maps are then [0, edge_dim, D], not [0, D, D]
        shared = _dims(edge_dims, 1, "edge_dim")[0] if isinstance(edge_dims, numbers.Integral) else None
        self.uniform = len(set(self.node_dims)) == 1 and len(set(self.edge_dims)) <= 1
        self.max_node_dim = max(self.node_dims)
        self.max_edge_dim = max(self.edge_dims, default=shared if shared is not None else self.max_node_dim)
        nd = torch.tensor(self.node_dims)
        ed = torch.tensor(self.edge_dims, dtype=torch.long)
        #: ``[N, D]`` / ``[E, D_e]`` masks of the coordinates that exist.
        self.node_mask = torch.arange(self.max_node_dim) < nd[:, None]
        self.edge_mask = torch.arange(self.max_edge_dim) < ed[:, None]
        self.node_total = int(nd.sum())
        self.edge_total = int(ed.sum())
        #: offsets of each node's / edge's block in the flat cochains (for sparse matrices).
        self.node_offsets = torch.cumsum(nd, 0) - nd
        self.edge_offsets = torch.cumsum(ed, 0) - ed

    # ---------------------------------------------------------------- padding
    def to_padded(self, x: Tensor, cells: str = "node") -> Tensor:
        """Public cochain -> padded ``[..., N, D]`` (or ``[..., E, D_e]``); checks the shape."""
        count, width, total, mask = self._cells(cells)
        if self.uniform:
            if x.dim() < 2 or tuple(x.shape[-2:]) != (count, width):
                raise ValueError(
                    f"CellularSheaf: expected a {cells} cochain of shape [..., {count}, {width}], "
                    f"got {list(x.shape)}"
                )
            return x
        if x.dim() < 1 or x.shape[-1] != total:
            raise ValueError(
                f"CellularSheaf: heterogeneous stalks take a flat {cells} cochain [..., {total}] "
                f"(sum of the stalk dims; use sheaf.pack), got {list(x.shape)}"
            )
        out = x.new_zeros(*x.shape[:-1], count, width)
        out[..., mask] = x
        return out

    def from_padded(self, x: Tensor, cells: str = "node") -> Tensor:
        """Padded cochain -> the public layout."""
        if self.uniform:
            return x
        return x[..., self._cells(cells)[3]]

    def _cells(self, cells: str) -> tuple[int, int, int, Tensor]:
        if cells == "node":
            return len(self.node_dims), self.max_node_dim, self.node_total, self.node_mask
        return len(self.edge_dims), self.max_edge_dim, self.edge_total, self.edge_mask

    # ------------------------------------------------------------ pack/unpack
    def pack(self, parts: Sequence[Tensor]) -> Tensor:
        """Per-node tensors ``[..., d_u]`` -> the flat cochain ``[..., sum d_u]``."""
        if len(parts) != len(self.node_dims):
            raise ValueError(f"CellularSheaf.pack: got {len(parts)} tensors for {len(self.node_dims)} nodes")
        for u, (part, d) in enumerate(zip(parts, self.node_dims)):
            if part.shape[-1] != d:
                raise ValueError(f"CellularSheaf.pack: node {u} has stalk dim {d}, got a tensor of shape {list(part.shape)}")
        return torch.cat(list(parts), dim=-1)

    def unpack(self, x: Tensor) -> list[Tensor]:
        """The flat cochain ``[..., sum d_u]`` -> per-node tensors ``[..., d_u]``."""
        if x.shape[-1] != self.node_total:
            raise ValueError(f"CellularSheaf.unpack: expected [..., {self.node_total}], got {list(x.shape)}")
        return list(torch.split(x, self.node_dims, dim=-1))
