import pytest
import torch

from sheafpolicy import AgentGraph
from sheafpolicy.sheaf import CellularSheaf, SheafDiffusionConv, SheafLearner


def test_two_agents_one_diffusion_step_is_the_papers_mixing_matrix():
    sheaf = CellularSheaf(AgentGraph.chain(2), 3)
    x = torch.randn(5, 2, 3)
    eta = 0.1
    mixing = torch.tensor([[1 - eta, eta], [eta, 1 - eta]])
    assert torch.allclose(sheaf.diffuse(x, 1, eta=eta), torch.einsum("ij,bjd->bid", mixing, x), atol=1e-6)


def test_coboundary_sign_convention():
    sheaf = CellularSheaf(AgentGraph.chain(2), 1)
    x = torch.tensor([[1.0], [4.0]])
    assert sheaf.coboundary(x).tolist() == [[3.0]]  # F_v x_v - F_u x_u
    assert sheaf.energy(x).item() == 9.0


def test_ring_example_from_the_readme():
    sheaf = CellularSheaf(AgentGraph.ring(4), node_dim=2)
    x = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    assert sheaf.energy(x).item() == pytest.approx(8.0)
    assert sheaf.cohomology() == (2, 2)
    assert sheaf.lambda_max() == pytest.approx(4.0)
    assert torch.allclose(sheaf.diffuse(x, 1, eta=0.25), 0.5 * x)  # x is an eigenvector, lambda = 2


def test_default_eta_is_stable_and_converges_to_the_average():
    sheaf = CellularSheaf(AgentGraph.ring(6), 2)
    x = torch.randn(3, 6, 2)
    eta = sheaf.stable_eta()
    assert 0 < eta < 2 / sheaf.lambda_max()
    assert torch.allclose(sheaf.diffuse(x, 200), x.mean(dim=-2, keepdim=True).expand_as(x), atol=1e-5)


def test_unstable_eta_is_refused_with_the_bound():
    sheaf = CellularSheaf(AgentGraph.ring(4), 2)
    with pytest.raises(ValueError, match=r"2/lambda_max = 0\.5"):
        sheaf.diffuse(torch.zeros(4, 2), 3, eta=0.6)


def test_lambda_max_is_kept_until_the_maps_change(monkeypatch):
    """diffuse checks its step against lambda_max on every call: the eigensolve runs once per maps' value."""
    sheaf = CellularSheaf(AgentGraph.ring(5), 3, maps="general", init="random")
    solves = []
    eigvalsh = torch.linalg.eigvalsh
    monkeypatch.setattr(torch.linalg, "eigvalsh", lambda a: solves.append(1) or eigvalsh(a))
    first, first_eta = sheaf.lambda_max(), sheaf.stable_eta()
    for _ in range(3):
        sheaf.diffuse(torch.randn(5, 3), 2, eta=0.01)
    assert len(solves) == 1 and sheaf.lambda_max() == first
    opt = torch.optim.SGD(sheaf.parameters(), lr=0.5)  # an optimiser step changes the maps in place
    sheaf.energy(torch.randn(5, 3)).backward()
    opt.step()
    fresh = CellularSheaf(AgentGraph.ring(5), 3, maps="general")
    fresh.load_state_dict(sheaf.state_dict())
    assert sheaf.lambda_max() == pytest.approx(fresh.lambda_max()) and sheaf.lambda_max() != first
    assert len(solves) == 3
    assert sheaf.stable_eta() == pytest.approx(fresh.stable_eta()) and sheaf.stable_eta() != first_eta  # kept, then followed
    state = {k: 2 * v for k, v in fresh.state_dict().items()}
    fresh.load_state_dict(state)  # load_state_dict copies in place: recomputed too
    assert fresh.lambda_max() == pytest.approx(4 * sheaf.lambda_max())


def test_confidence_weighted_diffusion_moves_low_confidence_agents_more():
    sheaf = CellularSheaf(AgentGraph.chain(2), 2)
    x = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    weights = torch.tensor([0.1, 1.0])  # agent 0 confident (small step), agent 1 not
    y = sheaf.diffuse(x, 1, eta=0.4, weights=weights)
    moved = (y - x).norm(dim=-1)
    assert moved[1] > 5 * moved[0]
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        sheaf.diffuse(x, 1, eta=0.4, weights=torch.tensor([0.5, 1.5]))


def test_weighted_diffusion_converges_to_a_global_section():
    sheaf = CellularSheaf(AgentGraph.ring(5), 3, maps="orthogonal", init="random")
    x = torch.randn(5, 3)
    y = sheaf.diffuse(x, 2000, weights=torch.tensor([0.2, 1.0, 0.5, 0.9, 0.3]))
    assert sheaf.energy(y).item() < 1e-6 * sheaf.energy(x).item()


def test_projection_maps_are_the_orthogonal_maps_at_their_init_and_learn_nothing():
    """F = [I_{d_e} 0]: an edge compares the first d_e coordinates of its two stalks."""
    graph = AgentGraph.chain(3)
    projection = CellularSheaf(graph, 4, 2, maps="projection")
    assert list(projection.parameters()) == []
    f_u, f_v = projection.restriction_maps()
    assert torch.equal(f_u, torch.eye(2, 4).expand(2, 2, 4)) and torch.equal(f_v, f_u)
    x = torch.randn(5, 3, 4)
    assert torch.equal(projection.coboundary(x), x[:, graph.edges[1], :2] - x[:, graph.edges[0], :2])
    orthogonal = CellularSheaf(graph, 4, 2, maps="orthogonal")  # init "identity": generators 0, exp(0) = I
    assert torch.allclose(projection.laplacian(x), orthogonal.laplacian(x))
    assert projection.cohomology()[0] == 3 * 4 - 2 * 2  # the last two coordinates of every node are free
    square = CellularSheaf(AgentGraph.ring(4), 3, maps="projection")  # d_e = d: the identity maps' operators
    y = torch.randn(2, 4, 3)
    assert torch.allclose(square.laplacian(y), CellularSheaf(AgentGraph.ring(4), 3).laplacian(y))
    hetero = CellularSheaf(graph, [2, 3, 4], [1, 2], maps="projection")
    f_u, _ = hetero.restriction_maps()
    assert torch.equal(f_u[0], torch.nn.functional.pad(torch.eye(1, 2), (0, 2, 0, 1)))  # [I_1 0] in the 1 x 2 block


def test_heterogeneous_stalks_pack_and_unpack():
    sheaf = CellularSheaf(AgentGraph.chain(3), [2, 3, 4], [1, 2], maps="general", init="random")
    parts = [torch.randn(5, d) for d in (2, 3, 4)]
    x = sheaf.pack(parts)
    assert x.shape == (5, 9)
    assert all(torch.equal(a, b) for a, b in zip(sheaf.unpack(x), parts))
    assert sheaf.coboundary(x).shape == (5, 3)
    f_u, f_v = sheaf.restriction_maps()
    assert f_u.shape == (2, 2, 4) and torch.count_nonzero(f_u[0, 1:]) == 0  # edge 0 has d_e = 1


def test_uniform_pack_gives_node_major_cochains():
    sheaf = CellularSheaf(AgentGraph.ring(3), 2)
    parts = [torch.full((4, 2), float(i)) for i in range(3)]
    x = sheaf.pack(parts)
    assert x.shape == (4, 3, 2) and x[0, 2, 0] == 2.0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(node_dim=[2, 3, 2]), "identity maps need"),
        (dict(node_dim=2, edge_dim=3, maps="orthogonal"), "orthogonal maps need d_e <= d_u"),
        (dict(node_dim=[2, 3, 2], edge_dim=[2, 3, 1], maps="projection"), r"projection maps need d_e <= d_u, d_v; edge 1=\(0, 2\) has d_e=3"),
        (dict(node_dim=[2, 3]), "expected 3"),
        (dict(node_dim=0), "positive"),
        (dict(node_dim=2, maps="spline"), "unknown maps kind"),
        (dict(node_dim=2, maps=(torch.zeros(2, 2, 3), torch.zeros(2, 2, 3))), r"shape \[3, 2, 2\]"),
    ],
)
def test_bad_sheaf_construction_is_a_clear_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CellularSheaf(AgentGraph.ring(3), **kwargs)


def test_cochain_shape_mismatch_and_opt_in_finite_check():
    sheaf = CellularSheaf(AgentGraph.ring(3), 2)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 2\]"):
        sheaf.laplacian(torch.zeros(4, 2))
    bad = torch.tensor([[0.0, float("nan")], [0.0, 0.0], [0.0, 0.0]])
    assert torch.isnan(sheaf.laplacian(bad)).any()  # off by default: no sync in hot paths
    checked = CellularSheaf(AgentGraph.ring(3), 2, check_finite=True)
    with pytest.raises(ValueError, match="non-finite"):
        checked.laplacian(bad)


def test_harmonic_extension_on_a_chain_interpolates_linearly():
    sheaf = CellularSheaf(AgentGraph.chain(5), 1).double()
    x = torch.zeros(5, 1, dtype=torch.float64)
    x[0], x[4] = 0.0, 4.0
    out = sheaf.harmonic_extension(x, [0, 4])
    assert torch.allclose(out[:, 0], torch.arange(5, dtype=torch.float64))


def test_consistency_radius_is_the_largest_edge_disagreement():
    sheaf = CellularSheaf(AgentGraph.chain(3), 1)
    x = torch.tensor([[0.0], [1.0], [4.0]])
    assert sheaf.consistency_radius(x).item() == pytest.approx(3.0)


def test_sheaf_diffusion_conv_propagates_the_sheaf_laplacian():
    torch.manual_seed(0)
    sheaf = CellularSheaf(AgentGraph.ring(5), 3, maps="general", init="random").double()
    x = torch.randn(5, 3, 4, dtype=torch.float64)
    conv = SheafDiffusionConv(4, 3, normalize=False, act=lambda t: t).double()
    with torch.no_grad():
        conv.channel_mix.weight.copy_(torch.eye(4))
    expected = x - sheaf.laplacian(x.permute(2, 0, 1)).permute(1, 2, 0)
    assert torch.allclose(conv(x, sheaf), expected)
    normalized = SheafDiffusionConv(4, 3, normalize=True, act=lambda t: t).double()
    with torch.no_grad():
        normalized.channel_mix.weight.copy_(torch.eye(4))
    dense = sheaf.laplacian_matrix(normalized=True).to_dense()
    flat = x.permute(2, 0, 1).reshape(4, 15)
    expected = x - (flat @ dense.T).reshape(4, 5, 3).permute(1, 2, 0)
    assert torch.allclose(normalized(x, sheaf), expected)


@pytest.mark.parametrize("kind", ["general", "diagonal", "orthogonal"])
def test_sheaf_learner_maps_are_differentiable_in_features(kind):
    torch.manual_seed(0)
    graph = AgentGraph.ring(4)
    learner = SheafLearner(5, 3, 2, kind=kind, hidden=8)
    features = torch.randn(4, 5, requires_grad=True)
    sheaf = learner(features, graph)
    f_u, f_v = sheaf.restriction_maps()
    assert f_u.shape == (4, 2, 3)
    sheaf.energy(torch.randn(4, 3)).backward()
    assert features.grad.abs().sum() > 0 and learner.phi[0].weight.grad.abs().sum() > 0
    if kind == "orthogonal":
        assert torch.allclose(f_u @ f_u.transpose(-1, -2), torch.eye(2).expand(4, 2, 2), atol=1e-5)


# ---------------------------------------------------------------- finite gradients of the normalised Laplacian


def _identity_maps(graph, d, dtype=torch.float64):
    eye = torch.eye(d, dtype=dtype).expand(graph.num_edges, d, d)
    return eye.clone().requires_grad_(), eye.clone().requires_grad_()  # degree blocks deg * I: repeated eigenvalues


@pytest.mark.parametrize("normalize", [True, False])
def test_sheaf_diffusion_conv_gradcheck_with_identity_initialised_maps(normalize):
    torch.manual_seed(0)
    graph = AgentGraph.ring(4)
    conv = SheafDiffusionConv(2, 2, normalize=normalize).double()
    x = torch.randn(4, 2, 2, dtype=torch.float64, requires_grad=True)
    f_u, f_v = _identity_maps(graph, 2)
    assert torch.autograd.gradcheck(lambda x, f_u, f_v: conv(x, CellularSheaf.from_maps(graph, f_u, f_v)), (x, f_u, f_v))


@pytest.mark.parametrize("normalized", [True, False])
def test_laplacian_matrix_gradcheck_with_identity_initialised_maps(normalized):
    graph = AgentGraph.chain(3)
    f_u, f_v = _identity_maps(graph, 2)
    assert torch.autograd.gradcheck(
        lambda f_u, f_v: CellularSheaf.from_maps(graph, f_u, f_v).laplacian_matrix(normalized).to_dense(), (f_u, f_v)
    )


@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("source", ["diagonal", "orthogonal", "general", "learner_orthogonal", "learner_general"])
def test_learnable_maps_get_finite_gradients_through_every_layer(source, normalize):
    torch.manual_seed(0)
    graph = AgentGraph.ring(4)
    conv = SheafDiffusionConv(2, 3, normalize=normalize)

    def loss_and_params(dtype):
        torch.manual_seed(0)
        if source.startswith("learner"):  # square orthogonal maps: every degree block is deg * I
            learner = SheafLearner(5, 3, kind=source.split("_")[1]).to(dtype)
            sheaf, params = learner(torch.randn(4, 5).to(dtype), graph), list(learner.parameters())
        else:  # identity-initialised learnable maps
            sheaf = CellularSheaf(graph, 3, maps=source).to(dtype)
            params = list(sheaf.parameters())
        x = torch.randn(4, 3, 2).to(dtype)
        layer = conv.to(dtype)
        loss = layer(x, sheaf).square().sum() + sheaf.energy(x.permute(2, 0, 1)).sum()
        loss = loss + sheaf.laplacian_matrix(normalized=True).to_dense().square().sum() + sheaf.diffuse(x[..., 0], 2).sum()
        return torch.autograd.grad(loss, params)

    single, double = loss_and_params(torch.float32), loss_and_params(torch.float64)
    for g32, g64 in zip(single, double):
        assert torch.isfinite(g32).all()
        assert torch.allclose(g32.double(), g64, rtol=1e-3, atol=1e-3)  # and right, not merely finite


# ---------------------------------------------------------------- PyG users' expectations


def test_float32_learnable_maps_with_float64_cochains_follow_torch_promotion():
    sheaf = CellularSheaf(AgentGraph.ring(4), 3, maps="general", init="random")  # float32 parameters
    x = torch.randn(2, 4, 3, dtype=torch.float64)
    reference = sheaf.double().laplacian(x)
    sheaf = sheaf.float()
    for out in (sheaf.laplacian(x), sheaf.coboundary_transpose(sheaf.coboundary(x)), sheaf.diffuse(x, 1, eta=0.01)):
        assert out.dtype == torch.float64
    assert torch.allclose(sheaf.laplacian(x), reference, atol=1e-5)
    assert sheaf.energy(x).dtype == torch.float64


def test_sheaf_learner_takes_an_edge_index_like_every_pyg_module():
    torch.manual_seed(0)
    learner = SheafLearner(5, 3, kind="general")
    x = torch.randn(4, 5)
    graph = AgentGraph.ring(4)
    with_loops = torch.cat([graph.edge_index, torch.arange(4).repeat(2, 1)], dim=1)  # after add_self_loops
    by_index, by_graph = learner(x, with_loops), learner(x, graph)
    assert by_index.graph == graph
    assert all(torch.equal(a, b) for a, b in zip(by_index.restriction_maps(), by_graph.restriction_maps()))


def test_from_data_can_drop_self_loops():
    from torch_geometric.data import Data
    from torch_geometric.utils import add_self_loops

    edge_index, _ = add_self_loops(AgentGraph.chain(3).edge_index, num_nodes=3)
    data = Data(edge_index=edge_index, num_nodes=3)
    with pytest.raises(ValueError, match="drop_self_loops"):
        CellularSheaf.from_data(data, 2)
    assert CellularSheaf.from_data(data, 2, drop_self_loops=True).graph == AgentGraph.chain(3)


def test_energy_per_graph_of_a_batch():
    from torch_geometric.data import Batch, Data

    graphs = [AgentGraph.chain(2), AgentGraph.ring(3), AgentGraph(torch.zeros(2, 0, dtype=torch.long), num_nodes=1)]
    batch = Batch.from_data_list([Data(edge_index=g.edge_index, num_nodes=g.num_nodes) for g in graphs])
    sheaf = CellularSheaf.from_data(batch, 2)
    x = torch.randn(5, batch.num_nodes, 2)
    per_graph = sheaf.energy(x, batch=batch.batch)
    assert per_graph.shape == (5, 3)
    starts = [0, 2, 5]
    for i, g in enumerate(graphs):
        alone = CellularSheaf(g, 2).energy(x[:, starts[i] : starts[i] + g.num_nodes])
        assert torch.allclose(per_graph[:, i], alone)
    assert torch.allclose(per_graph.sum(-1), sheaf.energy(x))
    assert sheaf.energy(x, batch=batch.batch, num_graphs=4).shape == (5, 4)
    with pytest.raises(ValueError, match="one graph id per node"):
        sheaf.energy(x, batch=batch.batch[:-1])


def test_cohomology_tolerance_finds_the_sections_of_a_nearly_consistent_sheaf():
    torch.manual_seed(0)
    graph = AgentGraph.ring(4)
    f = torch.eye(2, dtype=torch.float64).expand(4, 2, 2)
    noise = 1e-6 * torch.randn(2, 4, 2, 2, dtype=torch.float64)
    sheaf = CellularSheaf.from_maps(graph, f + noise[0], f + noise[1])  # learned maps, consistent up to 1e-6
    assert sheaf.cohomology() == (0, 0)  # the default tolerance is float rounding: no exact section
    assert sheaf.cohomology(tol=1e-4) == (2, 2)
    assert sheaf.global_sections(tol=1e-4).shape == (8, 2)
    x = torch.randn(8, dtype=torch.float64).reshape(4, 2)
    assert sheaf.energy(sheaf.project(x, tol=1e-4)) < 1e-10
    with pytest.raises(ValueError, match="tol"):
        sheaf.cohomology(tol=-1.0)


def test_edge_dim_is_honoured_without_edges():
    empty = AgentGraph(torch.zeros(2, 0, dtype=torch.long), num_nodes=3)
    f_u, _ = CellularSheaf(empty, 4, 2, maps="general").restriction_maps()
    assert f_u.shape == (0, 2, 4)  # as with edges: [E, d_e, d]
    assert CellularSheaf(AgentGraph.chain(3), 4, 2, maps="general").restriction_maps()[0].shape == (2, 2, 4)
    with pytest.raises(ValueError, match="identity maps need"):
        CellularSheaf(empty, 4, 2)  # as with edges


@pytest.mark.parametrize("node_dim, kwargs", [
    (4, dict(maps="orthogonal", init="random")),
    ([3, 4, 5, 4], dict(edge_dim=[2, 3, 3, 2], maps="general", init="random")),
    (4, {}),
])
def test_the_star_of_a_node_keeps_its_row_of_the_laplacian(node_dim, kwargs):
    """CellularSheaf.star(v): only v's edges, maps fixed; its Laplacian's row v is the sheaf's."""
    torch.manual_seed(0)
    sheaf = CellularSheaf(AgentGraph([(0, 1), (1, 2), (2, 3), (0, 3)], num_nodes=4), node_dim, **kwargs)
    x = sheaf.pack([torch.randn(2, d) for d in sheaf.node_dims])
    full = sheaf.unpack(sheaf.laplacian(x))
    for v in range(4):
        star = sheaf.star(v)
        assert star.num_edges == 2 and star.graph.neighbors(v) == sheaf.graph.neighbors(v)
        assert all(v in edge for edge in star.graph.edges.T.tolist())
        assert not any(p.requires_grad for p in star.parameters())
        torch.testing.assert_close(star.unpack(star.laplacian(x))[v], full[v].detach())
    with pytest.raises(ValueError, match="out of range"):
        sheaf.star(4)
