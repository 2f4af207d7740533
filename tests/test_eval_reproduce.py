"""`sheafpolicy reproduce` on a tiny budget: tables written, reruns resume instead of redoing."""

from __future__ import annotations

import json
import re

import pytest

from sheafpolicy.envs import make
from sheafpolicy.evaluate.reproduce import main as reproduce_main
from sheafpolicy.train.recipes import get_recipe, protocol_recipe


def test_reproduce_is_resumable_per_method_and_seed(tmp_path, capsys):
    out = tmp_path / "rep"
    argv = ["--task", "pusht2", "--out", str(out), "--methods", "nddp", "latenttom_sl", "--seeds", "2",
            "--episodes", "2", "--collect-episodes", "3", "--steps", "2", "--workers", "1", "--env-option", "max_steps=4",
            "batch_size=4", "policy.down_dims=8,16", "policy.num_inference_steps=2", "progress=false"]
    assert reproduce_main(argv) == 0
    first = json.loads((out / "results.json").read_text())["results"]
    assert set(first) == {"nddp", "latenttom_sl"} and set(first["nddp"]) == {"0", "1"}
    assert set(first["nddp"]["0"]["eval"]) == {"nominal", "asymmetric_friction"}
    text = (out / "results.md").read_text()
    assert "## asymmetric_friction" in text and f"recipe {protocol_recipe('pusht2')}, " in text
    # success pooled over both seeds' episodes, with its Wilson interval
    assert "success, all episodes (95% CI)" in text and re.search(r"\b[0-4]/4 \[\d+%, \d+%\]", text)
    for figure in ("training_curves.png", "success.png", "consensus_pca_nddp.png", "consensus_pca_latenttom_sl.png",
                   "videos/latenttom_sl/episode_000.mp4", "videos/latenttom_sl/episode_000.png"):
        assert (out / figure).stat().st_size > 0, figure
    checkpoint = out / "nddp" / "seed_1" / "checkpoints" / "step_00000002" / "manifest.json"
    stamp = checkpoint.stat().st_mtime_ns
    summary = out / "latenttom_sl" / "seed_0" / "eval" / "nominal" / "summary.json"
    summary.unlink()  # as if interrupted during that evaluation
    legacy = out / "nddp" / "seed_1" / "eval" / "nominal" / "summary.json"
    legacy.write_text(json.dumps({k: v for k, v in json.loads(legacy.read_text()).items()
                                  if k not in ("checkpoint", "manifest_sha256")}))  # names no checkpoint: redone
    assert reproduce_main(argv) == 0
    assert checkpoint.stat().st_mtime_ns == stamp  # finished training is not redone
    assert summary.is_file() and json.loads(legacy.read_text())["checkpoint"] == "step_00000002"
    assert json.loads((out / "results.json").read_text())["results"] == first  # seeded: the redone eval agrees
    capsys.readouterr()

    # cached results are keyed by everything that made them: other settings are refused, not relabelled
    fewer = [a if a != "2" or argv[i - 1] != "--steps" else "1" for i, a in enumerate(argv)]
    assert reproduce_main(fewer) == 2
    assert "holds a run with another config (steps: 2 -> 1)" in capsys.readouterr().err
    assert checkpoint.stat().st_mtime_ns == stamp
    record = json.loads(summary.read_text())
    summary.write_text(json.dumps({**record, "manifest_sha256": "0" * 64}))  # made from other weights
    assert reproduce_main(argv) == 2
    assert "holds an evaluation with other settings (manifest_sha256 '0000" in capsys.readouterr().err
    assert reproduce_main([*argv, "seed=3"]) == 2
    assert "an override sets seed, which reproduce sets itself: use --seeds" in capsys.readouterr().err
    (tmp_path / "c.yaml").write_text("steps: 500\n")
    assert reproduce_main([*argv, "--config", str(tmp_path / "c.yaml")]) == 2
    assert "--config sets steps, which reproduce sets itself: use --steps" in capsys.readouterr().err


def test_latenttom_sl_is_the_latenttom_run_evaluated_with_sl_and_an_own_run_is_kept(tmp_path):
    """One training serves latenttom and latenttom_sl; a latenttom_sl run trained on its own (before) stays in use."""
    from sheafpolicy.evaluate.jobs import training_method
    from sheafpolicy.train.checkpoint import checkpoint_identity, latest_checkpoint

    out = tmp_path / "rep"
    argv = ["--task", "pusht2", "--out", str(out), "--methods", "latenttom", "latenttom_sl", "--seeds", "1",
            "--episodes", "2", "--collect-episodes", "2", "--steps", "2", "--workers", "1", "--env-option", "max_steps=4",
            "batch_size=4", "policy.down_dims=8,16", "policy.num_inference_steps=2", "progress=false"]
    assert reproduce_main(argv) == 0
    assert not (out / "latenttom_sl" / "seed_0" / "checkpoints").exists()
    identity = checkpoint_identity(latest_checkpoint(out / "latenttom" / "seed_0"))
    summaries = {m: json.loads((out / m / "seed_0" / "eval" / "nominal" / "summary.json").read_text())
                 for m in ("latenttom", "latenttom_sl")}
    for method, summary in summaries.items():
        assert summary["manifest_sha256"] == identity["manifest_sha256"], method
    assert summaries["latenttom_sl"]["consensus_at_inference"] is True and "consensus_at_inference" not in summaries["latenttom"]
    results = json.loads((out / "results.json").read_text())["results"]
    assert results["latenttom_sl"]["0"]["train_seconds"] == results["latenttom"]["0"]["train_seconds"]
    assert (out / "videos" / "latenttom_sl" / "episode_000.mp4").is_file()

    # an output directory from before, where latenttom_sl trained its own run: that run stays in use
    own = out / "latenttom_sl" / "seed_0"
    assert training_method("latenttom_sl", own) == "latenttom" and training_method("nddp", own) == "nddp"
    (own / "config.json").write_text("{}")
    assert training_method("latenttom_sl", own) == "latenttom_sl"


def test_reproduce_extends_a_partial_dataset_and_refuses_a_larger_one(tmp_path):
    from argparse import Namespace

    from sheafpolicy.data import ReplayBuffer
    from sheafpolicy.data.collect import collect
    from sheafpolicy.evaluate.reproduce import prepare_dataset

    data = tmp_path / "dataset.zarr"
    collect("pusht2", 2, data, options={"obs_mode": "state"}, progress=False)
    args = Namespace(task="pusht2", collect_episodes=3, workers=1, obs_mode="state", recipe="mlp_h16", task_option=[])
    prepare_dataset(args, data)
    buf = ReplayBuffer.open(data)
    assert buf.n_episodes == 3 and buf.attrs["episode_seeds"][:2] == [0, 1]
    with pytest.raises(ValueError, match="holds 3 demonstrations, more than --collect-episodes 2"):
        prepare_dataset(Namespace(**{**vars(args), "collect_episodes": 2}), data)
    # a complete store collected with other task options is refused, not reused under the new ones
    with pytest.raises(ValueError, match=r"collected with other task options \(stored, given\): \{'action_mode': \('delta', 'absolute'\)\}"):
        prepare_dataset(Namespace(**{**vars(args), "recipe": "mlp_h16_abs"}), data)
    with pytest.raises(ValueError, match="--task-option 'n_arms' is not of the form KEY=VALUE"):
        prepare_dataset(Namespace(**{**vars(args), "task_option": ["n_arms"]}), data)
    with pytest.raises(ValueError, match=r"--task-option obs_mode=...: use --obs-mode"):
        prepare_dataset(Namespace(**{**vars(args), "task_option": ["obs_mode=rgb"]}), data)


def test_message_drop_is_swept_only_for_methods_that_exchange_messages():
    from sheafpolicy.evaluate.reproduce import SWEEPS, sweeps_for

    assert "drop" in sweeps_for("latenttom_sl") and sweeps_for("latenttom_sl") == SWEEPS
    for method in ("cdp", "nddp", "latenttom"):
        assert set(sweeps_for(method)) == {"freeze", "delay", "noise"}
    assert [n for n, _ in SWEEPS["freeze"][1]] == [2, 5, 10, 20, 40]


def test_reproduce_rejects_bad_budgets(capsys):
    assert reproduce_main(["--task", "pusht2", "--seeds", "0"]) == 2
    assert "--seeds must be >= 1" in capsys.readouterr().err


def test_fault_sweeps_use_their_own_episode_count(tmp_path, capsys):
    out = tmp_path / "rep"

    def argv(episodes: int) -> list[str]:
        return ["--task", "pusht2", "--out", str(out), "--methods", "latenttom_sl", "--seeds", "1",
                "--episodes", str(episodes), "--robustness", "--robustness-episodes", "1", "--collect-episodes", "2",
                "--steps", "2", "--workers", "1", "--env-option", "max_steps=4", "batch_size=4",
                "policy.down_dims=8,16", "policy.num_inference_steps=2", "progress=false"]

    assert reproduce_main(argv(2)) == 0
    evals = json.loads((out / "results.json").read_text())["results"]["latenttom_sl"]["0"]["eval"]
    assert evals["nominal"]["episodes"] == 2
    sweeps = {name: s for name, s in evals.items() if name not in ("nominal", "asymmetric_friction")}
    assert len(sweeps) == 14 and {s["episodes"] for s in sweeps.values()} == {1}
    assert evals["drop_1.0"]["faults"] == "arm0=drop:1.0"
    text = (out / "results.md").read_text()
    for fault in ("freeze", "delay", "drop", "noise"):
        assert f"## fault: {fault} (robustness_{fault}.png)" in text and (out / f"robustness_{fault}.png").is_file()
    capsys.readouterr()
    # another episode count would mix two protocols in one table: refused
    assert reproduce_main(argv(3)) == 2
    assert "holds an evaluation with other settings (episodes 2 -> 3)" in capsys.readouterr().err


def test_sweep_baseline_uses_the_sweeps_start_states(tmp_path):
    from sheafpolicy.evaluate.report import write_csv
    from sheafpolicy.evaluate.reproduce import _success_on_first

    rows = [{"episode": k, "seed": 100000 + k, "success": ok} for k, ok in enumerate([True, False, True, True])]
    write_csv(list(reversed(rows)), tmp_path / "eval" / "nominal" / "episodes.csv")
    assert _success_on_first(tmp_path / "eval", "nominal", 2) == 0.5  # episodes 0 and 1, whatever the row order
    assert _success_on_first(tmp_path / "eval", "nominal", 4) == 0.75


def test_a_recipes_eval_env_is_what_its_policies_are_evaluated_on(tmp_path):
    """A recipe that collects from a wider start distribution (``eval_env``) is evaluated on the task's
    own: the dataset records the collection's options, every evaluation the recipe's ``eval_env``."""
    from sheafpolicy.data import ReplayBuffer
    from sheafpolicy.envs import make
    from sheafpolicy.train.recipes import RECIPES

    for name, recipe in RECIPES.items():  # every eval_env sets its options back to the task's defaults
        defaults = make("pusht2").config
        assert all(defaults[k] == v for k, v in recipe.eval_env.items()), name
    out = tmp_path / "rep"
    argv = ["--task", "pusht2", "--out", str(out), "--methods", "cdp", "--seeds", "1", "--episodes", "1",
            "--collect-episodes", "2", "--steps", "2", "--workers", "1", "--recipe", "mlp_h16_abs_long_yawspread",
            "--env-option", "max_steps=4", "batch_size=4", "policy.num_inference_steps=2", "progress=false"]
    assert reproduce_main(argv) == 0
    assert ReplayBuffer.open(out / "dataset.zarr").attrs["options"]["goal_yaw_spread_deg"] == 8.0
    for condition in ("nominal", "asymmetric_friction"):
        env = json.loads((out / "cdp" / "seed_0" / "eval" / condition / "summary.json").read_text())["env"]
        assert env["goal_yaw_spread_deg"] == 0.0 and env["max_steps"] == 4, condition


@pytest.mark.parametrize("task", ["pusht2", "pour2", "transport_n", "relay_n"])
def test_each_task_protocol_recipe_builds_its_scene_for_collection_and_evaluation(task):
    recipe = get_recipe(protocol_recipe(task))
    make(task, **recipe.env).close()  # a task refuses an option it does not have, in one line
    make(task, **{**recipe.env, **recipe.eval_env}).close()
    # pusht2's own: demonstrations turn the goal, evaluation keeps the task's starts
    assert (recipe.env.get("goal_yaw_spread_deg", 0.0) > 0.0) == (task == "pusht2")
    assert recipe.eval_env.get("goal_yaw_spread_deg", 0.0) == 0.0
