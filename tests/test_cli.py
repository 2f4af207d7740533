"""`sheafpolicy train` / `eval`: bad input exits non-zero with one clear line (fast, no dataset needed)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sheafpolicy.evaluate import cli as eval_cli
from sheafpolicy.evaluate import train_command as train_cli


def _train(tmp_path, *extra):
    return train_cli.main(["--task", "pusht2", "--method", "latenttom", "--data", str(tmp_path / "missing.zarr"),
                           "--out", str(tmp_path / "run"), *extra])


@pytest.mark.parametrize(
    "extra, message",
    [
        (["stpes=10"], "unknown key 'stpes'"),
        (["steps=ten"], "steps: expected an int"),
        (["policy.horizn=16"], "unknown key 'horizn' for PolicyConfig"),
        (["policy.horizon=long"], "horizon: expected an int"),
        ([], "dataset not found"),
    ],
)
def test_train_bad_input_exits_2(tmp_path, capsys, extra, message):
    assert _train(tmp_path, *extra) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_train_bad_config_file_and_method(tmp_path, capsys):
    (tmp_path / "c.yaml").write_text("lr: fast\n")
    assert _train(tmp_path, "--config", str(tmp_path / "c.yaml")) == 2
    assert "config.lr: expected a float" in capsys.readouterr().err
    assert train_cli.main(["--task", "pusht2", "--method", "magic", "--data", "x", "--out", str(tmp_path)]) == 2
    assert "method must be one of" in capsys.readouterr().err
    assert train_cli.main(["--out", str(tmp_path / "nothing"), "--resume"]) == 2
    assert "config.json not found" in capsys.readouterr().err


def test_eval_without_checkpoint_exits_2(tmp_path, capsys):
    assert eval_cli.main(["--ckpt", str(tmp_path), "--episodes", "2"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert eval_cli.main(["--ckpt", str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes must be >= 1" in capsys.readouterr().err


# ---------------------------------------------------------------- end to end on a tiny budget

TINY = ["steps=3", "batch_size=4", "warmup_steps=1", "policy.down_dims=8,16", "policy.encoder_hidden=8",
        "policy.ego_dim=4", "policy.con_dim=4", "policy.diffusion_step_embed_dim=8", "policy.num_inference_steps=2"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from sheafpolicy.data.collect import main as collect_main

    path = tmp_path_factory.mktemp("data") / "pusht2.zarr"
    assert collect_main(["--task", "pusht2", "--episodes", "4", "--out", str(path), "--quiet", "--obs_mode", "state"]) == 0
    return path


def _train_and_eval(dataset, run_dir, method, capsys):
    import json

    args = ["--task", "pusht2", "--method", method, "--data", str(dataset), "--out", str(run_dir)]
    assert train_cli.main([*args, *TINY, "progress=false"]) == 0
    assert json.loads((run_dir / "config.json").read_text())["method"] == method
    assert eval_cli.main(["--ckpt", str(run_dir), "--episodes", "2", "--workers", "1", "--env-option", "max_steps=6",
                          "--faults", "arm0=freeze:0:3", "--out", str(run_dir / "ev")]) == 0
    out = capsys.readouterr().out
    assert "success rate" in out and "episodes.csv" in out
    lines = (run_dir / "ev" / "episodes.csv").read_text().splitlines()
    assert len(lines) == 3 and "arm0=freeze:0:3" in lines[1]


def test_cli_collect_train_eval(dataset, tmp_path, capsys):
    _train_and_eval(dataset, tmp_path / "run", "latenttom_sl", capsys)
    args = ["--task", "pusht2", "--method", "latenttom_sl", "--data", str(dataset), "--out", str(tmp_path / "run")]
    assert train_cli.main([*args, *TINY]) == 2  # the run exists: needs --resume
    assert "--resume" in capsys.readouterr().err


def test_cli_resume_equals_an_uninterrupted_run(dataset, tmp_path):
    import shutil

    from sheafpolicy.train import latest_checkpoint, load_checkpoint

    def run(out, *extra):
        args = ["--task", "pusht2", "--method", "latenttom", "--data", str(dataset), "--out", str(out)]
        return train_cli.main([*args, *TINY, "steps=4", "checkpoint_every=2", "keep_checkpoints=5", "progress=false", *extra])

    assert run(tmp_path / "full") == 0 and run(tmp_path / "split") == 0
    shutil.rmtree(tmp_path / "split" / "checkpoints" / "step_00000004")  # as if stopped after step 2
    assert train_cli.main(["--out", str(tmp_path / "split"), "--resume"]) == 0
    full, _ = load_checkpoint(latest_checkpoint(tmp_path / "full"))
    split, state = load_checkpoint(latest_checkpoint(tmp_path / "split"))
    assert state["step"] == 4
    for group in full:
        for name, tensor in full[group].items():
            assert torch.equal(tensor, split[group][name]), (group, name)
    assert (tmp_path / "full" / "metrics.csv").read_text().count("\n") == (tmp_path / "split" / "metrics.csv").read_text().count("\n")


def test_cli_train_with_periodic_evaluation(dataset, tmp_path, capsys):
    from sheafpolicy.train.metrics import read_metrics

    args = ["--task", "pusht2", "--method", "nddp", "--data", str(dataset), "--out", str(tmp_path / "run")]
    assert train_cli.main([*args, *TINY, "eval_every=2", "eval_episodes=2", "progress=false"]) == 0
    assert "eval_metrics.csv" in capsys.readouterr().out
    rows = read_metrics(tmp_path / "run" / "eval_metrics.csv")
    assert [r["step"] for r in rows] == [2, 3]  # every 2 steps and at the end (steps=3)
    for row in rows:
        assert 0.0 <= row["eval/success"] <= 1.0 and row["eval/pos_err"] > 0 and row["eval/steps"] >= 1


@pytest.mark.parametrize("method", ["cdp", "nddp", "ncddp", "latenttom"])
def test_cli_every_method(dataset, tmp_path, capsys, method):
    _train_and_eval(dataset, tmp_path / method, method, capsys)


# ---------------------------------------------------------------- clear errors and nothing lost (end to end)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["policy.ego_dim=-1"], "ego_dim must be a positive int"),
        (["policy.down_dims=0,0,0"], r"down_dims[0] must be a positive int"),
        (["policy.nc_weight=-0.5"], "nc_weight must be a finite number >= 0"),
        (["ema_power=nan"], "ema_power must be a positive finite number"),
        (["policy=5"], "policy is a section"),
    ],
)
def test_bad_policy_values_exit_2_with_one_line(dataset, tmp_path, capsys, extra, message):
    args = ["--task", "pusht2", "--method", "latenttom", "--data", str(dataset), "--out", str(tmp_path / "run")]
    assert train_cli.main([*args, *TINY, "progress=false", *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_non_finite_loss_exits_2_naming_the_step(dataset, tmp_path, capsys, monkeypatch):
    from sheafpolicy.policy import LatentToMPolicy

    compute_loss = LatentToMPolicy.compute_loss

    def nan_diffusion(self, batch):
        out = compute_loss(self, batch)
        return {**out, "diffusion": out["diffusion"] * float("nan"), "loss": out["loss"] * float("nan")}

    monkeypatch.setattr(LatentToMPolicy, "compute_loss", nan_diffusion)
    args = ["--task", "pusht2", "--method", "nddp", "--data", str(dataset), "--out", str(tmp_path / "run")]
    assert train_cli.main([*args, *TINY, "progress=false"]) == 2
    err = capsys.readouterr().err
    assert "the loss is nan at step 1 (non-finite terms: diffusion=nan)" in err and err.count("\n") == 1


def test_an_unwritable_out_exits_2(dataset, capsys):
    if not Path("/sys/kernel").is_dir():
        pytest.skip("no sysfs here")
    args = ["--task", "pusht2", "--method", "nddp", "--data", str(dataset), "--out", "/sys/sheafpolicy-test/run"]
    assert train_cli.main([*args, *TINY, "progress=false"]) == 2
    err = capsys.readouterr().err
    assert "Operation not permitted: /sys/sheafpolicy-test" in err and err.count("\n") == 1


def test_config_json_holds_the_resolved_policy_and_resume_needs_the_same_dataset(dataset, tmp_path, capsys):
    import json
    import shutil

    from sheafpolicy.data import ReplayBuffer
    from sheafpolicy.policy import PolicyConfig

    data = tmp_path / "data.zarr"
    shutil.copytree(dataset, data)
    args = ["--task", "pusht2", "--method", "latenttom", "--data", str(data), "--out", str(tmp_path / "run")]
    assert train_cli.main([*args, *TINY, "steps=4", "checkpoint_every=2", "progress=false"]) == 0
    policy = json.loads((tmp_path / "run" / "config.json").read_text())["policy"]
    assert policy["down_dims"] == [8, 16] and policy["horizon"] == 16 and policy["sl_eta"] == 0.1  # defaults resolved
    assert set(policy) == {f.name for f in __import__("dataclasses").fields(PolicyConfig)} - {
        "method", "agents", "edges", "obs_shapes", "action_dims"}
    shutil.rmtree(tmp_path / "run" / "checkpoints" / "step_00000004")
    buf = ReplayBuffer.open(data, mode="a")
    buf.append_episode(buf.episode(0))  # the dataset grew since the run started
    assert train_cli.main(["--out", str(tmp_path / "run"), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "the dataset differs from the one the run was trained on (episode_ends_sha256" in err and "episodes 4 -> 5" in err
    buf.truncate(4)
    assert train_cli.main(["--out", str(tmp_path / "run"), "--resume"]) == 0


def test_a_horizon_longer_than_every_episode_warns(dataset, tmp_path):
    args = ["--task", "pusht2", "--method", "nddp", "--data", str(dataset), "--out", str(tmp_path / "run")]
    with pytest.warns(UserWarning, match="policy.horizon=512 is longer than every episode"):
        assert train_cli.main([*args, *TINY, "steps=1", "warmup_steps=0", "policy.horizon=512", "progress=false"]) == 0


def test_warnings_of_a_sub_command_are_one_line(capsys, monkeypatch):
    import warnings

    from sheafpolicy import cli

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)  # restored after the test
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    capsys.readouterr()
    warnings.showwarning("warmup_steps=500 >= steps=3:\n the learning rate never reaches lr", UserWarning, "x.py", 1)
    assert capsys.readouterr().err == "sheafpolicy train: warning: warmup_steps=500 >= steps=3: the learning rate never reaches lr\n"
    warnings.showwarning("old", DeprecationWarning, "x.py", 1)
    assert capsys.readouterr().err == "sheafpolicy train: warning (DeprecationWarning): old\n"
