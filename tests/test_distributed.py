"""One training over several processes: torchrun, 2 CPU processes, gloo on loopback (one launch, ~25 s).

The launches run under a deadline in their own session, which the test kills whatever happens,
so no process outlives it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from test_train import ACT, CON, HORIZON, N_OBS, SyntheticSequences, tiny_config

from sheafpolicy.train import TrainConfig, Trainer, latest_checkpoint, load_checkpoint
from sheafpolicy.train.metrics import read_metrics

TESTS = Path(__file__).resolve().parent
LAUNCH_DEADLINE_S = 240  # a launch takes ~15 s; the deadline only stops a hung one

#: the real policy's run for the resume check: checkpoints after steps 3 and 6
POLICY_CONFIG = tiny_config(steps=6, batch_size=4, checkpoint_every=3, keep_checkpoints=5)
#: a toy network for ``sheafpolicy train`` on a collected pusht2 store
TINY_CLI = ["policy.down_dims=8,16", "policy.encoder_hidden=8", "policy.horizon=4", "policy.n_action_steps=2",
            "policy.ego_dim=4", "policy.con_dim=4", "policy.diffusion_step_embed_dim=8"]


class Regression(nn.Module):
    """A deterministic stand-in (its loss draws no random numbers): least squares of arm0's action
    chunk from its observation, so the parameters depend only on the batches and the gradient."""

    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(N_OBS * CON, HORIZON * ACT)

    def compute_loss(self, batch):
        x = batch["obs"]["arm0"]["con/state"].flatten(1)
        y = batch["action"]["arm0"].flatten(1)
        return {"loss": ((self.linear(x) - y) ** 2).mean()}


def regression_config(batch_size: int = 8) -> TrainConfig:
    # 24 windows at batch 8: 5 steps cross an epoch boundary
    return TrainConfig(steps=5, batch_size=batch_size, warmup_steps=1, lr=1e-2, log_every=1, checkpoint_every=5,
                       progress=False)


def regression_data() -> SyntheticSequences:
    return SyntheticSequences(n=24)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(*args: str, nproc: int = 2) -> subprocess.CompletedProcess:
    """``torchrun --nproc-per-node nproc ARGS`` on 127.0.0.1 with a deadline; every process it started is killed after."""
    command = [sys.executable, "-m", "torch.distributed.run", f"--nproc-per-node={nproc}", "--nnodes=1",
               "--master-addr=127.0.0.1", f"--master-port={_free_port()}", "--max-restarts=0", "--monitor-interval=0.2",
               *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo", "PYTHONPATH": str(TESTS)}
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                            start_new_session=True)
    try:
        output, _ = proc.communicate(timeout=LAUNCH_DEADLINE_S)
    except subprocess.TimeoutExpired:
        output = None
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # torchrun's workers too, should any be left
        except ProcessLookupError:
            pass
    if output is None:
        output, _ = proc.communicate()
        pytest.fail(f"torchrun did not finish within {LAUNCH_DEADLINE_S} s:\n{output[-3000:]}")
    return subprocess.CompletedProcess(command, proc.returncode, output, "")


def _tensors(run_dir: Path) -> dict[str, dict[str, torch.Tensor]]:
    return load_checkpoint(latest_checkpoint(run_dir))[0]


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> tuple[Path, str]:
    """``tests/ddp_job.py`` on 2 ranks: its output folder and what it printed."""
    from sheafpolicy.data.collect import main as collect_main

    data = tmp_path_factory.mktemp("data") / "pusht2.zarr"
    assert collect_main(["--task", "pusht2", "--episodes", "2", "--out", str(data), "--quiet", "--obs_mode", "state"]) == 0
    out = tmp_path_factory.mktemp("ddp")
    result = torchrun(str(TESTS / "ddp_job.py"), str(out), str(data))
    assert result.returncode == 0, result.stdout[-3000:]
    return out, result.stdout


def test_two_ranks_at_global_batch_b_train_like_one_process_at_batch_b(job, tmp_path):
    job, _ = job
    torch.manual_seed(0)
    alone = Trainer(regression_config(), Regression(), regression_data(), tmp_path / "one").fit()
    torch.manual_seed(0)
    Trainer(regression_config(batch_size=4), Regression(), regression_data(), tmp_path / "per_rank").fit()
    two, one, per_rank = _tensors(job / "regression"), _tensors(tmp_path / "one"), _tensors(tmp_path / "per_rank")
    for group in ("model", "ema", "optimizer"):
        for name, tensor in one[group].items():
            torch.testing.assert_close(two[group][name], tensor, rtol=1e-5, atol=1e-6, msg=f"{group}/{name}")
    # batch_size is the global batch: one process at the per-rank batch trains something else
    assert (per_rank["model"]["linear.weight"] - two["model"]["linear.weight"]).abs().max() > 1e-3
    # the logged losses are the means over the global batch
    for rank in (0, 1):
        assert json.loads((job / f"rank{rank}.json").read_text())["regression"] == pytest.approx(alone, rel=1e-5)


def test_only_rank_0_writes_and_every_rank_state_is_checkpointed(job):
    job, _ = job
    run = job / "full"
    assert [r["step"] for r in read_metrics(run / "metrics.csv")] == [1, 2, 3, 4, 5, 6]  # one writer: no duplicate rows
    assert json.loads((run / "config.json").read_text())["device"] == "cpu"
    state = load_checkpoint(latest_checkpoint(run))[1]
    assert state["world_size"] == 2 and state["rng_per_rank"][0] == state["rng"]
    assert state["rng_per_rank"][1]["torch"] != state["rng"]["torch"]  # the ranks draw independent noise
    assert sorted(p.name for p in job.iterdir()) == ["cli", "full", "rank0.json", "rank1.json", "regression", "split"]


def test_a_resumed_two_rank_run_equals_an_uninterrupted_one(job):
    job, _ = job
    full, split = _tensors(job / "full"), _tensors(job / "split")
    for group in full:
        for name, tensor in full[group].items():
            assert torch.equal(tensor, split[group][name]), (group, name)
    for rank in (0, 1):
        losses = json.loads((job / f"rank{rank}.json").read_text())
        assert len(losses["full"]) == 6 and losses["split"] == losses["full"]  # float equality: bit-exact


def test_the_train_command_runs_under_torchrun_unchanged(job):
    job, printed = job
    assert printed.count("trained latenttom on pusht2: 2 steps") == 1  # rank 0 reports, alone
    state = load_checkpoint(latest_checkpoint(job / "cli"))[1]
    assert state["step"] == 2 and state["world_size"] == 2 and len(state["rng_per_rank"]) == 2


def test_a_global_batch_that_the_processes_cannot_share_is_refused(monkeypatch, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("LOCAL_RANK", "0")
    with pytest.raises(ValueError, match="batch_size=5 is the global batch and must be divisible by the 2 processes"):
        Trainer(regression_config(batch_size=5), Regression(), regression_data(), tmp_path)
