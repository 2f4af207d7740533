"""hypothesis strategies for agent graphs, sheaves of every map kind, and cochains.

Example::

    from hypothesis import given, settings
    from sheafpolicy.testing import sheaves, check_sheaf_laplacian

    @settings(deadline=None)  # the checks' dense eigensolves outlast hypothesis's 200 ms default
    @given(sheaves(max_nodes=6, map_kinds=("orthogonal",)))
    def test_my_maps(sheaf):
        check_sheaf_laplacian(sheaf)
"""

from __future__ import annotations

try:
    from hypothesis import strategies as st
except ImportError as error:  # pragma: no cover - exercised only without the dev extra
    raise ImportError(
        "sheafpolicy.testing's strategies need hypothesis: pip install 'sheafpolicy[dev]' (or pip install hypothesis)"
    ) from error

import torch

from sheafpolicy.graph import AgentGraph
from sheafpolicy.sheaf import MAP_KINDS, CellularSheaf

TOPOLOGIES = ("random", "complete", "ring", "chain", "star", "grid")


@st.composite
def agent_graphs(draw, min_nodes: int = 1, max_nodes: int = 8, topologies=TOPOLOGIES) -> AgentGraph:
    """An :class:`AgentGraph` with ``min_nodes..max_nodes`` agents of one of ``topologies``
    (``"random"`` may be disconnected and have isolated agents)."""
    n = draw(st.integers(min_nodes, max_nodes))
    topology = draw(st.sampled_from(topologies))
    if topology == "grid":
        divisors = [r for r in range(1, n + 1) if n % r == 0]
        rows = draw(st.sampled_from(divisors))
        return AgentGraph.grid(rows, n // rows)
    if topology != "random":
        return getattr(AgentGraph, topology)(n)
    pairs = [(u, v) for u in range(n) for v in range(u + 1, n)]
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True)) if pairs else []
    return AgentGraph(chosen, num_nodes=n)


@st.composite
def stalk_dims(draw, graph: AgentGraph, max_dim: int = 4, heterogeneous: bool = True):
    """``(node_dims, edge_dims)`` for ``graph``: one shared dim, or per-node dims with per-edge
    dims ``<= min(d_u, d_v)`` (the overlapping subspace)."""
    if not heterogeneous or draw(st.booleans()):
        d = draw(st.integers(1, max_dim))
        return d, d
    node_dims = draw(st.lists(st.integers(1, max_dim), min_size=graph.num_nodes, max_size=graph.num_nodes))
    edge_dims = [draw(st.integers(1, min(node_dims[u], node_dims[v]))) for u, v in graph.edges.T.tolist()]
    return node_dims, edge_dims


@st.composite
def sheaves(
    draw,
    graphs=None,
    map_kinds=(*MAP_KINDS, "fixed"),
    max_dim: int = 4,
    heterogeneous: bool = True,
    min_nodes: int = 1,
    max_nodes: int = 7,
    dtype: torch.dtype = torch.float64,
) -> CellularSheaf:
    """A :class:`CellularSheaf` with random maps of a kind drawn from ``map_kinds``
    (``"fixed"``: random user tensors). Identity sheaves get uniform stalks."""
    graph = draw(graphs if graphs is not None else agent_graphs(min_nodes, max_nodes))
    kind = draw(st.sampled_from(map_kinds))
    seed = draw(st.integers(0, 2**31 - 1))
    node_dims, edge_dims = draw(stalk_dims(graph, max_dim, heterogeneous and kind != "identity"))
    torch.manual_seed(seed)
    if kind == "fixed":
        uniform = isinstance(node_dims, int)
        e = graph.num_edges
        if uniform:
            maps = (torch.randn(e, edge_dims, node_dims, dtype=dtype), torch.randn(e, edge_dims, node_dims, dtype=dtype))
        else:
            src, dst = graph.edges.tolist()
            maps = (
                [torch.randn(edge_dims[i], node_dims[src[i]], dtype=dtype) for i in range(e)],
                [torch.randn(edge_dims[i], node_dims[dst[i]], dtype=dtype) for i in range(e)],
            )
        return CellularSheaf(graph, node_dims, edge_dims, maps=maps)
    return CellularSheaf(graph, node_dims, edge_dims, maps=kind, init="random").to(dtype)


@st.composite
def cochains(draw, sheaf: CellularSheaf, batch_shape: tuple[int, ...] = (), scale: float = 10.0) -> torch.Tensor:
    """A 0-cochain on ``sheaf`` (public layout) with entries in ``[-scale, scale]``."""
    size = sum(sheaf.node_dims)
    count = int(torch.tensor(batch_shape).prod()) * size if batch_shape else size
    values = draw(st.lists(st.floats(-scale, scale, allow_nan=False, allow_infinity=False), min_size=count, max_size=count))
    dtype = sheaf.restriction_maps()[0].dtype
    flat = torch.tensor(values, dtype=dtype).reshape(*batch_shape, size)
    return sheaf.unflatten(flat)
