r"""Sheaf-Laplacian consensus repair at inference, as message passing that a receiver can run alone.

One round at agent ``v`` with the messages :math:`m_{u \to v}` it received from its neighbours:

.. math:: h_v \leftarrow h_v - \eta\, w_v \sum_{e = \{u, v\}} F_{v \trianglelefteq e}^\top
          \big(F_{v \trianglelefteq e} h_v - F_{u \trianglelefteq e} m_{u \to v}\big),

which is row ``v`` of ``CellularSheaf.diffuse`` when every :math:`m_{u \to v} = h_u` (for two agents
and identity maps: the paper's ``[[1 - eta, eta], [eta, 1 - eta]]``). An edge with no message
contributes nothing.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor

from sheafpolicy.sheaf import CellularSheaf

__all__ = ["local_laplacian", "local_consensus_step"]


def local_laplacian(sheaf: CellularSheaf, v: int, h_v: Tensor, received: Mapping[int, Tensor]) -> Tensor:
    r""":math:`\sum_{u} F_{v}^\top (F_{v} h_v - F_{u} m_{u \to v})` over the neighbours ``u`` in ``received``:
    ``h_v [B, d_v]``, ``received {u: [B, d_u]}`` -> ``[B, d_v]``."""
    f_u, f_v = sheaf.restriction_maps()
    width = f_u.shape[-1]
    edges = sheaf.edges.tolist()
    index = {(a, b): e for e, (a, b) in enumerate(zip(*edges))}
    pad = lambda h: F.pad(h, (0, width - h.shape[-1]))  # noqa: E731
    out = torch.zeros_like(pad(h_v))
    for u, m in received.items():
        if (min(u, v), max(u, v)) not in index:
            raise ValueError(f"agents {u} and {v} are not neighbours, so {u} cannot message {v}")
        e = index[(min(u, v), max(u, v))]
        mine, theirs = (f_u[e], f_v[e]) if v < u else (f_v[e], f_u[e])
        mine, theirs = mine.to(out), theirs.to(out)
        disagreement = pad(h_v) @ mine.T - pad(m) @ theirs.T  # [B, d_e]
        out = out + disagreement @ mine
    return out[..., : h_v.shape[-1]]


def local_consensus_step(
    sheaf: CellularSheaf, v: int, h_v: Tensor, received: Mapping[int, Tensor], eta: float, weight: Tensor | None = None
) -> Tensor:
    """One SL round at agent ``v`` (module docstring); ``weight [B]`` in [0, 1] scales the step."""
    step = eta * local_laplacian(sheaf, v, h_v, received)
    return h_v - (step if weight is None else weight[:, None] * step)
