r"""Restriction maps predicted from node features, as in Neural Sheaf Diffusion."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from sheafpolicy.graph import AgentGraph
from sheafpolicy.sheaf.maps import diagonal_maps, orthogonal_maps
from sheafpolicy.sheaf.sheaf import CellularSheaf


class SheafLearner(nn.Module):
    r"""Predicts :math:`\mathcal{F}_{u \trianglelefteq e} = \Phi(x_u \,\|\, x_v)` for every edge
    ``e = (u, v)`` (and :math:`\Phi(x_v \,\|\, x_u)` for ``v``), returning a :class:`CellularSheaf`
    whose operators are differentiable in the features.

    Args:
        in_channels (int): node feature size ``C``.
        node_dim (int): stalk dim ``d``.
        edge_dim (int, optional): edge stalk dim ``d_e`` (default ``d``).
        kind (str): ``"general"`` (dense, ``tanh``-bounded), ``"diagonal"`` or ``"orthogonal"``
            (orthonormal rows via :math:`\exp(A - A^\top)`; needs ``d_e <= d``).
        hidden (int, optional): hidden width of :math:`\Phi` (default: a single linear layer).

    Shapes:
        - **x**: ``[N, C]``; **graph**: an :class:`AgentGraph` or, as every PyG module takes it, an
          ``edge_index [2, E']`` (both directions or one; self-loops dropped) on the ``N`` nodes of ``x``
          -> a sheaf with maps ``[E, d_e, d]``.
    """

    def __init__(self, in_channels: int, node_dim: int, edge_dim: int | None = None, kind: str = "general", hidden: int | None = None):
        super().__init__()
        self.node_dim, self.edge_dim, self.kind = node_dim, edge_dim or node_dim, kind
        sizes = {
            "general": self.edge_dim * node_dim,
            "diagonal": min(self.edge_dim, node_dim),
            "orthogonal": node_dim * node_dim,
        }
        if kind not in sizes:
            raise ValueError(f"SheafLearner: kind must be one of {sorted(sizes)}, got {kind!r}")
        if kind == "orthogonal" and self.edge_dim > node_dim:
            raise ValueError(f"SheafLearner: orthogonal maps need edge_dim <= node_dim, got {self.edge_dim} > {node_dim}")
        layers = [nn.Linear(2 * in_channels, sizes[kind])]
        if hidden:
            layers = [nn.Linear(2 * in_channels, hidden), nn.GELU(), nn.Linear(hidden, sizes[kind])]
        self.phi = nn.Sequential(*layers)

    def forward(self, x: Tensor, graph: AgentGraph | Tensor) -> CellularSheaf:
        if isinstance(graph, Tensor):
            if x.dim() != 2:
                raise ValueError(f"SheafLearner: x must be [N, C], got {list(x.shape)}")
            graph = AgentGraph(graph.cpu(), num_nodes=x.shape[0], drop_self_loops=True)
        elif not isinstance(graph, AgentGraph):
            raise TypeError(f"SheafLearner: graph must be an AgentGraph or an edge_index tensor, got {type(graph).__name__}")
        if x.dim() != 2 or x.shape[0] != graph.num_nodes:
            raise ValueError(f"SheafLearner: x must be [{graph.num_nodes}, C], got {list(x.shape)}")
        edges = graph.edges.to(x.device)
        x_u, x_v = x[edges[0]], x[edges[1]]
        return CellularSheaf.from_maps(graph, self._maps(x_u, x_v), self._maps(x_v, x_u), self.node_dim, self.edge_dim)

    def _maps(self, own: Tensor, other: Tensor) -> Tensor:
        raw = self.phi(torch.cat([own, other], dim=-1))
        if self.kind == "general":
            return raw.tanh().view(-1, self.edge_dim, self.node_dim)
        if self.kind == "diagonal":
            return diagonal_maps(raw.tanh(), self.edge_dim, self.node_dim)
        return orthogonal_maps(raw.view(-1, self.node_dim, self.node_dim), self.edge_dim)
