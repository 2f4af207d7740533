r"""Reusable checks of a sheaf's operators against a dense reference built from its maps.

Each check raises ``AssertionError`` with a message naming the property that failed, so
they drop into any test runner. Work in float64 (``sheaf.double()``) for tight tolerances.
:func:`check_operator` checks an operator function of your own (``fn(x) -> L x`` and others)
against the same reference, without subclassing :class:`~sheafpolicy.CellularSheaf`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sheafpolicy.graph import AgentGraph
from sheafpolicy.sheaf import CellularSheaf


def _close(actual: Tensor, expected: Tensor, what: str, atol: float, rtol: float = 1e-6) -> None:
    if actual.shape != expected.shape:
        raise AssertionError(f"{what}: shape {list(actual.shape)} != {list(expected.shape)}")
    err = (actual - expected).abs().max().item() if actual.numel() else 0.0
    scale = expected.abs().max().item() if expected.numel() else 0.0
    if err > atol + rtol * scale:
        raise AssertionError(f"{what}: max abs error {err:.3g} > {atol + rtol * scale:.3g}")


def dense_coboundary(sheaf: CellularSheaf) -> Tensor:
    r"""The reference ``δ`` as a dense block matrix ``[sum d_e, sum d_u]``, built edge by edge
    from ``sheaf.restriction_maps()``: block ``(e, u)`` is ``-F_u[e]``, block ``(e, v)`` is ``F_v[e]``."""
    f_u, f_v = (m.detach() for m in sheaf.restriction_maps())
    nd, ed = sheaf.node_dims, sheaf.edge_dims
    node_start = [sum(nd[:u]) for u in range(len(nd))]
    delta = torch.zeros(sum(ed), sum(nd), dtype=f_u.dtype)
    row = 0
    for e, (u, v) in enumerate(sheaf.graph.edges.T.tolist()):
        de = ed[e]
        delta[row : row + de, node_start[u] : node_start[u] + nd[u]] -= f_u[e, :de, : nd[u]]
        delta[row : row + de, node_start[v] : node_start[v] + nd[v]] += f_v[e, :de, : nd[v]]
        row += de
    return delta


def _random_cochain(sheaf: CellularSheaf, batch: int, dtype, generator=None) -> Tensor:
    flat = torch.randn(batch, sum(sheaf.node_dims), dtype=dtype, generator=generator)
    return sheaf.unflatten(flat)


def _edge_cochain(sheaf: CellularSheaf, flat: Tensor) -> Tensor:
    """A flat 1-cochain ``[..., sum d_e]`` in the public layout (``[..., E, d_e]`` for uniform stalks)."""
    return flat.unflatten(-1, (sheaf.num_edges, sheaf.layout.max_edge_dim)) if sheaf.layout.uniform else flat


def _edge_flat(sheaf: CellularSheaf, y: Tensor) -> Tensor:
    return y.flatten(-2) if sheaf.layout.uniform else y


def dense_normalized_laplacian(sheaf: CellularSheaf, rtol: float = 1e-6) -> Tensor:
    r"""The reference :math:`D^{-1/2} L D^{-1/2}` (pseudo-inverse root of each diagonal block), dense."""
    delta = dense_coboundary(sheaf)
    laplacian = delta.T @ delta
    root = torch.zeros_like(laplacian)
    start = 0
    for d in sheaf.node_dims:
        block = laplacian[start : start + d, start : start + d]
        values, vectors = torch.linalg.eigh(block)
        cutoff = rtol * max(values.abs().max().item(), 1e-30)
        inv = torch.where(values > cutoff, values.clamp_min(1e-30).rsqrt(), torch.zeros_like(values))
        root[start : start + d, start : start + d] = vectors @ torch.diag(inv) @ vectors.T
        start += d
    return root @ laplacian @ root


#: operator name -> (input cells, output cells): what :func:`check_operator` compares with
OPERATORS = {
    "laplacian": ("node", "node"),
    "normalized_laplacian": ("node", "node"),
    "coboundary": ("node", "edge"),
    "coboundary_transpose": ("edge", "node"),
}


def check_operator(fn, sheaf: CellularSheaf, operator: str = "laplacian", x: Tensor | None = None, atol: float = 1e-8) -> None:
    r"""Check a user's operator function against the dense reference built from ``sheaf``'s maps.

    ``fn`` takes a batched cochain in the sheaf's public layout and returns one:

    - ``"laplacian"``: ``fn(x) = L x`` (0-cochain -> 0-cochain);
    - ``"normalized_laplacian"``: ``fn(x) = D^{-1/2} L D^{-1/2} x``;
    - ``"coboundary"``: ``fn(x) = δx`` (0-cochain -> 1-cochain ``[..., E, d_e]``, flat for heterogeneous stalks);
    - ``"coboundary_transpose"``: ``fn(y) = δᵀy`` (1-cochain -> 0-cochain).

    Checks the output's shape (batch dims kept) and values on ``x`` (default: random cochains
    with a batch of 3) and that ``fn`` is linear.
    """
    if operator not in OPERATORS:
        raise ValueError(f"check_operator: operator must be one of {sorted(OPERATORS)}, got {operator!r}")
    delta = dense_coboundary(sheaf)
    reference = {
        "laplacian": delta.T @ delta,
        "normalized_laplacian": dense_normalized_laplacian(sheaf) if delta.numel() else delta.T @ delta,
        "coboundary": delta,
        "coboundary_transpose": delta.T,
    }[operator]
    public = {"node": sheaf.unflatten, "edge": lambda f: _edge_cochain(sheaf, f)}
    flatten = {"node": sheaf.flatten, "edge": lambda y: _edge_flat(sheaf, y)}
    cells_in, cells_out = OPERATORS[operator]
    generator = torch.Generator().manual_seed(0)
    flat = torch.randn(3, reference.shape[1], dtype=delta.dtype, generator=generator)
    if x is not None:
        flat = flatten[cells_in](x).to(delta.dtype)
    with torch.no_grad():
        out = fn(public[cells_in](flat))
        expected = flat @ reference.T
        shape = list(public[cells_out](expected).shape)
        if not isinstance(out, Tensor) or list(out.shape) != shape:
            got = list(out.shape) if isinstance(out, Tensor) else type(out).__name__
            raise AssertionError(f"{operator}: fn returned {got}, expected shape {shape}")
        _close(flatten[cells_out](out).to(delta.dtype), expected, f"{operator}: fn(x) == dense reference", atol)
        other = torch.randn(flat.shape, dtype=delta.dtype, generator=generator)
        combined = flatten[cells_out](fn(public[cells_in](2.0 * flat - 3.0 * other))).to(delta.dtype)
        linear = 2.0 * flatten[cells_out](out).to(delta.dtype) - 3.0 * flatten[cells_out](fn(public[cells_in](other))).to(delta.dtype)
        _close(combined, linear, f"{operator}: fn is linear", 1e2 * atol)


def check_sheaf_laplacian(sheaf: CellularSheaf, x: Tensor | None = None, atol: float = 1e-8) -> None:
    r"""``L = δᵀδ``, symmetric PSD; matrix-free = sparse = dense; :math:`x^\top L x` = ``energy(x)``;
    the sparse ``δ`` equals the reference; the normalised spectrum lies in ``[0, 2]``."""
    delta = dense_coboundary(sheaf)
    dtype = delta.dtype
    reference = delta.T @ delta
    _close(sheaf.coboundary_matrix().to_dense().detach(), delta, "coboundary_matrix == dense δ", atol)
    sparse = sheaf.laplacian_matrix().to_dense().detach()
    _close(sparse, reference, "laplacian_matrix == δᵀδ", atol)
    _close(sparse, sparse.T, "L is symmetric", atol)
    if reference.numel():
        low = torch.linalg.eigvalsh(reference)[0].item()
        scale = max(reference.abs().max().item(), 1.0)
        if low < -1e-8 * scale * reference.shape[0]:
            raise AssertionError(f"L is positive semi-definite: smallest eigenvalue {low:.3g}")
    if x is None:
        x = _random_cochain(sheaf, 3, dtype)
    flat = sheaf.flatten(x).detach()
    with torch.no_grad():
        _close(sheaf.flatten(sheaf.laplacian(x)), flat @ reference.T, "matrix-free L x == dense L x", atol)
        _close(sheaf.flatten(sheaf.coboundary_transpose(sheaf.coboundary(x))), flat @ reference.T, "δᵀ(δx) == L x", atol)
        quadratic = torch.einsum("...i,ij,...j->...", flat, reference, flat)
        _close(sheaf.energy(x), quadratic, "energy(x) == xᵀ L x", atol)
        if sheaf.num_edges:
            normalized = sheaf.laplacian_matrix(normalized=True).to_dense()
            values = torch.linalg.eigvalsh(normalized.double())
            if values[0] < -1e-7 or values[-1] > 2 + 1e-7:
                raise AssertionError(f"normalised spectrum in [0, 2]: got [{values[0]:.6g}, {values[-1]:.6g}]")


def check_cohomology(sheaf: CellularSheaf, x: Tensor | None = None, atol: float = 1e-8) -> None:
    r"""Rank-nullity :math:`\dim H^0 - \dim H^1 = \dim C^0 - \dim C^1`; the basis of :math:`H^0` is
    orthonormal and in ``ker δ`` (matching the reference rank); ``project`` is idempotent, lands in
    ``ker δ`` and leaves ``x - project(x)`` orthogonal to :math:`H^0`."""
    delta = dense_coboundary(sheaf)
    h0, h1 = sheaf.cohomology()
    c0, c1 = delta.shape[1], delta.shape[0]
    if h0 - h1 != c0 - c1:
        raise AssertionError(f"rank-nullity: dim H0 - dim H1 = {h0 - h1} != dim C0 - dim C1 = {c0 - c1}")
    rank = int(torch.linalg.matrix_rank(delta)) if delta.numel() else 0
    if h0 != c0 - rank:
        raise AssertionError(f"dim H0 = {h0} != dim C0 - rank δ = {c0 - rank}")
    basis = sheaf.global_sections().to(delta)
    _close(basis.T @ basis, torch.eye(basis.shape[1], dtype=delta.dtype), "global_sections orthonormal", atol)
    _close(delta @ basis, torch.zeros(c1, basis.shape[1], dtype=delta.dtype), "global_sections in ker δ", 1e3 * atol)
    if x is None:
        x = _random_cochain(sheaf, 2, delta.dtype)
    with torch.no_grad():
        p = sheaf.project(x)
        _close(sheaf.project(p), p, "project is idempotent", 1e3 * atol)
        _close(sheaf.energy(p), torch.zeros_like(sheaf.energy(p)), "project lands in ker δ", 1e3 * atol)
        residual = sheaf.flatten(x - p)
        _close(residual @ basis, torch.zeros(*residual.shape[:-1], basis.shape[1], dtype=delta.dtype), "x - project(x) ⟂ H0", 1e3 * atol)


def check_diffusion(sheaf: CellularSheaf, x: Tensor | None = None, steps: int = 30, atol: float = 1e-8) -> None:
    r"""For :math:`0 < \eta < 2/\lambda_{\max}`, ``diffuse`` approaches ``project(x)`` no slower than
    :math:`\rho^T`, :math:`\rho = \max_{\lambda \ne 0} |1 - \eta\lambda|`; above the bound it diverges
    (and is refused unless ``check_stability=False``)."""
    reference = dense_coboundary(sheaf)
    reference = reference.T @ reference
    if not sheaf.num_edges:
        return
    values = torch.linalg.eigvalsh(reference)
    lam_max = values[-1].item()
    if lam_max <= 1e-9:
        return
    nonzero = values[values > 1e-9 * lam_max]
    if x is None:
        x = _random_cochain(sheaf, 2, reference.dtype)
    with torch.no_grad():
        target = sheaf.project(x)
        start = (sheaf.flatten(x) - sheaf.flatten(target)).norm(dim=-1)
        for fraction in (0.3, 1.0, 1.9):
            eta = fraction / lam_max
            rho = (1 - eta * nonzero).abs().max().item()
            err = (sheaf.flatten(sheaf.diffuse(x, steps, eta=eta)) - sheaf.flatten(target)).norm(dim=-1)
            bound = rho**steps * start * (1 + 1e-6) + 1e3 * atol
            if bool((err > bound).any()):
                raise AssertionError(f"diffuse(eta={eta:.4g}) error {err.max():.3g} above rate bound {bound.max():.3g}")
        auto = (sheaf.flatten(sheaf.diffuse(x, steps)) - sheaf.flatten(target)).norm(dim=-1)
        if bool((auto > start * (1 + 1e-6) + 1e3 * atol).any()):
            raise AssertionError("diffuse(eta=None) moved away from project(x)")
        unstable = 2.2 / lam_max
        try:
            sheaf.diffuse(x, 1, eta=unstable)
        except ValueError:
            pass
        else:
            raise AssertionError(f"diffuse accepted the unstable eta={unstable:.4g} >= 2/lambda_max")
        # push along the top eigenvector, whose factor |1 - eta * lambda_max| = 1.2 > 1
        top = torch.linalg.eigh(reference)[1][:, -1]
        flat = sheaf.flatten(x)
        along = flat @ top
        sign = torch.where(along >= 0, 1.0, -1.0).to(flat)
        kicked = sheaf.unflatten(flat + (sign * (flat.norm(dim=-1) + 1))[..., None] * top)
        start = (sheaf.flatten(kicked) - sheaf.flatten(sheaf.project(kicked))).norm(dim=-1)
        blown = sheaf.diffuse(kicked, steps, eta=unstable, check_stability=False)
        blown = (sheaf.flatten(blown) - sheaf.flatten(sheaf.project(kicked))).norm(dim=-1)
        if bool((blown <= start).any()):
            raise AssertionError(f"diffuse(eta={unstable:.4g} > 2/lambda_max) did not diverge")


def permute_sheaf(sheaf: CellularSheaf, perm: Tensor) -> CellularSheaf:
    """The same sheaf with node ``i`` renamed ``perm[i]`` (maps follow their edges; an edge whose
    orientation flips swaps its two maps)."""
    perm = torch.as_tensor(perm, dtype=torch.long)
    graph: AgentGraph = sheaf.graph.relabel(perm)
    f_u, f_v = (m.detach() for m in sheaf.restriction_maps())
    old_u, old_v = perm[sheaf.graph.edges]
    new = graph.edges
    key_old = torch.minimum(old_u, old_v) * graph.num_nodes + torch.maximum(old_u, old_v)
    index = torch.argsort(key_old)  # canonical order of the relabelled edges
    flipped = (old_u > old_v)[index]
    g_u = torch.where(flipped[:, None, None], f_v[index], f_u[index])
    g_v = torch.where(flipped[:, None, None], f_u[index], f_v[index])
    node_dims = [0] * graph.num_nodes
    for i, d in enumerate(sheaf.node_dims):
        node_dims[int(perm[i])] = d
    edge_dims = [sheaf.edge_dims[int(i)] for i in index]
    if sheaf.layout.uniform:
        return CellularSheaf(graph, node_dims, edge_dims, maps=(g_u, g_v))
    rows_u = [g_u[e, : edge_dims[e], : node_dims[u]] for e, u in enumerate(new[0].tolist())]
    rows_v = [g_v[e, : edge_dims[e], : node_dims[v]] for e, v in enumerate(new[1].tolist())]
    return CellularSheaf(graph, node_dims, edge_dims, maps=(rows_u, rows_v))


def check_permutation_equivariance(sheaf: CellularSheaf, perm: Tensor, x: Tensor | None = None, atol: float = 1e-8) -> None:
    """Relabelling the nodes commutes with ``laplacian``, ``diffuse`` and ``project``, and keeps
    ``energy``, ``consistency_radius`` and the cohomology."""
    perm = torch.as_tensor(perm, dtype=torch.long)
    other = permute_sheaf(sheaf, perm)
    dtype = sheaf.restriction_maps()[0].dtype
    if x is None:
        x = _random_cochain(sheaf, 2, dtype)
    parts = sheaf.unpack(x)
    moved = [None] * len(parts)
    for i, part in enumerate(parts):
        moved[int(perm[i])] = part
    y = other.pack(moved)

    def relabel(z: Tensor) -> Tensor:
        out = [None] * len(parts)
        for i, part in enumerate(sheaf.unpack(z)):
            out[int(perm[i])] = part
        return other.pack(out)

    with torch.no_grad():
        _close(other.laplacian(y), relabel(sheaf.laplacian(x)), "laplacian commutes with relabelling", atol)
        _close(other.energy(y), sheaf.energy(x), "energy is invariant under relabelling", atol)
        _close(other.consistency_radius(y), sheaf.consistency_radius(x), "consistency_radius is invariant", atol)
        _close(other.diffuse(y, 5, eta=None), relabel(sheaf.diffuse(x, 5, eta=None)), "diffuse commutes with relabelling", 1e3 * atol)
        _close(other.project(y), relabel(sheaf.project(x)), "project commutes with relabelling", 1e3 * atol)
    if other.cohomology() != sheaf.cohomology():
        raise AssertionError(f"cohomology changed under relabelling: {sheaf.cohomology()} -> {other.cohomology()}")
