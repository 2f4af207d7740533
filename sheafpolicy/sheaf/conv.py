r"""A sheaf-diffusion layer as a PyG ``MessagePassing`` module, for users who build sheaf GNNs."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing

from sheafpolicy.sheaf.matrices import inverse_sqrt_blocks
from sheafpolicy.sheaf.operators import degree_blocks
from sheafpolicy.sheaf.sheaf import CellularSheaf


class SheafDiffusionConv(MessagePassing):
    r"""One layer of (Neural) Sheaf Diffusion (Bodnar et al., 2022):

    .. math::
        X' = (1 + \varepsilon) X - \sigma\big(\tilde L_{\mathcal F} (I_N \otimes W_1) X W_2\big),

    with :math:`\tilde L = D^{-1/2} L D^{-1/2}` when ``normalize=True`` (else :math:`L`). The
    message along the directed edge ``s -> t`` of edge ``e`` is
    :math:`F_t^\top (F_t h_t - F_s h_s)`, summed at ``t``; the sum is exactly :math:`(L h)_t`.

    Args:
        channels (int): feature channels ``C`` per stalk coordinate.
        stalk_dim (int): node stalk dim ``d`` (uniform stalks).
        normalize (bool): use the normalised Laplacian (default ``True``).
        act (callable): :math:`\sigma` (default ELU).

    Shapes:
        - **x**: ``[N, d, C]``; **sheaf**: a uniform :class:`CellularSheaf` on the same ``N`` nodes.
        - **output**: ``[N, d, C]``.
    """

    def __init__(self, channels: int, stalk_dim: int, normalize: bool = True, act=nn.functional.elu):
        super().__init__(aggr="add")
        self.channels, self.stalk_dim, self.normalize, self.act = channels, stalk_dim, normalize, act
        self.stalk_mix = nn.Parameter(torch.eye(stalk_dim))
        self.channel_mix = nn.Linear(channels, channels, bias=False)
        self.epsilon = nn.Parameter(torch.zeros(1))

    def forward(self, x: Tensor, sheaf: CellularSheaf) -> Tensor:
        if not sheaf.layout.uniform or sheaf.node_dims[0] != self.stalk_dim:
            raise ValueError(f"SheafDiffusionConv: needs a sheaf with uniform stalks of dim {self.stalk_dim}")
        if x.dim() != 3 or tuple(x.shape[:2]) != (sheaf.num_nodes, self.stalk_dim):
            raise ValueError(
                f"SheafDiffusionConv: x must be [{sheaf.num_nodes}, {self.stalk_dim}, C], got {list(x.shape)}"
            )
        f_u, f_v = sheaf.restriction_maps()
        f_u, f_v = f_u.to(x), f_v.to(x)
        h = self.channel_mix(torch.einsum("ij,njc->nic", self.stalk_mix, x))
        root = None
        if self.normalize:
            root = inverse_sqrt_blocks(degree_blocks(sheaf.edges, torch.stack([f_u, f_v]), sheaf.num_nodes, self.stalk_dim, x))
            h = root @ h
        # directed edges s -> t: both directions of each canonical edge, with the maps of each end
        src = torch.cat([sheaf.edges[0], sheaf.edges[1]])
        dst = torch.cat([sheaf.edges[1], sheaf.edges[0]])
        maps_src, maps_dst = torch.cat([f_u, f_v]), torch.cat([f_v, f_u])
        out = self.propagate(torch.stack([src, dst]), h=h.flatten(1), maps_src=maps_src, maps_dst=maps_dst)
        out = out.view_as(h)
        if root is not None:
            out = root @ out
        return (1 + self.epsilon) * x - self.act(out)

    def message(self, h_i: Tensor, h_j: Tensor, maps_src: Tensor, maps_dst: Tensor) -> Tensor:
        h_i = h_i.view(-1, self.stalk_dim, self.channels)  # target t
        h_j = h_j.view(-1, self.stalk_dim, self.channels)  # source s
        disagreement = maps_dst @ h_i - maps_src @ h_j
        return (maps_dst.transpose(-1, -2) @ disagreement).flatten(1)
