"""The agent graph as an option: ``parse_graph`` specs, the scene's graph (``collect``), the training
graph (``graph=`` in train / reproduce, recorded in config.json) and bad graphs refused in one line."""

from __future__ import annotations

import json

import pytest

from sheafpolicy.graph import AgentGraph, parse_graph, require_connected


@pytest.mark.parametrize("spec, n, edges", [
    ("complete", 4, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]),
    ("ring", 4, [[0, 1], [0, 3], [1, 2], [2, 3]]),
    ("chain", 4, [[0, 1], [1, 2], [2, 3]]),
    ("star", 4, [[0, 1], [0, 2], [0, 3]]),
    ("grid:2x2", 4, [[0, 1], [0, 2], [1, 3], [2, 3]]),
    (" grid:1X3 ", 3, [[0, 1], [1, 2]]),
    ("[[2, 1], [0, 1]]", 3, [[0, 1], [1, 2]]),
])
def test_graph_specs_give_their_canonical_edges(spec, n, edges):
    graph, canonical = parse_graph(spec, n)
    assert graph.edges.T.tolist() == edges and graph.num_nodes == n
    assert parse_graph(canonical, n)[0] == graph  # the recorded spec rebuilds the same graph


def test_a_file_spec_is_recorded_by_its_contents(tmp_path):
    (tmp_path / "g.json").write_text(json.dumps({"edges": [[0, 1], [1, 2]], "num_nodes": 4}))
    graph, canonical = parse_graph(str(tmp_path / "g.json"), 4)
    assert graph.num_nodes == 4 and graph.num_components == 2
    assert canonical == '{"edges":[[0,1],[1,2]],"num_nodes":4}' and parse_graph(canonical, 4)[0] == graph
    (tmp_path / "g.txt").write_text("0 1\n1 2\n2 0\n")  # networkx's edge-list format
    graph, canonical = parse_graph(str(tmp_path / "g.txt"), 3)
    assert graph == AgentGraph.ring(3) and canonical == "[[0,1],[0,2],[1,2]]"
    assert parse_graph([[0, 1], [1, 2]], 3)[0] == AgentGraph.chain(3)  # a list already read (a YAML value)


@pytest.mark.parametrize("spec, n, match", [
    ("grid:2x3", 4, r"has 6 nodes; expected 4 \(one per agent\)"),
    ("grid:2by2", 4, "grid:RxC with positive integers"),
    ("[[0, 1], [1, 5]]", 4, "over 6 nodes; expected 4"),
    ("[[0, 0]]", 2, "self-loop"),
    ("[[0, 1, 2]]", 3, r"list of \[u, v\] pairs"),
    ("[0, 1", 2, "not valid JSON"),
    ("hexagon", 6, "neither one of complete, ring, chain, star, grid:RxC"),
    ("", 3, "non-empty string"),
])
def test_bad_graph_specs_are_refused_naming_the_problem(spec, n, match):
    with pytest.raises(ValueError, match=match):
        parse_graph(spec, n)


def test_a_disconnected_graph_is_refused_where_connectivity_is_needed():
    graph, spec = parse_graph('{"edges": [[0, 1], [2, 3]], "num_nodes": 4}', 4)
    with pytest.raises(ValueError, match=r"disconnected \(2 components: \[\[0, 1\], \[2, 3\]\]\); consensus needs"):
        require_connected(graph, spec, "consensus")
    require_connected(AgentGraph.chain(4), "chain", "consensus")  # connected: no error


# ---------------------------------------------------------------- the scene's graph


def test_the_env_graph_option_sets_the_scene_graph_and_partial_views():
    import numpy as np

    from sheafpolicy.envs import make

    env = make("transport_n", n_arms=4)
    assert env.graph() == AgentGraph.ring(4) and env.config["graph"] == "ring"  # the task's own graph
    env = make("transport_n", n_arms=4, graph="chain", con_view="partial")
    assert env.graph() == AgentGraph.chain(4) and env.config["graph"] == "chain"
    obs, _ = env.reset(seed=0)
    # con/state: plate (3 + 2 + 1), goal (2), 4 tips (3 each), then one flag per group: plate, arm0..arm3
    flags = obs["arm0"]["con/state"][-5:]
    np.testing.assert_array_equal(flags[1:], [1, 1, 0, 0])  # arm0 sees itself and arm1, not arm2/arm3 on a chain
    tips = obs["arm0"]["con/state"][8:20].reshape(4, 3)
    assert np.all(tips[2:] == 0) and np.any(tips[:2] != 0)
    with pytest.raises(ValueError, match="expected 4"):
        make("transport_n", n_arms=4, graph="grid:2x3")


def test_collect_records_the_scene_graph(tmp_path):
    from sheafpolicy.data.collect import store_attrs

    _, attrs = store_attrs("transport_n", {"n_arms": 3, "graph": "chain"}, seed=0)
    assert attrs["graph"] == "chain" and attrs["edges"] == [[0, 1], [1, 2]] and attrs["options"]["graph"] == "chain"


# ---------------------------------------------------------------- the training graph


def _meta(n: int, **extra) -> dict:
    agents = [f"arm{i}" for i in range(n)]
    return {"task": "transport_n", "agents": agents, "obs_shapes": {a: {"ego/eef": [3], "con/state": [6]} for a in agents},
            "action_dims": {a: 3 for a in agents}, **extra}


def test_the_training_graph_defaults_to_the_datasets_and_may_be_another():
    from sheafpolicy.train import TrainConfig
    from sheafpolicy.train.build import policy_config, resolve_config

    meta = _meta(4, graph="ring", edges=[[0, 1], [0, 3], [1, 2], [2, 3]])
    config = TrainConfig(task="transport_n", method="latenttom")
    assert policy_config(config, meta).edges == [[0, 1], [0, 3], [1, 2], [2, 3]]
    assert resolve_config(config, meta).graph == "ring"
    star = config.replace(graph="star")
    assert policy_config(star, meta).edges == [[0, 1], [0, 2], [0, 3]] and resolve_config(star, meta).graph == "star"
    assert resolve_config(config, _meta(3, edges=[[0, 1], [1, 2]])).graph == "[[0,1],[1,2]]"  # a store without a spec


def test_a_bad_training_graph_names_the_agent_count_or_the_disconnection():
    from sheafpolicy.train import TrainConfig
    from sheafpolicy.train.build import policy_config

    meta = _meta(4)
    with pytest.raises(ValueError, match=r"has 6 nodes; expected 4 \(one per agent\) \(the dataset has 4 agents\)"):
        policy_config(TrainConfig(method="latenttom", graph="grid:2x3"), meta)
    split = '{"edges": [[0, 1], [2, 3]], "num_nodes": 4}'
    with pytest.raises(ValueError, match="disconnected .* method 'latenttom_sl' .* needs a connected graph"):
        policy_config(TrainConfig(method="latenttom_sl", graph=split), meta)
    assert policy_config(TrainConfig(method="nddp", graph=split), meta).edges == [[0, 1], [2, 3]]  # no consensus: allowed
    with pytest.raises(ValueError, match=r"choose the graph with graph="):
        policy_config(TrainConfig(method="latenttom", policy={"edges": [[0, 1]]}), meta)


@pytest.mark.slow
def test_cli_collect_and_train_on_another_graph(tmp_path, capsys):
    from sheafpolicy.data.collect import main as collect_main
    from sheafpolicy.evaluate import train_command as train_cli

    data = tmp_path / "t3.zarr"
    assert collect_main(["--task", "transport_n", "--episodes", "1", "--out", str(data), "--quiet",
                         "--n_arms", "3", "--graph", "chain"]) == 0
    tiny = ["steps=1", "batch_size=2", "warmup_steps=0", "policy.down_dims=8,16", "policy.encoder_hidden=8",
            "policy.ego_dim=4", "policy.con_dim=4", "policy.diffusion_step_embed_dim=8", "progress=false"]
    args = ["--task", "transport_n", "--method", "latenttom", "--data", str(data)]
    assert train_cli.main([*args, "--out", str(tmp_path / "chain"), *tiny]) == 0
    assert json.loads((tmp_path / "chain" / "config.json").read_text())["graph"] == "chain"  # the dataset's
    assert train_cli.main([*args, "--out", str(tmp_path / "complete"), *tiny, "graph=complete"]) == 0
    assert json.loads((tmp_path / "complete" / "config.json").read_text())["graph"] == "complete"
    capsys.readouterr()
    assert train_cli.main([*args, "--out", str(tmp_path / "bad"), *tiny, "graph=grid:2x2"]) == 2
    err = capsys.readouterr().err
    assert "expected 3 (one per agent)" in err and err.count("\n") == 1
    split = '{"edges":[[0,1]],"num_nodes":3}'
    assert train_cli.main([*args, "--out", str(tmp_path / "split"), *tiny, f"graph={split}"]) == 2
    err = capsys.readouterr().err
    assert "is disconnected (2 components: [[0, 1], [2]])" in err and err.count("\n") == 1

    # eval: --graph is the scene's graph (the policy keeps its own), recorded with the evaluation
    from sheafpolicy.evaluate.cli import main as eval_main

    run = tmp_path / "complete"
    assert eval_main(["--ckpt", str(run), "--episodes", "1", "--workers", "1", "--graph", "ring",
                      "--env-option", "max_steps=3", "--out", str(tmp_path / "ev")]) == 0
    assert json.loads((tmp_path / "ev" / "summary.json").read_text())["env_options"]["graph"] == "ring"
    capsys.readouterr()
    assert eval_main(["--ckpt", str(run), "--episodes", "1", "--graph", "star:3", "--out", str(tmp_path / "ev2")]) == 2
    err = capsys.readouterr().err
    assert "graph 'star:3' is neither one of complete" in err and err.count("\n") == 1


@pytest.mark.slow
def test_reproduce_collects_the_scene_graph_and_trains_on_the_graph_given(tmp_path):
    from sheafpolicy.data import ReplayBuffer
    from sheafpolicy.evaluate.reproduce import main as reproduce_main

    out = tmp_path / "rep"
    argv = ["--task", "transport_n", "--task-option", "n_arms=4", "--task-option", "graph=chain",
            "--task-option", "con_view=partial", "--out", str(out),
            "--methods", "latenttom", "--seeds", "1", "--episodes", "1", "--collect-episodes", "1", "--steps", "1",
            "--workers", "1", "--env-option", "max_steps=3", "batch_size=2", "policy.down_dims=8,16",
            "policy.num_inference_steps=2", "warmup_steps=0", "progress=false", "graph=star"]
    assert reproduce_main(argv) == 0
    attrs = ReplayBuffer.open(out / "dataset.zarr").attrs
    assert attrs["graph"] == "chain" and attrs["options"]["n_arms"] == 4 and attrs["con_view"] == "partial"
    config = json.loads((out / "latenttom" / "seed_0" / "config.json").read_text())
    assert config["graph"] == "star"
    assert "n_arms=4, graph=chain, con_view=partial" in (out / "results.md").read_text().splitlines()[0]
    assert reproduce_main([a if a != "graph=star" else "graph=ring" for a in argv]) == 2  # a run keyed by its graph
