"""The auxiliary networks of LatentToM: ToM predictors and the confidence predictor's trunk."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from sheafpolicy.nn.encoders import MLP

__all__ = ["tom_predictor", "SharedToMPredictor", "confidence_trunk"]


def tom_predictor(con_dim: int, hidden: Sequence[int], ego_dim: int) -> nn.Module:
    r""":math:`\psi_{u\to v}: h_u^{con} \mapsto \hat h^{ego}_{v|u}`, an MLP ``[..., d_con] -> [..., d_ego]``.

    It sees only ``u``'s consensus embedding (the authors' attention predictor attended over a single
    key token -- ``v``'s ego embedding, also the target -- so its softmax was identically 1); an
    agent can therefore run it alone at decentralized inference to estimate its neighbours' state.
    """
    return MLP(con_dim, hidden, ego_dim)


class SharedToMPredictor(nn.Module):
    r"""One predictor for every direction, told who predicts whom (for large N):
    :math:`\psi(h_u^{con}, u, v) = \mathrm{MLP}([h_u^{con}, a_u, b_v])` with learned agent codes ``a, b``.

    ``forward(h [B, d_con], u, v) -> [B, d_ego]`` for one directed pair.
    """

    def __init__(self, num_agents: int, con_dim: int, hidden: Sequence[int], ego_dim: int, id_dim: int = 16):
        super().__init__()
        self.source_code = nn.Embedding(num_agents, id_dim)
        self.target_code = nn.Embedding(num_agents, id_dim)
        self.mlp = MLP(con_dim + 2 * id_dim, hidden, ego_dim)

    def forward(self, h: Tensor, u: int, v: int) -> Tensor:
        ids = torch.tensor([u, v], device=h.device)
        codes = torch.cat([self.source_code(ids[0]), self.target_code(ids[1])]).expand(*h.shape[:-1], -1)
        return self.mlp(torch.cat([h, codes], dim=-1))


def confidence_trunk(con_dim: int, hidden: int) -> nn.Sequential:
    r"""The paper's shared confidence trunk :math:`z = \mathrm{ReLU}(W_2 \mathrm{ReLU}(\mathrm{LN}(W_1 h^{con})))`
    (each agent adds its own head :math:`c_u = \sigma(W_u z_u)`)."""
    return nn.Sequential(nn.Linear(con_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
