r"""The LatentToM training losses, each a function of tensors (no modules are owned here).

Notation: ``B`` samples, ``N`` agents, edges ``e = (u, v)`` of the agent graph, ``P = 2E`` directed
pairs ``u -> v``; ``sg`` is stop-gradient (``detach``). Every loss is averaged over the batch and,
unlike the paper, each squared norm is divided by the dimension it is taken in (a per-coordinate
mean), so the weights ``alpha, beta, gamma`` do not depend on the embedding sizes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from sheafpolicy.sheaf import CellularSheaf

__all__ = [
    "diffusion_loss",
    "consensus_loss",
    "tom_errors",
    "tom_loss",
    "confidence_targets",
    "confidence_loss",
    "binary_entropy",
]


def diffusion_loss(eps_pred: Tensor, eps: Tensor) -> Tensor:
    r"""Epsilon-prediction loss of one diffusion head: :math:`\mathrm{mean}\,\|\hat\epsilon_\theta(a_k, k, h) - \epsilon\|^2`
    over ``[B, T, A]``."""
    if eps_pred.shape != eps.shape:
        raise ValueError(f"diffusion_loss: shapes differ, {tuple(eps_pred.shape)} vs {tuple(eps.shape)}")
    return F.mse_loss(eps_pred, eps)


def _edge_dim_scale(sheaf: CellularSheaf) -> float:
    dims = sheaf.edge_dims
    return 1.0 / (sum(dims) / len(dims)) if dims else 0.0


def consensus_loss(sheaf: CellularSheaf, h_con: Sequence[Tensor]) -> Tensor:
    r"""The sheaf (first-cohomology) consistency loss, via the sheaf energy:

    .. math:: L_{nc} = \frac{1}{B d_e} \sum_b \sum_{e=(u,v)} \|F_{u \trianglelefteq e} h_u^{con} - F_{v \trianglelefteq e} h_v^{con}\|^2
              = \frac{1}{B d_e} \sum_b x_b^\top L_{\mathcal F} x_b .

    ``h_con``: one ``[B, d_u]`` per agent; ``d_e`` the edge-stalk dim (the mean when they differ).
    """
    energy = sheaf.energy(sheaf.pack(list(h_con)))  # [B]
    return energy.mean() * _edge_dim_scale(sheaf)


def tom_errors(predicted: Sequence[Tensor], target_ego: Sequence[Tensor]) -> Tensor:
    r"""Per-sample ToM errors ``[B, P]``: :math:`\|\psi_{u\to v}(h_u^{con}) - sg(h_v^{ego})\|^2 / d^{ego}_v` for each directed pair.

    ``predicted[p]`` is :math:`\psi_{u\to v}(h_u^{con})` (computed from ``u``'s consensus embedding
    only); ``target_ego[p]`` is :math:`h_v^{ego}`, detached here so L_tom never moves ``v``'s ego
    encoder -- its gradient goes to the predictor and to ``u``'s consensus encoder.
    """
    if len(predicted) != len(target_ego):
        raise ValueError(f"tom_errors: {len(predicted)} predictions for {len(target_ego)} targets")
    if not predicted:
        raise ValueError("tom_errors: the graph has no edges, so there is nothing to predict")
    return torch.stack([(p - t.detach()).square().mean(-1) for p, t in zip(predicted, target_ego)], dim=-1)


def tom_loss(errors: Tensor) -> Tensor:
    r"""Theory-of-mind loss from :func:`tom_errors` ``[B, P]``:

    .. math:: L_{tom} = \frac{1}{B} \sum_b \sum_{(u \to v)} \frac{1}{d^{ego}_v} \|\psi_{u\to v}(h_u^{con}) - sg(h_v^{ego})\|^2 ,

    both directions of every edge, as in the paper (whose predictor also took :math:`h_v^{ego}` as
    an input; here it does not).
    """
    return errors.sum(-1).mean()


def confidence_targets(errors: Tensor, sources: Tensor, num_agents: int) -> Tensor:
    r"""The task signal the confidence heads learn from, ``[B, N]`` in (0, 1), no gradient:

    .. math:: q_u = \frac{\bar e}{\bar e + e_u}, \qquad e_u = \mathrm{mean}_{v \in N(u)} \mathrm{err}_{u \to v}, \qquad \bar e = \mathrm{mean}_{b, u}\, e_u .

    An agent whose consensus embedding predicts its neighbours' ego embeddings better than average
    gets ``q > 1/2``, a worse one ``q < 1/2``. ``errors [B, P]`` from :func:`tom_errors`;
    ``sources [P]`` the predicting agent of each pair. An agent without neighbours gets ``1/2``.
    """
    errors = errors.detach()
    total = errors.new_zeros(errors.shape[0], num_agents).index_add_(1, sources, errors)
    count = errors.new_zeros(num_agents).index_add_(0, sources, errors.new_ones(sources.shape))
    mean_error = total / count.clamp_min(1)
    has = count > 0  # masks, not boolean indexing: no shape depends on the data (no device sync)
    scale = (mean_error * has).sum() / (has.sum() * errors.shape[0]).clamp_min(1) + 1e-8
    q = scale / (scale + mean_error)
    return torch.where(has, q, torch.full_like(q, 0.5))


def binary_entropy(c: Tensor) -> Tensor:
    r""":math:`H(c) = -c \log c - (1 - c)\log(1 - c)` (nats), elementwise; maximal (``log 2``) at ``c = 1/2``."""
    c = c.clamp(1e-6, 1 - 1e-6)
    return -(c * c.log() + (1 - c) * (1 - c).log())


def confidence_loss(
    sheaf: CellularSheaf,
    h_con: Sequence[Tensor],
    confidence_logits: Tensor,
    targets: Tensor,
    entropy_weight: float,
) -> dict[str, Tensor]:
    r"""Directional consensus with learned confidences :math:`c_u = \sigma(z_u)`, ``confidence_logits [B, N]``:

    .. math::
        L_{conf} = \underbrace{\frac{1}{B d_e}\sum_b \sum_{e=(u,v)} (1 + |c_u - c_v|)
            \big[\mathbf 1_{c_u \ge c_v} \|F_v h_v - sg(F_u h_u)\|^2 + \mathbf 1_{c_v \ge c_u} \|F_u h_u - sg(F_v h_v)\|^2\big]}_{\text{align: the less confident moves}}
        + \underbrace{\frac{1}{B}\sum_b \sum_u \mathrm{BCE}(c_u, q_u)}_{\text{calibrate}}
        + \underbrace{\lambda_{ent} \frac{1}{B}\sum_b \sum_u (\log 2 - H(c_u))}_{\text{keep } c \text{ near } 1/2}

    * align: the paper's one-way consistency; the stop-gradient is on the more confident side, so
      only the less confident embedding is pulled. The weights and the indicator use ``sg(c)``:
      otherwise the term would only teach the heads to make ``c_u = c_v``.
    * calibrate: the task signal (NOTES.md point 2), ``q`` from :func:`confidence_targets`.
    * entropy: the paper prints ``+ lambda_ent H(c)``, which pushes ``c`` to 0 or 1; its stated
      purpose (keep ``c`` near 1/2 early on) needs ``- H``, written here as ``log 2 - H >= 0``.

    Returns ``{"conf": total, "conf_align", "conf_calibration", "conf_entropy"}``.
    """
    c = torch.sigmoid(confidence_logits)
    f_u, f_v = sheaf.restriction_maps()  # [E, d_e, d] (zero-padded for heterogeneous stalks)
    width = f_u.shape[-1]
    x = torch.stack([F.pad(h, (0, width - h.shape[-1])) for h in h_con], dim=-2)  # [B, N, d]
    src, dst = sheaf.edges.to(x.device)
    side_u = torch.einsum("eij,bej->bei", f_u.to(x), x[:, src])
    side_v = torch.einsum("eij,bej->bei", f_v.to(x), x[:, dst])
    c_u, c_v = c.detach()[:, src], c.detach()[:, dst]  # [B, E]
    weight = 1.0 + (c_u - c_v).abs()
    pull_v = (side_v - side_u.detach()).square().sum(-1)
    pull_u = (side_u - side_v.detach()).square().sum(-1)
    align = (weight * ((c_u >= c_v) * pull_v + (c_v >= c_u) * pull_u)).sum(-1).mean() * _edge_dim_scale(sheaf)
    calibration = F.binary_cross_entropy_with_logits(confidence_logits, targets, reduction="none").sum(-1).mean()
    entropy = entropy_weight * (math.log(2.0) - binary_entropy(c)).sum(-1).mean()
    return {
        "conf": align + calibration + entropy,
        "conf_align": align,
        "conf_calibration": calibration,
        "conf_entropy": entropy,
    }
