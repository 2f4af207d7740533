import networkx as nx
import pytest
import torch

from sheafpolicy import AgentGraph


def test_edge_index_both_directions_and_one_direction_agree():
    both = AgentGraph(torch.tensor([[0, 1, 1, 2], [1, 0, 2, 1]]))
    one = AgentGraph(torch.tensor([[1, 2], [0, 1]]))
    assert both == one
    assert both.edges.tolist() == [[0, 1], [1, 2]]
    assert both.edge_index.shape == (2, 4)
    assert both.num_nodes == 3 and both.num_edges == 2


def test_duplicates_are_merged_and_edges_sorted():
    graph = AgentGraph([(3, 1), (1, 3), (0, 2), (2, 0), (0, 1)], num_nodes=4)
    assert graph.edges.tolist() == [[0, 0, 1], [1, 2, 3]]


@pytest.mark.parametrize(
    "builder, n, edges",
    [
        ("complete", 3, [[0, 0, 1], [1, 2, 2]]),
        ("ring", 4, [[0, 0, 1, 2], [1, 3, 2, 3]]),
        ("ring", 2, [[0], [1]]),
        ("chain", 3, [[0, 1], [1, 2]]),
        ("star", 4, [[0, 0, 0], [1, 2, 3]]),
    ],
)
def test_builders(builder, n, edges):
    graph = getattr(AgentGraph, builder)(n)
    assert graph.edges.tolist() == edges
    assert graph.num_nodes == n


def test_grid_and_neighbors():
    graph = AgentGraph.grid(2, 3)
    assert graph.num_nodes == 6 and graph.num_edges == 7
    assert graph.neighbors(1) == [0, 2, 4]
    assert graph.neighbors(5) == [2, 4]


def test_networkx_round_trip_and_isolated_nodes():
    g = nx.Graph()
    g.add_nodes_from(range(5))
    g.add_edges_from([(0, 1), (3, 2)])
    graph = AgentGraph.from_networkx(g)
    assert graph.num_nodes == 5 and graph.num_components == 3
    back = graph.to_networkx()
    assert sorted(back.edges) == [(0, 1), (2, 3)] and back.number_of_nodes() == 5


def test_relabel_is_a_permutation_of_edges():
    graph = AgentGraph.chain(3).relabel([2, 0, 1])
    assert graph.edges.tolist() == [[0, 0], [1, 2]]  # (0,1) -> (2,0), (1,2) -> (0,1)


@pytest.mark.parametrize(
    "args, message",
    [
        ((torch.tensor([[0, 1], [1, 1]]),), "self-loop"),
        ((torch.tensor([[0, -1], [1, 0]]),), "negative"),
        ((torch.tensor([[0, 5], [1, 0]]), 3), "out of range"),
        ((torch.tensor([0, 1, 2]),), r"shape \[2, E\]"),
        ((torch.tensor([[0.0], [1.0]]),), "integer"),
        ((torch.zeros(2, 0, dtype=torch.long), 0), "empty"),
        ((torch.zeros(2, 0, dtype=torch.long),), "num_nodes is required"),
    ],
)
def test_bad_input_is_a_clear_value_error(args, message):
    with pytest.raises(ValueError, match=message):
        AgentGraph(*args)


def test_networkx_tuple_nodes_are_numbered_keeping_their_labels():
    grid = nx.grid_2d_graph(3, 3)
    graph = AgentGraph.from_networkx(grid)
    assert graph == AgentGraph.grid(3, 3)  # (row, col) sorted: node r * 3 + c
    assert graph.labels[5] == (1, 2) and len(graph.labels) == 9
    index = {label: i for i, label in enumerate(graph.labels)}
    assert sorted(sorted((index[u], index[v])) for u, v in grid.edges) == graph.edges.T.tolist()
    named = AgentGraph.from_networkx(nx.path_graph(["b", "a", "c"]))
    assert named.labels == ("a", "b", "c") and named.edges.tolist() == [[0, 0], [1, 2]]  # b-a, a-c
    assert AgentGraph.from_networkx(nx.path_graph(3)).labels is None
    assert graph.relabel(list(reversed(range(9)))).labels[0] == (2, 2)


def test_networkx_multigraph_is_refused_with_its_own_message():
    with pytest.raises(ValueError, match="MultiGraph.*networkx.Graph"):
        AgentGraph.from_networkx(nx.MultiGraph([(0, 1), (0, 1)]))


def test_numpy_and_torch_edge_arrays_follow_one_convention():
    import numpy as np

    edges = [[0, 1, 2], [1, 2, 3]]
    assert AgentGraph(np.array(edges)) == AgentGraph(torch.tensor(edges)) == AgentGraph([(0, 1), (1, 2), (2, 3)])
    with pytest.raises(ValueError, match="ambiguous"):  # [[0, 1], [2, 3]]: edges (0,2),(1,3) or pairs (0,1),(2,3)?
        AgentGraph(np.array([[0, 1], [2, 3]]))
    assert AgentGraph(np.array([[0, 1], [1, 2]])).edges.tolist() == [[0, 1], [1, 2]]  # both readings agree
    with pytest.raises(ValueError, match="transpose"):
        AgentGraph(np.array([[0, 1], [1, 2], [2, 3]]))
    with pytest.raises(ValueError, match="integer"):
        AgentGraph(np.array([[0.0], [1.0]]))


def test_self_loops_can_be_dropped():
    with_loops = torch.tensor([[0, 0, 1, 2], [0, 1, 1, 1]])  # PyG after add_self_loops
    with pytest.raises(ValueError, match="drop_self_loops"):
        AgentGraph(with_loops)
    assert AgentGraph(with_loops, drop_self_loops=True).edges.tolist() == [[0, 1], [1, 2]]


def test_num_components_is_a_property_like_num_nodes():
    graph = AgentGraph([(0, 1)], num_nodes=3)
    assert (graph.num_nodes, graph.num_edges, graph.num_components) == (3, 1, 2)
