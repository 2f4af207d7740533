"""Each LatentToM loss against a hand computation, and the gradient paths each one allows."""

import math

import pytest
import torch

from sheafpolicy.graph import AgentGraph
from sheafpolicy.policy import losses
from sheafpolicy.sheaf import CellularSheaf


def test_consensus_loss_is_the_sheaf_energy_per_coordinate():
    sheaf = CellularSheaf(AgentGraph.chain(3), node_dim=2)
    h = [torch.tensor([[1.0, 0.0], [1.0, 1.0]]), torch.tensor([[0.0, 0.0], [1.0, 1.0]]), torch.tensor([[0.0, 2.0], [1.0, 1.0]])]
    # sample 0: |h0 - h1|^2 + |h1 - h2|^2 = 1 + 4 = 5, per coordinate 2.5; sample 1 agrees: 0
    assert float(losses.consensus_loss(sheaf, h)) == pytest.approx(1.25)


def test_diffusion_loss_is_mse():
    assert float(losses.diffusion_loss(torch.ones(2, 4, 1), torch.zeros(2, 4, 1))) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shapes differ"):
        losses.diffusion_loss(torch.ones(2, 4, 1), torch.zeros(2, 4, 2))


def test_tom_loss_hand_computation_and_detached_target():
    predicted = [torch.tensor([[1.0, 2.0]], requires_grad=True), torch.tensor([[0.0, 0.0]], requires_grad=True)]
    target = [torch.tensor([[0.0, 0.0]], requires_grad=True), torch.tensor([[1.0, 1.0]], requires_grad=True)]
    errors = losses.tom_errors(predicted, target)
    torch.testing.assert_close(errors, torch.tensor([[2.5, 1.0]]))
    loss = losses.tom_loss(errors)
    assert float(loss) == pytest.approx(3.5)
    loss.backward()
    assert all(t.grad is None for t in target)  # the target ego embedding is detached
    torch.testing.assert_close(predicted[0].grad, torch.tensor([[1.0, 2.0]]))  # d/dp mean(p - t)^2 = (p - t)


def test_confidence_targets_rank_agents_by_tom_error():
    errors = torch.tensor([[1.0, 3.0]])  # 0 -> 1 errs 1, 1 -> 0 errs 3
    q = losses.confidence_targets(errors, torch.tensor([0, 1]), 3)  # agent 2 has no neighbour
    torch.testing.assert_close(q, torch.tensor([[2.0 / 3.0, 2.0 / 5.0, 0.5]]))


def test_confidence_loss_hand_computation_and_direction():
    sheaf = CellularSheaf(AgentGraph.chain(2), node_dim=2)
    h0 = torch.tensor([[1.0, 1.0]], requires_grad=True)
    h1 = torch.tensor([[0.0, 0.0]], requires_grad=True)
    logits = torch.tensor([[1.0, -1.0]], requires_grad=True)
    q = torch.tensor([[0.5, 0.5]])
    out = losses.confidence_loss(sheaf, [h0, h1], logits, q, entropy_weight=0.01)
    c0, c1 = 1 / (1 + math.exp(-1)), 1 / (1 + math.exp(1))
    align = (1 + abs(c0 - c1)) * 2.0 / 2  # c0 >= c1: h1 is pulled toward sg(h0); |h1 - h0|^2 = 2, per coordinate
    calibration = sum(-(0.5 * math.log(c) + 0.5 * math.log(1 - c)) for c in (c0, c1))
    entropy = lambda c: -(c * math.log(c) + (1 - c) * math.log(1 - c))  # noqa: E731
    regulariser = 0.01 * sum(math.log(2) - entropy(c) for c in (c0, c1))
    assert float(out["conf_align"]) == pytest.approx(align, rel=1e-5)
    assert float(out["conf_calibration"]) == pytest.approx(calibration, rel=1e-5)
    assert float(out["conf_entropy"]) == pytest.approx(regulariser, rel=1e-5)
    assert float(out["conf"]) == pytest.approx(align + calibration + regulariser, rel=1e-5)
    out["conf_align"].backward(retain_graph=True)
    assert float(h0.grad.abs().sum()) == 0.0  # the more confident side is not moved
    assert float(h1.grad.abs().sum()) > 0.0
    assert logits.grad is None  # the alignment term does not teach the confidences


def test_entropy_regulariser_pulls_confidence_toward_one_half():
    """The paper's printed + lambda H(c) would push c to 0 or 1; the implemented term pushes to 1/2."""
    sheaf = CellularSheaf(AgentGraph.chain(2), node_dim=1)
    h = [torch.zeros(1, 1), torch.zeros(1, 1)]
    logits = torch.tensor([[2.0, -2.0]], requires_grad=True)
    out = losses.confidence_loss(sheaf, h, logits, torch.tensor([[0.5, 0.5]]), entropy_weight=1.0)
    out["conf_entropy"].backward()
    assert float(logits.grad[0, 0]) > 0 > float(logits.grad[0, 1])  # gradient descent moves both logits toward 0
    assert float(losses.binary_entropy(torch.tensor(0.5))) == pytest.approx(math.log(2))


def test_confidence_loss_works_through_rectangular_maps():
    """Heterogeneous stalks (dims 3 and 2) compared in a 2-d edge stalk."""
    sheaf = CellularSheaf(AgentGraph.chain(2), node_dim=[3, 2], edge_dim=2, maps="orthogonal")  # starts at [I 0]
    h = [torch.tensor([[1.0, 2.0, 9.0]]), torch.tensor([[1.0, 0.0]])]
    out = losses.confidence_loss(sheaf, h, torch.tensor([[0.0, 3.0]]), torch.tensor([[0.5, 0.5]]), 0.0)
    # the edge sees (1, 2) vs (1, 0); c1 > c0 pulls h0: weight (1 + |c0 - c1|), |.|^2 = 4
    c0, c1 = 0.5, 1 / (1 + math.exp(-3))
    assert float(out["conf_align"]) == pytest.approx((1 + c1 - c0) * 4 / 2, rel=1e-5)
    assert float(losses.consensus_loss(sheaf, h)) == pytest.approx(4 / 2)
