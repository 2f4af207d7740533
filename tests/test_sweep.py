"""`sheafpolicy sweep` on a tiny budget: the grid's cells, their measurements, resuming, bad input."""

from __future__ import annotations

import json

import pytest

from sheafpolicy.envs.properties import wilson_interval
from sheafpolicy.evaluate.sweep import (cells, join_results, line_styles, main as sweep_main, maps_overrides, run_setup,
                                        write_figures)
from sheafpolicy.train.config import load_config


def test_sheafless_methods_get_one_cell_per_n():
    grid = cells([3, 4], ["nddp", "latenttom"], ["chain", "complete"], ["identity", "orthogonal"])
    assert len(grid) == 2 * (1 + 4) and (3, "nddp", "-", "-") in grid and (4, "latenttom", "complete", "orthogonal") in grid


def test_a_maps_entry_may_name_the_edge_stalk_dim():
    """``orthogonal:8``: orthogonal maps onto 8-dimensional edge stalks, a run directory of its own."""
    assert maps_overrides("identity") == ["policy.restriction_maps=identity"]
    config = load_config(None, ["method=latenttom", *maps_overrides("orthogonal:8")])
    assert config.policy == {"restriction_maps": "orthogonal", "edge_dim": 8}
    grid = cells([8], ["latenttom"], ["chain"], ["orthogonal", "orthogonal:8"])
    assert grid == [(8, "latenttom", "chain", "orthogonal"), (8, "latenttom", "chain", "orthogonal:8")]


@pytest.mark.parametrize("extra, message", [
    (["--graph", "hexagon"], "--graph: 'hexagon' is not one of complete"),
    (["--methods", "nddp,tom"], "--methods: 'tom' is not one of"),
    (["--maps", "rotation"], "--maps: 'rotation' is not one of"),
    (["--maps", "identity,orthogonal:0"], "--maps: 'orthogonal:0': the edge stalk dim after ':' must be a positive int"),
    (["--maps", "orthogonal:8", "policy.edge_dim=4"], "an override sets policy.edge_dim, which the sweep sets itself"),
    (["--task-option", "n_arms=5"], "use --n-arms"),
    (["graph=ring"], "an override sets graph, which the sweep sets itself"),
    (["--seeds", "0"], "--seeds must be >= 1"),
    (["--first-seed", "-1"], "--first-seed must be >= 0"),
    (["--methods", "nddp,latenttom", "--sl-eta", "auto"], "--sl-eta is the step of consensus at inference; it needs latenttom_sl"),
])
def test_bad_sweeps_are_refused_in_one_line(tmp_path, capsys, extra, message):
    assert sweep_main(["--task", "relay_n", "--out", str(tmp_path / "s"), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


@pytest.mark.slow
def test_sweep_measures_every_cell_and_resumes(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["--task", "relay_n", "--n-arms", "3", "--graph", "chain,complete", "--methods", "nddp,latenttom_sl",
            "--seeds", "1", "--steps", "2", "--collect-episodes", "1", "--episodes", "1", "--latency-calls", "3",
            "--workers", "1", "--out", str(out), "batch_size=2", "warmup_steps=0", "progress=false",
            "policy.down_dims=8,16", "policy.num_inference_steps=2", "policy.sl_steps=2", "policy.n_action_steps=4"]
    assert sweep_main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["task"] == "relay_n"
    rows = {(r["method"], r["graph"]): r for r in results["rows"]}
    assert set(rows) == {("nddp", "-"), ("latenttom_sl", "chain"), ("latenttom_sl", "complete")}
    assert rows["nddp", "-"]["messages_per_step"] == 0
    # 2 rounds x 2E directed messages a call, over 4 control steps: E = 2 on a chain of 3, 3 on the complete graph
    assert rows["latenttom_sl", "chain"]["messages_per_step"] == 2 * 4 / 4
    assert rows["latenttom_sl", "complete"]["messages_per_step"] == 2 * 6 / 4
    for r in rows.values():
        assert r["episodes"] == 1 and 0 <= r["success_ci95"][0] <= r["success"] <= r["success_ci95"][1] <= 1
        assert r["latency_p50_ms"] > 0 and r["latency_p99_ms"] >= r["latency_p50_ms"] and r["peak_memory_mb"] > 0
        assert r["train_seconds"] > 0
        assert 0 <= r["handoffs_mean"] <= 2  # the relay's progress: hand-offs of its N - 1 = 2
    # latenttom_sl is the latenttom run of its cell, measured and evaluated with SL (its messages above)
    own = out / "n3" / "latenttom_sl" / "complete_identity" / "seed_0"
    assert (own / "inference.json").is_file() and not (own / "checkpoints").exists()
    assert json.loads((own / "eval" / "nominal" / "summary.json").read_text())["consensus_at_inference"] is True
    run = out / "n3" / "latenttom" / "complete_identity" / "seed_0"
    assert json.loads((run / "config.json").read_text())["method"] == "latenttom"
    assert json.loads((run / "config.json").read_text())["graph"] == "complete"
    assert json.loads((run / "config.json").read_text())["policy"]["restriction_maps"] == "identity"
    assert "cut to 2 steps and 1 demonstrations per N" in (out / "results.md").read_text()
    assert "hand-offs" in (out / "results.md").read_text()
    setup = run_setup(results)  # what the rows were run with, read back from the recorded command
    assert setup["overrides"] == sorted(o for o in argv if "=" in o and o != "progress=false")
    assert setup["budget"] == results["budget"] and setup["task options"] == [] and setup["sl eta"] is None
    for figure in ("success.png", "latency.png", "training.png", "messages.png", "handoffs.png"):
        assert (out / figure).stat().st_size > 0
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.name in ("manifest.json", "inference.json", "summary.json")}
    assert sweep_main(argv) == 0  # everything is cached
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    capsys.readouterr()
    assert sweep_main([*argv[:-1], "policy.n_action_steps=2"]) == 2  # another config in the same --out
    assert "holds a run with another config" in capsys.readouterr().err


@pytest.mark.slow
def test_sl_eta_replaces_a_step_the_graph_cannot_take(tmp_path, capsys):
    """Runs whose own ``sl_eta`` diverges on their graph (5 > 2 / lambda_max = 2/3 on the identity chain of 3)
    are refused in the latenttom_sl cell; ``--sl-eta auto`` evaluates and measures them at a stable step."""
    out = tmp_path / "sweep"
    argv = ["--task", "relay_n", "--n-arms", "3", "--graph", "chain", "--methods", "latenttom_sl", "--seeds", "1",
            "--steps", "2", "--collect-episodes", "1", "--episodes", "1", "--latency-calls", "3", "--workers", "1",
            "--out", str(out), "batch_size=2", "warmup_steps=0", "progress=false", "policy.down_dims=8,16",
            "policy.num_inference_steps=2", "policy.sl_steps=2", "policy.n_action_steps=4", "policy.sl_eta=5"]
    assert sweep_main(argv) == 2
    assert "is unstable on this agent graph" in capsys.readouterr().err
    assert sweep_main([*argv, "--sl-eta", "auto"]) == 0
    own = out / "n3" / "latenttom_sl" / "chain_identity" / "seed_0"
    assert json.loads((own / "eval" / "nominal" / "summary.json").read_text())["sl_eta"] == "auto"
    assert json.loads((own / "inference.json").read_text())["sl_eta"] == "auto"
    run = out / "n3" / "latenttom" / "chain_identity" / "seed_0"
    assert json.loads((run / "config.json").read_text())["policy"]["sl_eta"] == 5  # the run keeps its own
    capsys.readouterr()
    assert sweep_main([*argv, "--sl-eta", "0.2"]) == 2  # the cached evaluation was made at another step
    assert "holds an evaluation with other settings (sl_eta 'auto' -> 0.2)" in capsys.readouterr().err
    assert sweep_main(argv) == 2  # nor is it read back as the run's own step
    assert "holds an evaluation with other settings (sl_eta 'auto' -> None)" in capsys.readouterr().err


@pytest.mark.slow
def test_first_seed_trains_the_later_seed_alone(tmp_path):
    """``--first-seed 1 --seeds 1`` adds seed 1 to a sweep without training seed 0."""
    out = tmp_path / "sweep"
    assert sweep_main(["--task", "relay_n", "--n-arms", "3", "--methods", "nddp", "--first-seed", "1", "--seeds", "1",
                       "--steps", "2", "--collect-episodes", "1", "--episodes", "1", "--latency-calls", "3",
                       "--workers", "1", "--out", str(out), "batch_size=2", "warmup_steps=0", "progress=false",
                       "policy.down_dims=8,16", "policy.num_inference_steps=2", "policy.n_action_steps=4"]) == 0
    runs = sorted(p.name for p in (out / "n3" / "nddp").iterdir())
    assert runs == ["seed_1"]
    assert json.loads((out / "n3" / "nddp" / "seed_1" / "config.json").read_text())["seed"] == 1
    results = json.loads((out / "results.json").read_text())
    assert results["seeds"] == [1] and results["rows"][0]["seeds"] == 1
    assert (out / "results.md").read_text().startswith("# sweep: relay_n, seed 1 x 1 episodes per cell")


def test_figures_of_rows_joined_from_several_sweeps(tmp_path):
    """A cell at one N only (no line to draw) still gets its point; the prefix names every figure."""
    def row(n, method, graph, successes):
        return {"n_arms": n, "method": method, "graph": graph, "maps": "identity", "successes": successes,
                "episodes": 50, "success": successes / 50, "success_ci95": list(wilson_interval(successes, 50)),
                "train_seconds": 10.0 * n, "latency_p50_ms": 5.0 * n, "messages_per_step": 0.0}
    rows = [row(3, "nddp", "-", 35), row(4, "nddp", "-", 6), row(4, "latenttom", "complete", 19)]
    figures = write_figures(tmp_path, "relay_n", rows, prefix="joined_")
    assert sorted(f.name for f in figures) == ["joined_latency.png", "joined_messages.png", "joined_success.png",
                                               "joined_training.png"]
    rows[1]["handoffs_mean"] = 1.5  # one row with the relay's progress: a fifth figure, the others' lines skipped
    assert "joined_handoffs.png" in {f.name for f in write_figures(tmp_path, "relay_n", rows, prefix="joined_")}
    assert all(f.parent == tmp_path and f.stat().st_size > 0 for f in figures)


def test_figure_lines_past_ten_look_different():
    """Thirteen lines (the relay's joined sweeps): no two share colour, marker and line style; the marker
    names the method and the line style the graph."""
    rows = [{"method": m, "graph": g, "maps": maps} for m in ("latenttom", "latenttom_sl")
            for g in ("chain", "complete") for maps in ("identity", "orthogonal", "orthogonal:8")]
    rows.append({"method": "nddp", "graph": "-", "maps": "identity"})
    styles = line_styles(rows)
    assert len(styles) == 13
    assert len({s["color"] for s in styles.values()}) == 13
    assert {styles[f"latenttom {g} identity"]["marker"] for g in ("chain", "complete")} == {"o"}
    assert styles["nddp"]["marker"] != styles["latenttom chain identity"]["marker"]
    assert styles["latenttom chain identity"]["linestyle"] != styles["latenttom complete identity"]["linestyle"]
    assert styles["latenttom chain identity"]["linestyle"] == styles["latenttom_sl chain orthogonal"]["linestyle"] == "--"
    assert styles["nddp"]["linestyle"] == "-" and styles["latenttom complete identity"]["linestyle"] == ":"
    other = line_styles(rows[:1] + [{"method": "latenttom", "graph": g, "maps": "identity"} for g in ("star", "grid:2x2")])
    assert len({str(s["linestyle"]) for s in other.values()}) == 3  # graphs past the four named get patterns of their own


def test_the_example_sweep_uses_the_public_api_only():
    import ast
    from pathlib import Path

    tree = ast.parse((Path(__file__).resolve().parents[1] / "examples" / "scaling_sweep.py").read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names]
    names += [n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)]
    modules = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert "train_run" in names and "observation_batch" in names
    assert not [x for x in names + modules if any(part.startswith("_") and not part.startswith("__") for part in x.split("."))]


def _payload(task, rows, seeds=None, options="progress=false", budget="recipe r at its own budget"):
    return {"command": f"sheafpolicy sweep --task {task} {options}", "budget": budget, "task": task, "rows": rows,
            **({"seeds": seeds} if seeds is not None else {})}


def _row(seeds, successes, episodes, latency):
    return {"n_arms": 6, "method": "latenttom", "graph": "complete", "maps": "identity", "seeds": seeds,
            "episodes": episodes, "successes": successes, "success": successes / episodes,
            "success_ci95": list(wilson_interval(successes, episodes)), "latency_p50_ms": latency, "train_seconds": None}


def test_join_results_pools_a_cell_over_disjoint_seeds():
    """Seed 0 from one sweep, seed 1 from a ``--first-seed 1`` sweep: one row over both."""
    task, rows = join_results([_payload("relay_n", [_row(1, 26, 50, 70.0)], seeds=[0]),
                               _payload("relay_n", [_row(1, 7, 50, 80.0)], seeds=[1])])
    assert task == "relay_n" and len(rows) == 1
    row = rows[0]
    assert (row["seeds"], row["successes"], row["episodes"], row["success"]) == (2, 33, 100, 0.33)
    assert row["success_ci95"] == list(wilson_interval(33, 100)) and row["latency_p50_ms"] == 75.0
    assert row["train_seconds"] is None


def test_join_results_keeps_the_row_with_more_seeds_where_seeds_overlap():
    """A file from before ``--first-seed`` (no ``seeds``: seeds 0 .. seeds - 1) holds seed 1 already."""
    _, rows = join_results([_payload("relay_n", [_row(1, 7, 50, 80.0)], seeds=[1]),
                            _payload("relay_n", [_row(2, 20, 100, 60.0)]),
                            _payload("relay_n", [_row(1, 9, 50, 90.0)], seeds=[2])])
    assert (rows[0]["seeds"], rows[0]["successes"], rows[0]["episodes"]) == (3, 29, 150)
    assert rows[0]["latency_p50_ms"] == (2 * 60.0 + 90.0) / 3


def test_join_results_pools_hand_offs_over_episodes_where_every_seed_has_them():
    """A progress mean is weighted by episodes (unlike a measured quantity, by seeds), and it is left
    out of a cell one of whose rows lacks it (a results.json from before it was recorded)."""
    first, second = {**_row(1, 7, 50, 80.0), "handoffs_mean": 1.0}, {**_row(1, 9, 150, 60.0), "handoffs_mean": 3.0}
    _, (pooled,) = join_results([_payload("relay_n", [first], seeds=[0]), _payload("relay_n", [second], seeds=[1])])
    assert pooled["handoffs_mean"] == (50 * 1.0 + 150 * 3.0) / 200 and pooled["latency_p50_ms"] == 70.0
    _, (partial,) = join_results([_payload("relay_n", [first], seeds=[0]), _payload("relay_n", [_row(1, 9, 150, 60.0)], seeds=[1])])
    assert "handoffs_mean" not in partial


def test_join_results_refuses_a_cell_whose_rows_were_run_differently():
    """An ablation (an override that changes what is learned) or another budget is not the same
    experiment; overrides that change only the record keeping, or their spacing, are."""
    first = _payload("transport_n", [_row(1, 7, 50, 80.0)], seeds=[0], options="progress=false keep_every=6000")
    ablation = _payload("transport_n", [_row(1, 9, 50, 60.0)], seeds=[1], options="progress=false policy.conf_weight=0")
    with pytest.raises(ValueError, match=r"N=6 latenttom complete identity holds rows run differently "
                                         r"\(overrides: \[\] against \['policy.conf_weight=0'\]\)"):
        join_results([first, ablation])
    with pytest.raises(ValueError, match="budget: 'a' against 'b'"):
        join_results([_payload("transport_n", [_row(1, 7, 50, 80.0)], seeds=[0], budget="a"),
                      _payload("transport_n", [_row(1, 9, 50, 60.0)], seeds=[1], budget="b")])
    with pytest.raises(ValueError, match="task options"):
        join_results([first, _payload("transport_n", [_row(1, 9, 50, 60.0)], seeds=[1],
                                      options="--task-option con_view=partial")])
    same = _payload("transport_n", [_row(1, 9, 50, 60.0)], seeds=[1], options="log_every=50 'torch_threads = 2'")
    _, (row,) = join_results([first, same])
    assert (row["seeds"], row["successes"]) == (2, 16)
    other_cell = _payload("transport_n", [{**_row(1, 9, 50, 60.0), "method": "nddp", "graph": "-"}], seeds=[0],
                          options="policy.conf_weight=0")
    assert len(join_results([first, other_cell])[1]) == 2  # setups are compared within a cell only
    with pytest.raises(ValueError, match="without its command"):
        join_results([{"task": "transport_n", "rows": [_row(1, 7, 50, 80.0)]}])


def test_join_results_refuses_two_tasks():
    with pytest.raises(ValueError, match="2 tasks"):
        join_results([_payload("relay_n", [_row(1, 1, 5, 1.0)]), _payload("transport_n", [_row(1, 1, 5, 1.0)])])
