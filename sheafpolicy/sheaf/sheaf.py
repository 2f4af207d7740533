r"""The cellular sheaf over an agent graph, with its operators."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from sheafpolicy.graph import AgentGraph
from sheafpolicy.sheaf import cohomology, matrices, operators
from sheafpolicy.sheaf.maps import RestrictionMaps, make_maps
from sheafpolicy.sheaf.stalks import StalkLayout

#: Above this many 0-cochain coordinates, ``lambda_max`` uses power iteration instead of a dense eigensolve.
DENSE_SPECTRUM_LIMIT = 2048


class CellularSheaf(nn.Module):
    r"""A cellular sheaf :math:`\mathcal{F}` on an :class:`AgentGraph`.

    Node ``u`` has stalk :math:`\mathbb{R}^{d_u}`, edge ``e = (u, v)`` (canonical, ``u < v``)
    has stalk :math:`\mathbb{R}^{d_e}` and restriction maps
    :math:`F_u = \mathcal{F}_{u \trianglelefteq e}`, :math:`F_v = \mathcal{F}_{v \trianglelefteq e}`.

    .. math::
        (\delta x)_e = F_v x_v - F_u x_u, \qquad L = \delta^\top \delta, \qquad
        E(x) = \|\delta x\|^2 = x^\top L x = \sum_{e=(u,v)} \|F_u x_u - F_v x_v\|^2 .

    Args:
        graph (AgentGraph): the agents and their edges.
        node_dim (int or list[int]): stalk dim of every node, or one per node (heterogeneous agents).
        edge_dim (int or list[int], optional): stalk dim of every edge, or one per edge. Defaults to
            ``min(d_u, d_v)``; may be smaller (the overlapping subspace).
        maps (str or pair): ``"identity"`` (default), ``"diagonal"``, ``"orthogonal"``, ``"general"``,
            or fixed maps ``(F_u, F_v)`` (each ``[E, d_e, d]`` for uniform stalks, or a list of ``E``
            matrices ``[d_e, d_u]``).
        init (str): ``"identity"`` (learnable maps start at ``[I 0]``) or ``"random"``.
        check_finite (bool): raise on non-finite cochains (off by default: it costs a sync).

    Shapes:
        - **x** (0-cochain): ``[..., N, d]`` for uniform stalks, flat ``[..., sum d_u]`` otherwise
          (:meth:`pack` / :meth:`unpack`).
        - **δx** (1-cochain): ``[..., E, d_e]`` or flat ``[..., sum d_e]``.
    """

    def __init__(
        self,
        graph: AgentGraph,
        node_dim: int | Sequence[int],
        edge_dim: int | Sequence[int] | None = None,
        maps: str | Sequence = "identity",
        init: str = "identity",
        check_finite: bool = False,
    ):
        super().__init__()
        if not isinstance(graph, AgentGraph):
            raise TypeError(f"CellularSheaf: graph must be an AgentGraph, got {type(graph).__name__}")
        self.graph = graph
        self.layout = StalkLayout(node_dim, edge_dim, graph.edges, graph.num_nodes)
        self.register_buffer("edges", graph.edges, persistent=False)
        self.maps: RestrictionMaps = make_maps(maps, self.layout, graph.edges, init=init)
        self.check_finite = check_finite
        self._spectrum_cache: dict[str, tuple] = {}  # name -> (key, value) of the last lambda_max / stable_eta

    # ------------------------------------------------------------- builders
    @classmethod
    def from_maps(cls, graph: AgentGraph, f_u, f_v, node_dim=None, edge_dim=None) -> CellularSheaf:
        """A sheaf with given (possibly computed, differentiable) maps ``F_u, F_v``: ``[E, d_e, d]``."""
        if node_dim is None:
            node_dim, edge_dim = f_u.shape[-1], f_u.shape[-2]
        return cls(graph, node_dim, edge_dim, maps=(f_u, f_v))

    @classmethod
    def from_data(cls, data, node_dim, edge_dim=None, maps="identity", map_attr: str | None = None,
                  drop_self_loops: bool = False, **kwargs) -> CellularSheaf:
        r"""From a PyG ``Data`` or ``Batch`` (a ``Batch`` is a block-diagonal graph: one sheaf for all).

        ``drop_self_loops=True`` ignores edges ``(u, u)`` (e.g. after ``add_self_loops``); by default
        they are refused. ``energy(x, batch=data.batch)`` gives the energy of each graph of a ``Batch``.

        With ``map_attr``, ``data[map_attr]`` holds one map per *directed* edge
        ``[2E, d_e, d]``: the row of edge ``s -> t`` is :math:`\mathcal{F}_{s \trianglelefteq e}`.
        Both directions must be present. Maps are matched to canonical edges through the edge
        keys themselves, so batching (which concatenates edge attributes without shifting any
        edge permutation) keeps them aligned.
        """
        graph = AgentGraph(data.edge_index, num_nodes=int(data.num_nodes), drop_self_loops=drop_self_loops)
        if map_attr is None:
            return cls(graph, node_dim, edge_dim, maps=maps, **kwargs)
        directed = data[map_attr]
        f_u = directed[directed_edge_ids(data.edge_index, graph.edges, graph.num_nodes, reverse=False)]
        f_v = directed[directed_edge_ids(data.edge_index, graph.edges, graph.num_nodes, reverse=True)]
        return cls(graph, node_dim, edge_dim if edge_dim is not None else f_u.shape[-2], maps=(f_u, f_v), **kwargs)

    # ---------------------------------------------------------------- basics
    @property
    def num_nodes(self) -> int:
        return self.graph.num_nodes

    @property
    def num_edges(self) -> int:
        return self.graph.num_edges

    @property
    def node_dims(self) -> list[int]:
        return self.layout.node_dims

    @property
    def edge_dims(self) -> list[int]:
        return self.layout.edge_dims

    def pack(self, parts: Sequence[Tensor]) -> Tensor:
        """Per-node tensors ``[..., d_u]`` -> a 0-cochain (``[..., N, d]`` uniform, flat otherwise)."""
        flat = self.layout.pack(parts)
        return flat.unflatten(-1, (self.num_nodes, self.node_dims[0])) if self.layout.uniform else flat

    def unpack(self, x: Tensor) -> list[Tensor]:
        """A 0-cochain -> per-node tensors ``[..., d_u]``."""
        return list(self._padded(x).unbind(-2)) if self.layout.uniform else self.layout.unpack(x)

    def flatten(self, x: Tensor) -> Tensor:
        """A 0-cochain in the flat layout ``[..., sum d_u]`` (what the sparse matrices act on)."""
        padded = self._padded(x)
        return padded.flatten(-2) if self.layout.uniform else x

    def unflatten(self, x: Tensor) -> Tensor:
        """Inverse of :meth:`flatten`."""
        return x.unflatten(-1, (self.num_nodes, self.node_dims[0])) if self.layout.uniform else x

    def restriction_maps(self) -> tuple[Tensor, Tensor]:
        """``(F_u, F_v)``, each ``[E, d_e, d]`` (padded with zeros for heterogeneous stalks)."""
        maps = self.maps()
        if maps is None:
            anchor = self.maps.anchor
            eye = torch.eye(self.layout.max_edge_dim, self.layout.max_node_dim, dtype=anchor.dtype, device=anchor.device)
            maps = eye.expand(2, self.num_edges, -1, -1)
        return maps[0], maps[1]

    @torch.no_grad()
    def star(self, v: int) -> CellularSheaf:
        r"""The sheaf on the edges at node ``v`` only: every node (and node index) kept, every other
        edge removed, the maps :math:`F_{u \trianglelefteq e}, F_{v \trianglelefteq e}` of ``v``'s edges
        fixed at their current values (identity maps stay identity). Row ``v`` of its Laplacian is
        row ``v`` of this sheaf's, so it is all agent ``v`` needs for its own consensus rounds."""
        if not 0 <= v < self.num_nodes:
            raise ValueError(f"CellularSheaf.star: node {v} out of range for {self.num_nodes} nodes")
        incident = ((self.edges[0] == v) | (self.edges[1] == v)).nonzero().flatten().tolist()
        graph = AgentGraph(self.graph.edges[:, incident], num_nodes=self.num_nodes)
        edge_dims = [self.edge_dims[e] for e in incident] or None
        if self.maps.kind == "identity":
            return CellularSheaf(graph, self.node_dims, edge_dims, maps="identity")
        f_u, f_v = (f[incident].detach().clone() for f in self.restriction_maps())
        if not self.layout.uniform:  # the unpadded [d_e, d_u] blocks
            ends = self.graph.edges[:, incident].tolist()
            f_u = [f_u[i, : d, : self.node_dims[u]] for i, (d, u) in enumerate(zip(edge_dims or [], ends[0]))]
            f_v = [f_v[i, : d, : self.node_dims[w]] for i, (d, w) in enumerate(zip(edge_dims or [], ends[1]))]
        return CellularSheaf(graph, self.node_dims, edge_dims, maps=(f_u, f_v))

    def _padded(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor):
            raise TypeError(f"CellularSheaf: a cochain must be a Tensor, got {type(x).__name__}")
        if self.check_finite and not bool(torch.isfinite(x).all()):
            raise ValueError("CellularSheaf: the cochain has non-finite values (nan or inf)")
        return self.layout.to_padded(x)

    # ------------------------------------------------------------ operators
    def coboundary(self, x: Tensor) -> Tensor:
        r""":math:`(\delta x)_e = F_v x_v - F_u x_u`: 0-cochain -> 1-cochain ``[..., E, d_e]``."""
        return self.layout.from_padded(operators.coboundary(self._padded(x), self.edges, self.maps()), "edge")

    def coboundary_transpose(self, y: Tensor) -> Tensor:
        r""":math:`\delta^\top y`: 1-cochain -> 0-cochain."""
        y = self.layout.to_padded(y, "edge")
        return self.layout.from_padded(operators.coboundary_transpose(y, self.edges, self.maps(), self.num_nodes))

    def laplacian(self, x: Tensor) -> Tensor:
        r""":math:`L x = \delta^\top \delta x`, matrix-free: 0-cochain -> 0-cochain."""
        return self.layout.from_padded(operators.laplacian(self._padded(x), self.edges, self.maps()))

    def energy(self, x: Tensor, batch: Tensor | None = None, num_graphs: int | None = None) -> Tensor:
        r""":math:`\|\delta x\|^2 = \sum_e \|F_u x_u - F_v x_v\|^2` per batch element: ``[...]`` (the paper's ``L_nc``).

        batch: PyG's node-to-graph vector ``[N]`` of a ``Batch`` (``data.batch``); then the energy of
        each graph, ``[..., B]`` with ``B = num_graphs`` (default ``batch.max() + 1``). An edge
        belongs to the graph of its endpoints (a ``Batch`` has no edge between graphs).
        """
        per_edge = operators.coboundary(self._padded(x), self.edges, self.maps()).square().sum(-1)  # [..., E]
        if batch is None:
            return per_edge.sum(-1)
        batch = torch.as_tensor(batch, dtype=torch.long, device=per_edge.device)
        if batch.shape != (self.num_nodes,):
            raise ValueError(f"CellularSheaf.energy: batch must be [{self.num_nodes}] (one graph id per node), got {list(batch.shape)}")
        graph_u, graph_v = batch[self.edges[0]], batch[self.edges[1]]
        if bool((graph_u != graph_v).any()):
            e = int((graph_u != graph_v).nonzero()[0])
            raise ValueError(f"CellularSheaf.energy: edge {e} joins nodes of graphs {int(graph_u[e])} and {int(graph_v[e])}")
        if num_graphs is None:
            num_graphs = int(batch.max()) + 1 if batch.numel() else 0
        out = per_edge.new_zeros(*per_edge.shape[:-1], num_graphs)
        return out.index_add(-1, graph_u, per_edge)

    def consistency_radius(self, x: Tensor) -> Tensor:
        r"""Largest disagreement over the edges, :math:`\max_e \|(\delta x)_e\|`, per batch element: ``[...]``."""
        delta = operators.coboundary(self._padded(x), self.edges, self.maps())
        if self.num_edges == 0:
            return delta.new_zeros(delta.shape[:-2])
        return delta.norm(dim=-1).amax(dim=-1)

    # --------------------------------------------------------------- matrices
    def coboundary_matrix(self) -> Tensor:
        """``δ`` as a sparse COO ``[sum d_e, sum d_u]`` matrix (flat layouts)."""
        return matrices.coboundary_matrix(self.layout, self.edges, self.maps(), self._dtype_anchor())

    def laplacian_matrix(self, normalized: bool = False) -> Tensor:
        r"""``L`` as a sparse COO ``[sum d_u, sum d_u]`` matrix; ``normalized=True`` gives
        :math:`D^{-1/2} L D^{-1/2}` (``D`` the diagonal blocks), whose spectrum lies in ``[0, 2]``."""
        return matrices.laplacian_matrix(self.layout, self.edges, self.maps(), self._dtype_anchor(), normalized)

    def _dtype_anchor(self) -> Tensor:
        return self.maps.anchor

    # --------------------------------------------------------------- spectrum
    def _maps_state(self) -> tuple | None:
        """What the maps' values are made of: each parameter and buffer of ``self.maps`` by its identity, storage
        and in-place version (an optimiser step or ``load_state_dict`` bumps it; ``Tensor._version`` is
        what autograd checks saved tensors with). None for maps computed outside the module (a
        ``SheafLearner``'s), whose values it cannot track."""
        if getattr(self.maps, "computed", None) is not None:
            return None
        return tuple((id(t), t.data_ptr(), t._version) for t in itertools.chain(self.maps.parameters(), self.maps.buffers()))

    @torch.no_grad()
    def lambda_max(self, iterations: int = 1000, tol: float = 1e-10) -> float:
        """Largest eigenvalue of ``L``: a dense eigensolve for small sheaves, power iteration above
        ``DENSE_SPECTRUM_LIMIT`` coordinates (an estimate from below). Computed on the CPU whatever
        the sheaf's device (a float64 eigensolve, which MPS lacks; one number comes back anyway),
        and kept until the maps change (:meth:`diffuse` checks its step against it on every call:
        at 16 agents and 32-d stalks the eigensolve alone took 30 ms)."""
        if self.num_edges == 0:
            return 0.0
        state = self._maps_state()
        return self._cached("lambda_max", None if state is None else (state, iterations, tol),
                            lambda: self._compute_lambda_max(iterations, tol))

    def _cached(self, name: str, key: tuple | None, compute) -> float:
        """``compute()``, or its value from the last call under the same ``key`` (None: never cached)."""
        hit = self._spectrum_cache.get(name)
        if key is not None and hit is not None and hit[0] == key:
            return hit[1]
        value = compute()
        self._spectrum_cache[name] = (key, value)
        return value

    def _compute_lambda_max(self, iterations: int, tol: float) -> float:
        maps, edges, anchor = self.maps(), self.edges.cpu(), self._dtype_anchor().cpu()
        maps = None if maps is None else maps.cpu()
        if self.layout.node_total <= DENSE_SPECTRUM_LIMIT:
            dense = matrices.laplacian_matrix(self.layout, edges, maps, anchor).to_dense().double()
            return float(torch.linalg.eigvalsh(dense)[-1])
        generator = torch.Generator(device="cpu").manual_seed(0)
        v = torch.randn(self.num_nodes, self.layout.max_node_dim, generator=generator).to(anchor)
        v = v * self.layout.node_mask.to(v)
        estimate = 0.0
        for _ in range(iterations):
            v = v / v.norm()
            lv = operators.laplacian(v, edges, maps)
            new = float((v * lv).sum())
            v = lv
            if abs(new - estimate) <= tol * max(abs(new), 1.0):
                return new
            estimate = new
        return estimate

    @torch.no_grad()
    def lambda_max_bound(self) -> float:
        r"""A guaranteed upper bound on :math:`\lambda_{\max}(L)`:
        :math:`2 \max_w \sum_{e \ni w} \|F_{w \trianglelefteq e}\|_2^2` (from
        :math:`\|F_u x_u - F_v x_v\|^2 \le 2\|F_u x_u\|^2 + 2\|F_v x_v\|^2`)."""
        if self.num_edges == 0:
            return 0.0
        maps = self.maps()
        if maps is None:
            return 2.0 * float(self.graph.degrees().max())
        norms = torch.linalg.matrix_norm(maps, ord=2).square()  # [2, E]
        per_node = torch.zeros(self.num_nodes, dtype=norms.dtype).index_add(0, self.edges.reshape(-1), norms.reshape(-1))
        return 2.0 * float(per_node.max())

    def stable_eta(self) -> float:
        r"""A step that provably converges: :math:`2 / (\hat\lambda + \bar\lambda)` with
        :math:`\hat\lambda \le \lambda_{\max} \le \bar\lambda` (estimate and bound), so
        :math:`\eta < 2 / \lambda_{\max}`; it is :math:`\approx 1/\lambda_{\max}` when both are tight.
        Kept until the maps change, like :meth:`lambda_max` (``sl_eta="auto"`` asks on every SL call)."""
        def compute() -> float:
            low, high = self.lambda_max(), self.lambda_max_bound()
            return 1.0 if high <= 0 else 2.0 / (low + high)

        return self._cached("stable_eta", self._maps_state(), compute)

    # -------------------------------------------------------------- diffusion
    def diffuse(
        self,
        x: Tensor,
        steps: int,
        eta: float | None = None,
        weights: Tensor | None = None,
        check_stability: bool = True,
    ) -> Tensor:
        r"""Sheaf-Laplacian diffusion, ``steps`` times: :math:`x \leftarrow x - \eta\, W L x`.

        For two agents with identity maps one step is the matrix
        ``[[1 - eta, eta], [eta, 1 - eta]]``. It converges to :meth:`project(x)` for
        :math:`0 < \eta < 2 / \lambda_{\max}`, at the rate :math:`\max |1 - \eta\lambda|` over the
        nonzero spectrum.

        Args:
            x: 0-cochain.
            steps (int): number of steps ``T >= 0``.
            eta (float, optional): step size; ``None`` picks :meth:`stable_eta`. A step
                ``>= 2 / lambda_max`` is refused with the stable bound in the message.
            weights (Tensor, optional): per-node step scales ``w`` in ``[0, 1]``, ``[..., N]``
                (confidence-weighted consensus: a low-confidence agent gets a large ``w`` and moves
                more, a confident one a small ``w``). ``W = diag(w)`` keeps the same stable bound.
            check_stability (bool): set ``False`` to run an unstable ``eta`` on purpose.

        Each step calls :meth:`laplacian`, so a subclass that overrides it diffuses with its own
        operator (and ``sheafpolicy.testing.check_diffusion`` tests that operator).
        """
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"CellularSheaf.diffuse: steps must be an int >= 0, got {steps!r}")
        if eta is None:
            eta = self.stable_eta()
        elif eta <= 0:
            raise ValueError(f"CellularSheaf.diffuse: eta must be positive, got {eta}")
        elif check_stability:
            lam = self.lambda_max()
            if lam > 0 and eta >= 2.0 / lam:
                raise ValueError(
                    f"CellularSheaf.diffuse: eta={eta} is unstable; diffusion converges only for "
                    f"0 < eta < 2/lambda_max = {2.0 / lam:.6g} (lambda_max = {lam:.6g})"
                )
        self._padded(x)  # checks the cochain's type and shape
        scale = eta
        if weights is not None:
            if weights.shape[-1] != self.num_nodes:
                raise ValueError(f"CellularSheaf.diffuse: weights must be [..., {self.num_nodes}], got {list(weights.shape)}")
            if bool(((weights < 0) | (weights > 1)).any()):
                raise ValueError("CellularSheaf.diffuse: weights must lie in [0, 1]")
            if self.layout.uniform:
                scale = eta * weights[..., None]
            else:  # one weight per coordinate of the flat cochain
                scale = eta * weights.repeat_interleave(torch.tensor(self.node_dims, device=weights.device), dim=-1)
        for _ in range(steps):
            # the public operator, so that a subclass overriding laplacian diffuses with it
            x = x - scale * self.laplacian(x)
        return x

    # ------------------------------------------------------------- cohomology
    def _dense_coboundary(self) -> Tensor:
        # Cohomology is of the maps' current values: no gradient flows through the SVD.
        return self.coboundary_matrix().to_dense().detach()

    def global_sections(self, tol: float | None = None) -> Tensor:
        r"""Orthonormal basis of :math:`H^0 = \ker \delta`, columns of ``[sum d_u, dim H⁰]`` (flat layout).
        ``tol``: singular values of ``δ`` at or below it count as zero (see :meth:`cohomology`)."""
        return cohomology.global_sections(self._dense_coboundary(), tol)

    def cohomology(self, tol: float | None = None) -> tuple[int, int]:
        r"""``(dim H⁰, dim H¹)``; :math:`\dim H^0 - \dim H^1 = \dim C^0 - \dim C^1`.

        tol: singular values of ``δ`` at or below ``tol`` count as zero. The default is float
        rounding (``max(shape) * σ_max * eps * 10``), right for exact sheaves; a learned, nearly
        consistent sheaf needs a looser ``tol`` (e.g. ``1e-3``) to show its approximate sections."""
        return cohomology.cohomology_dims(self._dense_coboundary(), tol)

    def project(self, x: Tensor, tol: float | None = None) -> Tensor:
        """The nearest global section to ``x`` (orthogonal projection onto ``ker δ``, ``tol`` as in
        :meth:`cohomology`); same layout as ``x``. Differentiable in ``x`` (the basis is taken at the
        maps' current values)."""
        flat = self.flatten(x)
        basis = self.global_sections(tol).to(flat)
        return self.unflatten(cohomology.project(flat, basis))

    def harmonic_extension(self, x: Tensor, boundary_nodes: Sequence[int] | Tensor) -> Tensor:
        r"""Keep ``x`` on ``boundary_nodes``, set the other nodes to minimise :math:`\|\delta x\|^2`
        (:math:`L_{II} x_I = -L_{IB} x_B`); same layout as ``x``."""
        nodes = torch.as_tensor(boundary_nodes, dtype=torch.long).reshape(-1)
        if nodes.numel() and (int(nodes.min()) < 0 or int(nodes.max()) >= self.num_nodes):
            raise ValueError(f"CellularSheaf.harmonic_extension: boundary node out of range 0..{self.num_nodes - 1}")
        node_boundary = torch.zeros(self.num_nodes, dtype=torch.bool)
        node_boundary[nodes] = True
        boundary = node_boundary[:, None].expand(-1, self.layout.max_node_dim)[self.layout.node_mask]
        flat = self.flatten(x)
        dense = self.laplacian_matrix().to_dense().detach().to(flat)
        return self.unflatten(cohomology.harmonic_extension(flat, dense, boundary))

    def extra_repr(self) -> str:
        dims = self.node_dims[0] if self.layout.uniform else self.node_dims
        return f"num_nodes={self.num_nodes}, num_edges={self.num_edges}, node_dim={dims}, maps={self.maps.kind!r}"


def directed_edge_ids(edge_index: Tensor, edges: Tensor, num_nodes: int, reverse: bool) -> Tensor:
    """Position in ``edge_index`` of each canonical edge ``(u, v)`` (or of ``(v, u)`` with ``reverse``)."""
    if edges.shape[1] == 0:
        return torch.zeros(0, dtype=torch.long)
    keys = edge_index[0] * num_nodes + edge_index[1]
    order = torch.argsort(keys)
    wanted = edges[1] * num_nodes + edges[0] if reverse else edges[0] * num_nodes + edges[1]
    found = torch.searchsorted(keys[order], wanted).clamp_max(max(keys.numel() - 1, 0))
    if keys.numel() == 0 or not bool((keys[order][found] == wanted).all()):
        raise ValueError("CellularSheaf.from_data: map_attr needs a map on both directions of every edge")
    return order[found]
