r"""Sheaf cohomology of a graph: :math:`H^0 = \ker\delta`, :math:`H^1 = C^1 / \operatorname{im}\delta`.

These routines take the dense coboundary ``δ: [dim C¹, dim C⁰]`` and use an SVD, so they
are meant for the graph sizes where cohomology is asked for (thousands of coordinates),
not for the hot path. Cochains here are flat: ``[..., dim C⁰]``.

.. math::
    \dim H^0 - \dim H^1 = \dim C^0 - \dim C^1 \quad\text{(rank-nullity)}.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def _rank_tolerance(singular: Tensor, shape: tuple[int, int], tol: float | None = None) -> float:
    """``tol`` when given (checked), else float rounding: ``max(shape) * σ_max * eps * 10``."""
    if tol is not None:
        if not (tol >= 0 and math.isfinite(tol)):
            raise ValueError(f"cohomology: tol must be a finite number >= 0, got {tol}")
        return float(tol)
    top = float(singular.max()) if singular.numel() else 0.0
    return max(shape) * top * torch.finfo(singular.dtype).eps * 10


def global_sections(delta: Tensor, tol: float | None = None) -> Tensor:
    """Orthonormal basis of ``ker δ`` as the columns of ``[dim C⁰, dim H⁰]``; singular values ``<= tol`` count as zero."""
    n = delta.shape[1]
    if delta.shape[0] == 0:
        _rank_tolerance(delta.new_zeros(0), (0, n), tol)  # checks tol
        return torch.eye(n, dtype=delta.dtype, device=delta.device)
    _, singular, vh = torch.linalg.svd(delta, full_matrices=True)
    rank = int((singular > _rank_tolerance(singular, tuple(delta.shape), tol)).sum())
    return vh[rank:].transpose(0, 1)


def cohomology_dims(delta: Tensor, tol: float | None = None) -> tuple[int, int]:
    """``(dim H⁰, dim H¹) = (dim C⁰ - rank δ, dim C¹ - rank δ)``, rank counting singular values ``> tol``."""
    m, n = delta.shape
    if m == 0 or n == 0:
        _rank_tolerance(delta.new_zeros(0), (m, n), tol)
        return n, m
    singular = torch.linalg.svdvals(delta)
    rank = int((singular > _rank_tolerance(singular, (m, n), tol)).sum())
    return n - rank, m - rank


def project(x: Tensor, basis: Tensor) -> Tensor:
    r"""Orthogonal projection onto :math:`H^0`: :math:`B B^\top x` (the nearest global section), ``[..., n] -> [..., n]``."""
    return (x @ basis) @ basis.transpose(0, 1)


def harmonic_extension(x: Tensor, laplacian: Tensor, boundary: Tensor) -> Tensor:
    r"""Keep ``x`` on the boundary coordinates, fill the rest to minimise ``||δx||²``.

    Solves :math:`L_{II} x_I = -L_{IB} x_B` (least norm where :math:`L_{II}` is singular).

    Args:
        x: flat cochain ``[..., n]``; interior values are ignored.
        laplacian: dense ``L`` ``[n, n]``.
        boundary: bool mask ``[n]`` of the boundary coordinates.
    """
    interior = ~boundary
    l_ii = laplacian[interior][:, interior]
    l_ib = laplacian[interior][:, boundary]
    rhs = -(x[..., boundary] @ l_ib.transpose(0, 1))
    solution = rhs @ torch.linalg.pinv(l_ii, hermitian=True).transpose(0, 1)
    out = x.clone()
    out[..., interior] = solution
    return out
