"""`sheafpolicy train` / `eval`: bad input exits non-zero with one clear line (fast, no dataset needed)."""

from __future__ import annotations

import pytest

from sheafpolicy.evaluate import cli as eval_cli
from sheafpolicy.train import cli as train_cli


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
