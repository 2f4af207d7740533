"""benchmarks/failure_modes.py's records: a rerun skips a run classified from its newest
checkpoint, and classifies it again, in place of the older record, once it has trained on."""

import importlib.util
import json
from pathlib import Path

from sheafpolicy.train.checkpoint import checkpoint_identity, latest_checkpoint

SPEC = importlib.util.spec_from_file_location("failure_modes", Path(__file__).parents[1] / "benchmarks" / "failure_modes.py")
failure_modes = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(failure_modes)


def add_checkpoint(run: Path, step: int) -> None:
    directory = run / "checkpoints" / f"step_{step:08d}"
    directory.mkdir(parents=True)
    (directory / "manifest.json").write_text(json.dumps({"step": step}))


def test_a_rerun_skips_the_same_checkpoint_and_replaces_an_older_ones_record(tmp_path, monkeypatch):
    run, out = tmp_path / "run", tmp_path / "modes.json"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"task": "relay_n"}))
    add_checkpoint(run, 20000)
    played = []

    def classify(run_dir, episodes, seed, n_action_steps, sl=False):  # the rollouts, stubbed
        checkpoint = latest_checkpoint(run_dir)
        played.append(checkpoint.name)
        return {"run": run_dir, "task": "relay_n", "method": "nddp", "episodes": episodes, "seed": seed,
                "n_action_steps": 2, "counts": {"success": episodes}, "episodes_by_class": {},
                **checkpoint_identity(checkpoint)}

    monkeypatch.setattr(failure_modes, "failure_modes", classify)
    argv = [str(run), "--episodes", "3", "--seed", "7", "--out", str(out)]
    for _ in range(2):
        assert failure_modes.main(argv) == 0
    assert played == ["step_00020000"]  # the second run skipped
    assert failure_modes.main([*argv, "--sl"]) == 0  # other settings: a record of their own
    add_checkpoint(run, 24000)  # the run trained on after it was classified
    assert failure_modes.main(argv) == 0
    assert played == ["step_00020000", "step_00020000", "step_00024000"]
    records = json.loads(out.read_text())["records"]
    assert [(r["sl"], r["checkpoint"]) for r in records] == [(True, "step_00020000"), (False, "step_00024000")]
    assert records[1]["manifest_sha256"] == checkpoint_identity(run / "checkpoints" / "step_00024000")["manifest_sha256"]
