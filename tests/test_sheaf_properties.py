"""Property tests of the sheaf operators, built on sheafpolicy.testing (the users' toolkit)."""

from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sheafpolicy import AgentGraph
from sheafpolicy.sheaf import CellularSheaf
from sheafpolicy.testing import (
    agent_graphs,
    check_cohomology,
    check_diffusion,
    check_operator,
    check_permutation_equivariance,
    check_sheaf_laplacian,
    cochains,
    dense_coboundary,
    sheaves,
)


@given(sheaves())
def test_laplacian_matches_dense_reference(sheaf):
    check_sheaf_laplacian(sheaf)


@given(st.data())
def test_laplacian_on_drawn_cochains_with_batch_shape(data):
    sheaf = data.draw(sheaves(max_nodes=5))
    x = data.draw(cochains(sheaf, batch_shape=(2, 3)))
    check_sheaf_laplacian(sheaf, x)


@given(sheaves())
def test_cohomology_and_projection(sheaf):
    check_cohomology(sheaf)


@given(sheaves(max_nodes=6))
def test_diffusion_converges_at_the_spectral_rate_and_diverges_above_the_bound(sheaf):
    check_diffusion(sheaf)


@given(sheaves(max_nodes=6), st.randoms(use_true_random=False))
def test_relabelling_nodes_commutes_with_every_operator(sheaf, rng):
    perm = list(range(sheaf.num_nodes))
    rng.shuffle(perm)
    check_permutation_equivariance(sheaf, torch.tensor(perm))


@given(agent_graphs(max_nodes=7), st.integers(1, 3))
def test_identity_sheaf_is_graph_laplacian_kron_identity(graph, d):
    sheaf = CellularSheaf(graph, d).double()
    graph_laplacian = torch.zeros(graph.num_nodes, graph.num_nodes, dtype=torch.float64)
    for u, v in graph.edges.T.tolist():
        graph_laplacian[u, u] += 1
        graph_laplacian[v, v] += 1
        graph_laplacian[u, v] -= 1
        graph_laplacian[v, u] -= 1
    expected = torch.kron(graph_laplacian, torch.eye(d, dtype=torch.float64))
    assert torch.allclose(sheaf.laplacian_matrix().to_dense(), expected)
    assert sheaf.cohomology()[0] == d * graph.num_components


@given(sheaves(max_nodes=4, max_dim=3, map_kinds=("diagonal", "orthogonal", "general")))
def test_gradcheck_in_double_precision(sheaf):
    params = [p for p in sheaf.parameters() if p.numel()]  # a graph without edges has empty maps
    x = torch.randn(2, sum(sheaf.node_dims), dtype=torch.float64, requires_grad=True)

    def energy_and_laplacian(x, *params):
        return sheaf.energy(sheaf.unflatten(x)), sheaf.flatten(sheaf.laplacian(sheaf.unflatten(x)))

    assert torch.autograd.gradcheck(energy_and_laplacian, (x, *params))


@given(sheaves(max_nodes=5, map_kinds=("orthogonal",)))
def test_orthogonal_maps_stay_orthonormal_after_optimiser_steps(sheaf):
    optimiser = torch.optim.SGD(sheaf.parameters(), lr=0.5)
    x = torch.randn(4, sum(sheaf.node_dims), dtype=torch.float64)
    for _ in range(5):
        optimiser.zero_grad()
        sheaf.energy(sheaf.unflatten(x)).sum().backward()
        optimiser.step()
    f_u, f_v = sheaf.restriction_maps()
    src, dst = sheaf.graph.edges.tolist()
    for e, d_e in enumerate(sheaf.edge_dims):
        for maps, node in ((f_u, src[e]), (f_v, dst[e])):
            block = maps[e, :d_e, : sheaf.node_dims[node]]
            assert torch.allclose(block @ block.T, torch.eye(d_e, dtype=torch.float64), atol=1e-10)


@given(st.lists(agent_graphs(min_nodes=2, max_nodes=5), min_size=1, max_size=4), st.integers(1, 3))
def test_pyg_batch_equals_each_graph(graphs, d):
    from torch_geometric.data import Batch, Data

    items = []
    for i, graph in enumerate(graphs):
        generator = torch.Generator().manual_seed(i)
        index = graph.edge_index
        maps = torch.randn(index.shape[1], d, d, dtype=torch.float64, generator=generator)
        items.append(Data(edge_index=index, num_nodes=graph.num_nodes, restriction=maps))
    batch = Batch.from_data_list(items)
    whole = CellularSheaf.from_data(batch, d, map_attr="restriction")
    x = torch.randn(3, batch.num_nodes, d, dtype=torch.float64)
    parts, offset = [], 0
    for item in items:
        single = CellularSheaf.from_data(item, d, map_attr="restriction")
        parts.append((single.laplacian(x[:, offset : offset + item.num_nodes]), single.energy(x[:, offset : offset + item.num_nodes])))
        offset += item.num_nodes
    assert torch.allclose(whole.laplacian(x), torch.cat([p[0] for p in parts], dim=1))
    assert torch.allclose(whole.energy(x), sum(p[1] for p in parts))
    assert whole.cohomology() == tuple(map(sum, zip(*(CellularSheaf.from_data(i, d, map_attr="restriction").cohomology() for i in items))))


def test_dense_reference_is_built_from_the_maps():
    sheaf = CellularSheaf(AgentGraph.chain(2), 2, maps="general", init="random").double()
    f_u, f_v = sheaf.restriction_maps()
    assert torch.allclose(dense_coboundary(sheaf), torch.cat([-f_u[0], f_v[0]], dim=1))


# ---------------------------------------------------------------- sheafpolicy.testing for users


@settings(max_examples=15)
@given(sheaves(max_nodes=5))
def test_check_operator_accepts_the_sheafs_own_operators(sheaf):
    check_operator(sheaf.laplacian, sheaf)
    check_operator(sheaf.coboundary, sheaf, "coboundary")
    check_operator(sheaf.coboundary_transpose, sheaf, "coboundary_transpose")
    dense = sheaf.laplacian_matrix(normalized=True).to_dense()
    check_operator(lambda x: sheaf.unflatten(sheaf.flatten(x) @ dense.T), sheaf, "normalized_laplacian")


def test_check_operator_catches_a_wrong_or_nonlinear_operator():
    sheaf = CellularSheaf(AgentGraph.ring(4), 2, maps="general", init="random").double()
    with pytest.raises(AssertionError, match="dense reference"):
        check_operator(lambda x: sheaf.laplacian(x) + 1e-3 * x, sheaf)
    with pytest.raises(AssertionError, match="expected shape"):
        check_operator(lambda x: sheaf.laplacian(x)[..., :1], sheaf)
    with pytest.raises(AssertionError, match="coboundary"):
        check_operator(sheaf.laplacian, sheaf, "coboundary")
    with pytest.raises(ValueError, match="operator must be one of"):
        check_operator(sheaf.laplacian, sheaf, "hodge")


def test_check_diffusion_catches_a_broken_laplacian_override():
    class Broken(CellularSheaf):
        def laplacian(self, x):
            return 0.5 * super().laplacian(x)  # half the operator: diffusion converges too slowly

    graph = AgentGraph.ring(5)
    check_diffusion(CellularSheaf(graph, 2, maps="orthogonal", init="random").double())
    broken = Broken(graph, 2, maps="orthogonal", init="random").double()
    with pytest.raises(AssertionError, match="diffuse"):
        check_diffusion(broken)


def test_strategies_are_listed_in_dir_and_permute_sheaf_is_documented():
    import sheafpolicy.testing as testing

    assert {"agent_graphs", "sheaves", "cochains", "stalk_dims", "check_operator", "permute_sheaf"} <= set(dir(testing))
    docs = (Path(__file__).parents[1] / "docs" / "sheaves.md").read_text()
    assert "permute_sheaf(sheaf, perm)" in docs and "check_operator(fn, sheaf" in docs


def test_the_docs_example_runs_as_copied_under_hypothesis_defaults(tmp_path):
    """The example of docs/sheaves.md under hypothesis's defaults (not this suite's profile, which
    has no deadline) tightened to a 1 ms deadline, so that a missing ``deadline=None`` fails for certain."""
    import os
    import re

    from hypothesis import settings

    docs = (Path(__file__).parents[1] / "docs" / "sheaves.md").read_text()
    section = docs[docs.index("## Property testing your own sheaves"):]
    example = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    settings.register_profile("docs-example", parent=settings.get_profile("default"), deadline=1, max_examples=3,
                              derandomize=True)
    settings.load_profile("docs-example")
    try:
        script = tmp_path / "example.py"  # the example as a user copies it into a file
        script.write_text(example)
        namespace: dict = {}
        exec(compile(example, str(script), "exec"), namespace)
        namespace["test_my_sheaves"]()
    finally:
        settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "sheafpolicy"))  # as conftest.py loads it
