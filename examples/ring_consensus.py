"""Four robots on a ring agree on where an object is, through a cellular sheaf.

1. Identity maps: every robot reports the object's (x, y) with its own noise; sheaf-Laplacian
   diffusion (only neighbour-to-neighbour messages) brings all four to the average.
2. Learnable orthogonal maps: each robot sees the object in its *own* rotated frame. The maps
   learn the relative rotations from data (energy -> 0), and diffusion then agrees in those frames.

Run: python examples/ring_consensus.py
"""

from __future__ import annotations

import math

import torch

from sheafpolicy import AgentGraph, CellularSheaf


def identity_consensus(generator: torch.Generator) -> None:
    graph = AgentGraph.ring(4)
    sheaf = CellularSheaf(graph, node_dim=2)
    truth = torch.tensor([0.30, -0.10])
    reports = truth + 0.05 * torch.randn(4, 2, generator=generator)
    eta = sheaf.stable_eta()
    print(f"Ring of {graph.num_nodes} robots, {graph.num_edges} edges, identity maps; "
          f"lambda_max = {sheaf.lambda_max():.2f}, stable step eta = {eta:.3f} (< 2/lambda_max = {2 / sheaf.lambda_max():.2f})")
    print("step  disagreement ||dx||^2   robot 0 estimate    robot 2 estimate")
    x = reports
    for step in range(6):
        print(f"{step:>4}  {sheaf.energy(x).item():>20.6f}   ({x[0, 0]:+.4f}, {x[0, 1]:+.4f})   ({x[2, 0]:+.4f}, {x[2, 1]:+.4f})")
        x = sheaf.diffuse(x, 1, eta=eta)
    mean = reports.mean(0)
    print(f"average of the four reports: ({mean[0]:+.4f}, {mean[1]:+.4f}) = project(x), the nearest global section\n")


def learned_frames(generator: torch.Generator) -> None:
    graph = AgentGraph.ring(4)
    angles = torch.tensor([0.0, 0.7, 1.9, -2.4])  # each robot's unknown frame rotation
    rotations = torch.stack([torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) for a in angles])
    points = torch.randn(256, 2, generator=generator)
    local = torch.einsum("nij,bj->bni", rotations.transpose(1, 2), points)  # [256, 4, 2]: what each robot sees
    sheaf = CellularSheaf(graph, node_dim=2, maps="orthogonal")
    identity_energy = CellularSheaf(graph, node_dim=2).energy(local).mean().item()
    optimiser = torch.optim.Adam(sheaf.parameters(), lr=0.05)
    for _ in range(300):
        optimiser.zero_grad()
        loss = sheaf.energy(local).mean()
        loss.backward()
        optimiser.step()
    print("Each robot sees the object in its own rotated frame. Learning orthogonal restriction maps:")
    print(f"  mean disagreement with identity maps: {identity_energy:.4f}")
    print(f"  mean disagreement with learned maps:  {sheaf.energy(local).mean().item():.6f}")
    h0, h1 = sheaf.cohomology()
    print(f"  cohomology of the learned sheaf: dim H0 = {h0} (a 2-D space of consistent estimates), dim H1 = {h1}")
    noisy = local[0] + 0.05 * torch.randn(4, 2, generator=generator)
    agreed = sheaf.diffuse(noisy, 50)
    print(f"  one noisy observation: disagreement {sheaf.energy(noisy).item():.4f} -> {sheaf.energy(agreed).item():.2e} after 50 diffusion steps")


def main() -> None:
    generator = torch.Generator().manual_seed(0)
    identity_consensus(generator)
    learned_frames(generator)


if __name__ == "__main__":
    main()
