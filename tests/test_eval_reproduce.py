"""`sheafpolicy reproduce` on a tiny budget: tables written, reruns resume instead of redoing."""

from __future__ import annotations

import json

from sheafpolicy.evaluate.reproduce import main as reproduce_main


def test_reproduce_is_resumable_per_method_and_seed(tmp_path):
    out = tmp_path / "rep"
    argv = ["--task", "pusht2", "--out", str(out), "--methods", "nddp", "latenttom_sl", "--seeds", "2",
            "--episodes", "2", "--collect-episodes", "3", "--steps", "2", "--workers", "1", "--env-option", "max_steps=4",
            "batch_size=4", "policy.down_dims=8,16", "policy.num_inference_steps=2", "progress=false"]
    assert reproduce_main(argv) == 0
    first = json.loads((out / "results.json").read_text())["results"]
    assert set(first) == {"nddp", "latenttom_sl"} and set(first["nddp"]) == {"0", "1"}
    assert set(first["nddp"]["0"]["eval"]) == {"nominal", "asymmetric_friction"}
    assert "## asymmetric_friction" in (out / "results.md").read_text()
    for figure in ("training_curves.png", "success.png", "consensus_pca_nddp.png", "consensus_pca_latenttom_sl.png",
                   "videos/latenttom_sl/episode_000.mp4", "videos/latenttom_sl/episode_000.png"):
        assert (out / figure).stat().st_size > 0, figure
    checkpoint = out / "nddp" / "seed_1" / "checkpoints" / "step_00000002" / "manifest.json"
    stamp = checkpoint.stat().st_mtime_ns
    summary = out / "latenttom_sl" / "seed_0" / "eval" / "nominal" / "summary.json"
    summary.unlink()  # as if interrupted during that evaluation
    assert reproduce_main(argv) == 0
    assert checkpoint.stat().st_mtime_ns == stamp  # finished training is not redone
    assert summary.is_file()
    assert json.loads((out / "results.json").read_text())["results"] == first  # seeded: the redone eval agrees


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
    assert len(sweeps) == 12 and {s["episodes"] for s in sweeps.values()} == {1}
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
    assert _success_on_first(tmp_path, "nominal", 2) == 0.5  # episodes 0 and 1, whatever the row order
    assert _success_on_first(tmp_path, "nominal", 4) == 0.75
