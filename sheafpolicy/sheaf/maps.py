r"""Restriction maps :math:`\mathcal{F}_{u \trianglelefteq e}: \mathcal{F}(u) \to \mathcal{F}(e)`.

Every parametrisation returns the stacked padded maps ``[2, E, D_e, D]`` for the canonical
edges ``e = (u, v)``: ``maps[0, e] = F_u[e]`` maps ``x_u`` into edge ``e``'s stalk,
``maps[1, e] = F_v[e]`` maps ``x_v``. Entries outside ``d_e x d_u`` are zero. One stacked
tensor (not a pair) lets the operators treat both ends in a single product.
:class:`IdentityMaps` returns ``None``: the operators then skip the products.

Kinds:
    - ``"identity"``: :math:`\mathcal{F}_{u \trianglelefteq e} = I` (needs ``d_u = d_e``).
    - ``"diagonal"``: a learnable diagonal (rectangular when ``d_e != d_u``).
    - ``"projection"``: the fixed :math:`F = [I_{d_e}\ 0]`, the first ``d_e`` coordinates of
      each node stalk (identity when ``d_e = d_u``; the orthogonal maps at their identity init,
      frozen). Each edge agrees on a fixed subspace; nothing is learned.
    - ``"orthogonal"``: orthonormal rows, :math:`F F^\top = I_{d_e}` (a Stiefel point), as the
      first ``d_e`` rows of :math:`\exp(A - A^\top)`. Orthonormality holds by construction,
      so it survives any optimiser step, and ``L_nc`` cannot shrink the maps to zero.
    - ``"general"``: learnable dense matrices.
    - fixed tensors: :class:`FixedMaps`, user-given (and possibly computed, differentiable) maps.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from sheafpolicy.sheaf.stalks import StalkLayout

MAP_KINDS = ("identity", "projection", "diagonal", "orthogonal", "general")


def diagonal_maps(weights: Tensor, edge_dim: int, node_dim: int) -> Tensor:
    """Rectangular diagonal matrices ``[..., edge_dim, node_dim]`` from ``weights [..., min(edge_dim, node_dim)]``."""
    k = min(edge_dim, node_dim)
    diag = torch.diag_embed(weights[..., :k])
    return nn.functional.pad(diag, (0, node_dim - k, 0, edge_dim - k))


def orthogonal_maps(generators: Tensor, edge_dim: int) -> Tensor:
    r"""First ``edge_dim`` rows of :math:`\exp(A - A^\top)`: ``[..., D, D] -> [..., edge_dim, D]``, orthonormal rows."""
    return torch.linalg.matrix_exp(generators - generators.transpose(-1, -2))[..., :edge_dim, :]


def _side_masks(layout: StalkLayout, edges: Tensor) -> Tensor:
    """``[2, E, D_e, D]`` masks of the entries each side's map may use."""
    node = layout.node_mask[edges]  # [2, E, D]
    return layout.edge_mask[None, :, :, None] & node[:, :, None, :]


class RestrictionMaps(nn.Module):
    """Base class: ``forward() -> [2, E, D_e, D]`` (``F_u`` then ``F_v``), or ``None`` for identity."""

    kind: str = "fixed"

    def __init__(self, layout: StalkLayout, edges: Tensor):
        super().__init__()
        # Uniform stalks have no padding: skipping the mask saves two passes over [2, E, d_e, d].
        self.register_buffer("mask", None if layout.uniform else _side_masks(layout, edges), persistent=False)
        #: carries the dtype / device of maps that have no tensors of their own (identity)
        self.register_buffer("anchor", torch.zeros(()), persistent=False)
        self.edge_dim, self.node_dim = layout.max_edge_dim, layout.max_node_dim

    def masked(self, maps: Tensor) -> Tensor:
        """Zero the padded entries of stacked maps ``[2, E, D_e, D]`` (heterogeneous stalks only)."""
        return maps if self.mask is None else maps * self.mask


class IdentityMaps(RestrictionMaps):
    kind = "identity"

    def __init__(self, layout: StalkLayout, edges: Tensor):
        dims = set(layout.node_dims) | set(layout.edge_dims) | {layout.max_edge_dim}
        if len(dims) != 1:
            u, v = edges[:, 0].tolist() if edges.numel() else (0, 0)
            raise ValueError(
                "CellularSheaf: identity maps need every node and edge stalk to have the same dim; "
                f"got node dims {sorted(set(layout.node_dims))} and edge dims {sorted(set(layout.edge_dims) | {layout.max_edge_dim})} "
                "(use maps='orthogonal', 'diagonal' or 'general' for rectangular maps)"
            )
        super().__init__(layout, edges)

    def forward(self) -> None:
        return None


class DiagonalMaps(RestrictionMaps):
    kind = "diagonal"

    def __init__(self, layout: StalkLayout, edges: Tensor, init: str = "identity"):
        super().__init__(layout, edges)
        k = min(self.edge_dim, self.node_dim)
        weights = torch.ones(2, edges.shape[1], k)
        if init == "random":
            weights = weights + 0.5 * torch.randn_like(weights)
        self.weights = nn.Parameter(weights)

    def forward(self) -> Tensor:
        return self.masked(diagonal_maps(self.weights, self.edge_dim, self.node_dim))


def _require_narrow_edges(kind: str, layout: StalkLayout, edges: Tensor) -> None:
    """Maps with orthonormal rows need ``d_e <= d_u, d_v`` on every edge: refuse the first that is wider."""
    node_dims, edge_dims = torch.tensor(layout.node_dims), torch.tensor(layout.edge_dims, dtype=torch.long)
    too_wide = (edge_dims > node_dims[edges].amin(dim=0)).nonzero().flatten() if edges.numel() else []
    if not edges.numel() and layout.max_edge_dim > layout.max_node_dim:
        raise ValueError(f"CellularSheaf: {kind} maps need d_e <= d_u; got edge_dim={layout.max_edge_dim} > {layout.max_node_dim}")
    if len(too_wide):
        e = int(too_wide[0])
        u, v = edges[:, e].tolist()
        raise ValueError(
            f"CellularSheaf: {kind} maps need d_e <= d_u, d_v; edge {e}=({u}, {v}) has "
            f"d_e={layout.edge_dims[e]}, d_u={layout.node_dims[u]}, d_v={layout.node_dims[v]}"
        )


class ProjectionMaps(RestrictionMaps):
    """The fixed coordinate projections ``[2, E, D_e, D]``: ``F[:, e] = [I_{d_e} 0]`` (no parameters)."""

    kind = "projection"

    def __init__(self, layout: StalkLayout, edges: Tensor):
        _require_narrow_edges(self.kind, layout, edges)
        super().__init__(layout, edges)
        eye = torch.eye(self.edge_dim, self.node_dim).expand(2, edges.shape[1], -1, -1)
        self.register_buffer("fixed", self.masked(eye.clone()), persistent=False)  # rebuilt from the layout, never saved

    def forward(self) -> Tensor:
        return self.fixed


class OrthogonalMaps(RestrictionMaps):
    kind = "orthogonal"

    def __init__(self, layout: StalkLayout, edges: Tensor, init: str = "identity"):
        _require_narrow_edges(self.kind, layout, edges)
        super().__init__(layout, edges)
        generators = torch.zeros(2, edges.shape[1], self.node_dim, self.node_dim)
        if init == "random":
            generators = torch.randn_like(generators)
        self.generators = nn.Parameter(generators)
        node = layout.node_mask[edges]  # [2, E, D]: the skew generator lives in the d_u x d_u block
        block = None if layout.uniform else node[..., :, None] & node[..., None, :]
        self.register_buffer("block", block, persistent=False)

    def forward(self) -> Tensor:
        generators = self.generators if self.block is None else self.generators * self.block
        return self.masked(orthogonal_maps(generators, self.edge_dim))


class GeneralMaps(RestrictionMaps):
    kind = "general"

    def __init__(self, layout: StalkLayout, edges: Tensor, init: str = "identity"):
        super().__init__(layout, edges)
        shape = (2, edges.shape[1], self.edge_dim, self.node_dim)
        matrices = torch.eye(self.edge_dim, self.node_dim).expand(shape).clone()
        if init == "random":
            matrices = torch.randn(shape) / self.node_dim**0.5
        self.matrices = nn.Parameter(matrices)

    def forward(self) -> Tensor:
        return self.masked(self.matrices)


class FixedMaps(RestrictionMaps):
    """User-given maps: ``(F_u, F_v)`` each ``[E, d_e, d]`` (uniform) or a list of ``E`` matrices
    ``[d_e, d_u]`` / ``[d_e, d_v]`` (heterogeneous). Tensors that require grad stay in the graph."""

    def __init__(self, layout: StalkLayout, edges: Tensor, maps: Sequence):
        super().__init__(layout, edges)
        if len(maps) != 2:
            raise ValueError("CellularSheaf: fixed maps must be a pair (F_u, F_v)")
        stacked = torch.stack([self._padded(layout, edges, side, maps[side]) for side in (0, 1)])
        self.anchor = self.anchor.to(stacked)
        if stacked.requires_grad:
            self.computed = stacked  # computed maps (e.g. from a SheafLearner): keep the autograd graph
        else:
            self.computed = None
            self.register_buffer("fixed", stacked)

    def forward(self) -> Tensor:
        return self.fixed if self.computed is None else self.computed

    @staticmethod
    def _padded(layout: StalkLayout, edges: Tensor, side: int, value) -> Tensor:
        name = "F_u" if side == 0 else "F_v"
        count = edges.shape[1]
        nodes = edges[side].tolist()
        if isinstance(value, Tensor) and value.dim() == 3:
            expected = (count, layout.max_edge_dim, layout.max_node_dim)
            if not layout.uniform or tuple(value.shape) != expected:
                raise ValueError(f"CellularSheaf: fixed {name} must have shape {list(expected)}, got {list(value.shape)}")
            if not torch.isfinite(value).all():
                raise ValueError(f"CellularSheaf: fixed {name} has non-finite entries")
            return value
        if len(value) != count:
            raise ValueError(f"CellularSheaf: fixed {name} has {len(value)} matrices for {count} edges")
        rows = []
        for e, matrix in enumerate(value):
            matrix = torch.as_tensor(matrix)
            shape = (layout.edge_dims[e], layout.node_dims[nodes[e]])
            if tuple(matrix.shape) != shape:
                raise ValueError(f"CellularSheaf: fixed {name}[{e}] must have shape {list(shape)}, got {list(matrix.shape)}")
            rows.append(nn.functional.pad(matrix, (0, layout.max_node_dim - shape[1], 0, layout.max_edge_dim - shape[0])))
        if not rows:
            return torch.zeros(0, layout.max_edge_dim, layout.max_node_dim)
        stacked = torch.stack(rows)
        if not torch.isfinite(stacked).all():
            raise ValueError(f"CellularSheaf: fixed {name} has non-finite entries")
        return stacked


def make_maps(kind, layout: StalkLayout, edges: Tensor, init: str = "identity") -> RestrictionMaps:
    """The :class:`RestrictionMaps` for a kind name or a fixed ``(F_u, F_v)`` pair."""
    if init not in ("identity", "random"):
        raise ValueError(f"CellularSheaf: init must be 'identity' or 'random', got {init!r}")
    if isinstance(kind, str):
        classes = {"identity": IdentityMaps, "projection": ProjectionMaps, "diagonal": DiagonalMaps,
                   "orthogonal": OrthogonalMaps, "general": GeneralMaps}
        if kind not in classes:
            raise ValueError(f"CellularSheaf: unknown maps kind {kind!r}; expected one of {MAP_KINDS} or a pair of tensors")
        if kind in ("identity", "projection"):  # fixed: no init
            return classes[kind](layout, edges)
        return classes[kind](layout, edges, init=init)
    return FixedMaps(layout, edges, kind)
