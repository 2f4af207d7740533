r"""Agent graphs: which robots share a workspace, as a canonical undirected graph.

An :class:`AgentGraph` stores each undirected edge once, as ``(u, v)`` with ``u < v``,
sorted lexicographically. That order is the edge order of every sheaf built on the
graph: edge ``e`` of :attr:`AgentGraph.edges` is edge ``e`` of the coboundary.

Edge input, one convention per kind: a torch tensor or a numpy array is PyG's ``[2, E]``
``edge_index``; a Python sequence is a list of ``(u, v)`` pairs. A 2x2 numpy array that would
give another graph read as pairs is refused as ambiguous (pass a list of pairs or a tensor).
"""

from __future__ import annotations

import numbers
from collections.abc import Hashable, Iterable, Sequence

import networkx as nx
import numpy as np
import torch
from torch import Tensor

__all__ = ["AgentGraph", "GRAPH_NAMES", "parse_graph", "canonical_edges_spec", "require_connected"]


class AgentGraph:
    r"""An undirected graph of ``N`` agents, with canonical edges.

    Args:
        edge_index (Tensor, ndarray or sequence of pairs): ``[2, E]`` integer tensor or numpy
            array in PyG's convention (both directions) or with each edge once; or a list of
            ``(u, v)`` pairs. Duplicate and reversed edges are merged.
        num_nodes (int, optional): number of agents. Defaults to ``max(edge_index) + 1``;
            required when the graph has isolated agents beyond the largest id or no edges.
        drop_self_loops (bool): drop edges ``(u, u)`` (PyG data often has them after
            ``add_self_loops``) instead of refusing them.

    Attributes:
        labels (tuple or None): the original node labels of a graph built by
            :meth:`from_networkx` from nodes other than ``0..N-1`` (node ``i`` was ``labels[i]``).

    Shapes:
        - :attr:`edges`: ``[2, E]``, ``edges[0] < edges[1]``, sorted.
        - :attr:`edge_index`: ``[2, 2E]``, both directions (PyG's convention).

    Raises:
        ValueError: for self-loops (unless dropped), negative ids, ids ``>= num_nodes``, a wrong
            shape or dtype, an ambiguous 2x2 numpy array, or an empty node set.
    """

    def __init__(
        self, edge_index: Tensor | np.ndarray | Sequence[Sequence[int]], num_nodes: int | None = None,
        drop_self_loops: bool = False,
    ):
        index = _as_edge_tensor(edge_index)
        if drop_self_loops:
            index = index[:, index[0] != index[1]]
        if num_nodes is None:
            if index.numel() == 0:
                raise ValueError("AgentGraph: num_nodes is required when there are no edges")
            num_nodes = int(index.max()) + 1
        if isinstance(num_nodes, bool) or not isinstance(num_nodes, numbers.Integral):
            raise ValueError(f"AgentGraph: num_nodes must be an int, got {type(num_nodes).__name__}")
        num_nodes = int(num_nodes)
        if num_nodes <= 0:
            raise ValueError(f"AgentGraph: the node set is empty (num_nodes={num_nodes})")
        if index.numel() > 0:
            if int(index.min()) < 0:
                raise ValueError(f"AgentGraph: negative node id {int(index.min())} in edge_index")
            if int(index.max()) >= num_nodes:
                raise ValueError(
                    f"AgentGraph: node id {int(index.max())} out of range for num_nodes={num_nodes}"
                )
            loops = index[0] == index[1]
            if bool(loops.any()):
                node = int(index[0, loops][0])
                raise ValueError(
                    f"AgentGraph: self-loop at node {node}; an agent is not its own neighbour "
                    "(drop_self_loops=True drops them)"
                )
        lo, hi = torch.minimum(index[0], index[1]), torch.maximum(index[0], index[1])
        canonical = torch.unique(lo * num_nodes + hi)  # sorted, duplicates merged
        self._num_nodes = num_nodes
        self._edges = torch.stack([canonical // num_nodes, canonical % num_nodes])
        self.labels: tuple[Hashable, ...] | None = None

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_networkx(cls, graph: nx.Graph, drop_self_loops: bool = False) -> AgentGraph:
        """From a networkx ``Graph`` (a ``DiGraph``'s edges are merged into undirected ones).

        Nodes other than ``0..N-1`` (``grid_2d_graph``'s ``(row, col)`` tuples, names, ...) are
        numbered in sorted order (insertion order if they do not sort); :attr:`labels` keeps the
        mapping, ``labels[i]`` being node ``i``'s networkx label. A ``MultiGraph`` is refused.
        """
        if graph.is_multigraph():
            raise ValueError(
                "AgentGraph.from_networkx: a MultiGraph can join two agents more than once, an AgentGraph "
                "keeps one edge per pair; pass networkx.Graph(g) to merge parallel edges"
            )
        nodes = list(graph.nodes)
        try:
            nodes = sorted(nodes)
        except TypeError:  # labels of mixed types: keep networkx's insertion order
            pass
        numbered = nodes == list(range(len(nodes)))
        index = {label: i for i, label in enumerate(nodes)}
        out = cls([(index[u], index[v]) for u, v in graph.edges], num_nodes=len(nodes), drop_self_loops=drop_self_loops)
        out.labels = None if numbered else tuple(nodes)
        return out

    @classmethod
    def complete(cls, n: int) -> AgentGraph:
        """Every pair of the ``n`` agents is joined."""
        return cls(torch.combinations(torch.arange(_positive(n, "complete")), 2).T, num_nodes=n)

    @classmethod
    def ring(cls, n: int) -> AgentGraph:
        """A cycle ``0-1-...-(n-1)-0`` (a single edge for ``n = 2``)."""
        nodes = torch.arange(_positive(n, "ring"))
        return cls(torch.stack([nodes, (nodes + 1) % n])[:, : n if n > 2 else n - 1], num_nodes=n)

    @classmethod
    def chain(cls, n: int) -> AgentGraph:
        """A path ``0-1-...-(n-1)``."""
        nodes = torch.arange(_positive(n, "chain"))
        return cls(torch.stack([nodes[:-1], nodes[1:]]), num_nodes=n)

    @classmethod
    def star(cls, n: int) -> AgentGraph:
        """Agent 0 joined to each of the other ``n - 1``."""
        leaves = torch.arange(1, _positive(n, "star"))
        return cls(torch.stack([torch.zeros_like(leaves), leaves]), num_nodes=n)

    @classmethod
    def grid(cls, rows: int, cols: int) -> AgentGraph:
        """A ``rows x cols`` lattice; node ``r * cols + c`` sits at row ``r``, column ``c``."""
        ids = torch.arange(_positive(rows, "grid") * _positive(cols, "grid")).view(rows, cols)
        right = torch.stack([ids[:, :-1].reshape(-1), ids[:, 1:].reshape(-1)])
        down = torch.stack([ids[:-1, :].reshape(-1), ids[1:, :].reshape(-1)])
        return cls(torch.cat([right, down], dim=1), num_nodes=rows * cols)

    # ---------------------------------------------------------------- properties
    @property
    def num_nodes(self) -> int:
        return self._num_nodes

    @property
    def num_edges(self) -> int:
        """Number of undirected edges ``E``."""
        return self._edges.shape[1]

    @property
    def edges(self) -> Tensor:
        """Canonical undirected edges ``[2, E]`` with ``u < v``, sorted."""
        return self._edges.clone()

    @property
    def edge_index(self) -> Tensor:
        """PyG ``edge_index`` ``[2, 2E]``: each edge in both directions."""
        return torch.cat([self._edges, self._edges.flip(0)], dim=1)

    def degrees(self) -> Tensor:
        """Number of neighbours of each agent, ``[N]``."""
        return torch.bincount(self._edges.reshape(-1), minlength=self._num_nodes)

    def neighbors(self, u: int) -> list[int]:
        """Sorted neighbours of agent ``u``."""
        if not 0 <= u < self._num_nodes:
            raise ValueError(f"AgentGraph.neighbors: node {u} out of range for num_nodes={self._num_nodes}")
        src, dst = self._edges
        return sorted([*dst[src == u].tolist(), *src[dst == u].tolist()])

    @property
    def num_components(self) -> int:
        """Number of connected components (isolated agents count as one each)."""
        return nx.number_connected_components(self.to_networkx())

    def to_networkx(self) -> nx.Graph:
        graph = nx.Graph()
        graph.add_nodes_from(range(self._num_nodes))
        graph.add_edges_from(self._edges.T.tolist())
        return graph

    def relabel(self, perm: Tensor | Sequence[int]) -> AgentGraph:
        """The same graph with node ``i`` renamed ``perm[i]``."""
        perm = torch.as_tensor(perm, dtype=torch.long)
        if sorted(perm.tolist()) != list(range(self._num_nodes)):
            raise ValueError(f"AgentGraph.relabel: perm must be a permutation of 0..{self._num_nodes - 1}")
        out = AgentGraph(perm[self._edges], num_nodes=self._num_nodes)
        if self.labels is not None:
            labels = [None] * self._num_nodes
            for i, label in enumerate(self.labels):
                labels[int(perm[i])] = label
            out.labels = tuple(labels)
        return out

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, AgentGraph)
            and other.num_nodes == self.num_nodes
            and torch.equal(other._edges, self._edges)
        )

    def __hash__(self) -> int:
        return hash((self._num_nodes, tuple(self._edges.reshape(-1).tolist())))

    def __repr__(self) -> str:
        return f"AgentGraph(num_nodes={self.num_nodes}, num_edges={self.num_edges})"


def _positive(n: int, builder: str) -> int:
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n <= 0:
        raise ValueError(f"AgentGraph.{builder}: the number of agents must be a positive int, got {n!r}")
    return n


def _as_edge_tensor(edge_index: Tensor | np.ndarray | Iterable[Sequence[int]]) -> Tensor:
    """Validate the shape and dtype of an edge list and return it as ``[2, E]`` long (module docstring)."""
    if isinstance(edge_index, np.ndarray):
        if not np.issubdtype(edge_index.dtype, np.integer):
            raise ValueError(f"AgentGraph: edge_index must be an integer array, got dtype {edge_index.dtype}")
        if edge_index.shape == (2, 2):
            as_index, as_pairs = (sorted({tuple(sorted(e)) for e in m.tolist()}) for m in (edge_index.T, edge_index))
            if as_index != as_pairs:
                raise ValueError(
                    f"AgentGraph: a 2x2 numpy edge array is ambiguous: as [2, E] its edges are {as_index}, as pairs "
                    f"{as_pairs}; pass a torch [2, E] tensor or a list of (u, v) pairs"
                )
        if edge_index.ndim == 2 and edge_index.shape[1] == 2 and edge_index.shape[0] != 2:
            raise ValueError(
                f"AgentGraph: edge arrays are [2, E] (PyG's edge_index), got {list(edge_index.shape)}: "
                "pass its transpose, or a list of (u, v) pairs"
            )
        edge_index = torch.from_numpy(np.ascontiguousarray(edge_index))
    if isinstance(edge_index, Tensor):
        if edge_index.dtype.is_floating_point or edge_index.dtype in (torch.bool, torch.complex64, torch.complex128):
            raise ValueError(f"AgentGraph: edge_index must be an integer tensor, got dtype {edge_index.dtype}")
        if edge_index.dim() != 2 or edge_index.shape[0] != 2:
            hint = ": pass its transpose (.T)" if edge_index.dim() == 2 and edge_index.shape[1] == 2 else ""
            raise ValueError(f"AgentGraph: edge_index must have shape [2, E], got {list(edge_index.shape)}{hint}")
        return edge_index.to(torch.long)
    pairs = [tuple(p) for p in edge_index]
    if any(len(p) != 2 for p in pairs):
        raise ValueError("AgentGraph: each edge must be a pair (u, v)")
    if any(isinstance(x, bool) or not isinstance(x, numbers.Integral) for p in pairs for x in p):
        raise ValueError("AgentGraph: node ids must be ints")
    return torch.tensor([[int(a), int(b)] for a, b in pairs], dtype=torch.long).reshape(-1, 2).T


#: the named graph families of :func:`parse_graph` (``grid:RxC`` besides)
GRAPH_NAMES = ("complete", "ring", "chain", "star")


def parse_graph(spec: str | Sequence[Sequence[int]], num_nodes: int) -> tuple[AgentGraph, str]:
    """The agent graph of a command-line ``spec`` over ``num_nodes`` agents, and its canonical spec.

    ``spec`` is one of ``complete | ring | chain | star`` (the builders above), ``grid:RxC``
    (``R * C`` must be ``num_nodes``), JSON edges (``[[0, 1], [1, 2]]``, or
    ``{"edges": [...], "num_nodes": N}`` for isolated agents beyond the largest id), a list of
    pairs already read (a YAML value), or the path of a file: ``.json`` holding such JSON,
    anything else networkx's edge-list format (one ``u v`` pair per line, integer node ids).

    The canonical spec is the name for the families and the JSON list of the canonical edges
    otherwise (a file's contents, not its path), so a run keyed by it does not change meaning
    when the file does.

    Raises:
        ValueError: an unknown spec, an unreadable file, or a graph over another number of agents
            than ``num_nodes`` (the message names the count expected).
    """
    if isinstance(spec, (list, tuple)):  # an edge list already read (a YAML / JSON value)
        import json

        spec = json.dumps([list(p) if isinstance(p, (list, tuple)) else p for p in spec])
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"graph must be a non-empty string (one of {', '.join(GRAPH_NAMES)}, grid:RxC, a JSON edge "
                         f"list or a file), got {spec!r}")
    spec = spec.strip()
    n = _positive(num_nodes, "parse_graph")
    if spec in GRAPH_NAMES:
        return getattr(AgentGraph, spec)(n), spec
    if spec.startswith("grid:"):
        rows, sep, cols = spec[5:].lower().partition("x")
        if not (sep and rows.isdigit() and cols.isdigit() and int(rows) > 0 and int(cols) > 0):
            raise ValueError(f"graph {spec!r}: a grid is grid:RxC with positive integers, e.g. grid:2x4")
        if int(rows) * int(cols) != n:
            raise ValueError(f"graph {spec!r} has {int(rows) * int(cols)} nodes; expected {n} (one per agent)")
        return AgentGraph.grid(int(rows), int(cols)), f"grid:{int(rows)}x{int(cols)}"
    if spec.startswith(("[", "{")):
        where = f"graph {spec!r}"
        edges, given_nodes = _json_edges(spec, where)
    else:
        from pathlib import Path

        path = Path(spec)
        if not path.is_file():
            raise ValueError(f"graph {spec!r} is neither one of {', '.join(GRAPH_NAMES)}, grid:RxC, a JSON edge list "
                             f"nor a file")
        where = f"graph file {path}"
        if path.suffix.lower() == ".json":
            edges, given_nodes = _json_edges(path.read_text(), where)
        else:
            try:
                g = nx.read_edgelist(path, nodetype=int, data=False)
            except (TypeError, ValueError, IndexError) as err:
                raise ValueError(f"{where}: not a networkx edge list of integer node ids ({err})") from None
            edges, given_nodes = [tuple(e) for e in g.edges], None
    if not edges and given_nodes is None:
        raise ValueError(f"{where} has no edges; give num_nodes ({{\"edges\": [], \"num_nodes\": {n}}}) for a graph "
                         "without edges")
    try:
        graph = AgentGraph(edges, num_nodes=given_nodes)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    if graph.num_nodes != n:
        raise ValueError(f"{where} is a graph over {graph.num_nodes} nodes; expected {n} (one per agent)")
    return graph, canonical_edges_spec(graph)


def canonical_edges_spec(graph: AgentGraph) -> str:
    """The JSON list of ``graph``'s canonical edges, e.g. ``[[0,1],[1,2]]`` (a :func:`parse_graph` spec;
    ``{"edges": [...], "num_nodes": N}`` when the edges do not reach the last agent)."""
    import json

    edges = graph.edges.T.tolist()
    reached = max((v for _, v in edges), default=-1) + 1
    data = edges if reached == graph.num_nodes else {"edges": edges, "num_nodes": graph.num_nodes}
    return json.dumps(data, separators=(",", ":"))


def _json_edges(text: str, where: str) -> tuple[list, int | None]:
    """``(pairs, num_nodes or None)`` of a JSON edge list or ``{"edges": ..., "num_nodes": ...}``."""
    import json

    try:
        data = json.loads(text)
    except ValueError as err:
        raise ValueError(f"{where}: not valid JSON ({err})") from None
    num_nodes = None
    if isinstance(data, dict):
        num_nodes = data.get("num_nodes")
        data = data.get("edges")
    if not isinstance(data, list) or not all(isinstance(p, list) and len(p) == 2 for p in data):
        raise ValueError(f"{where}: expected a list of [u, v] pairs (or {{\"edges\": [...], \"num_nodes\": N}})")
    return [tuple(p) for p in data], num_nodes


def require_connected(graph: AgentGraph, spec: str, why: str) -> None:
    """Refuse a disconnected ``graph`` (``spec`` names it in the message; ``why`` says who needs it).

    Consensus over a graph with ``K > 1`` components can only agree within each component.
    """
    components = graph.num_components
    if components > 1:
        parts = sorted(sorted(c) for c in nx.connected_components(graph.to_networkx()))
        raise ValueError(f"graph {spec!r} over {graph.num_nodes} agents is disconnected ({components} components: "
                         f"{parts}); {why} needs a connected graph")
