"""One training over several processes: 2 CPU ranks, gloo on 127.0.0.1, one launch (~10 s).

The ranks are started by torch's elastic launcher (``elastic_launch``, the machinery torchrun
runs: rendezvous, ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` / ``MASTER_ADDR`` per process) with
``tests/ddp_job.py``'s ``main`` as the entry point, forked from a launcher process that this
test forks: the workers inherit the imports (a torchrun subprocess spends ~15 s importing torch
and diffusers on this machine). The launcher has its own session, which the test kills after a
deadline whatever happens, so no process outlives it.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import signal
import socket
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from test_train import ACT, CON, HORIZON, N_OBS, SyntheticSequences, tiny_config

from sheafpolicy.train import TrainConfig, Trainer, latest_checkpoint, load_checkpoint
from sheafpolicy.train.metrics import read_metrics

LAUNCH_DEADLINE_S = 180  # the launch takes ~10 s; the deadline only stops a hung one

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


def _launcher(log: Path, nproc: int, port: int, args: tuple) -> None:
    """The launcher process: its own session, output to ``log``, ``nproc`` forked ranks of ``ddp_job.main``."""
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    import ddp_job

    os.setsid()
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    sys.stdout = sys.stderr = open(1, "w", buffering=1, closefd=False)  # not pytest's capture: the log, by line
    os.environ.update(GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1")
    config = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=nproc, rdzv_backend="c10d",
                          rdzv_endpoint=f"127.0.0.1:{port}", max_restarts=0, monitor_interval=0.2, start_method="fork",
                          run_id="test_distributed")
    try:
        elastic_launch(config, ddp_job.main)(*args)
    except BaseException as exc:  # a failed rank: the test reads the log
        print(f"launch failed: {exc!r}", flush=True)
        os._exit(1)
    os._exit(0)


def launch(log: Path, *args, nproc: int = 2) -> int:
    """Run ``ddp_job.main(*args)`` on ``nproc`` ranks; returns the launcher's exit code."""
    launcher = multiprocessing.get_context("fork").Process(target=_launcher, args=(log, nproc, _free_port(), args))
    launcher.start()
    launcher.join(LAUNCH_DEADLINE_S)
    with contextlib.suppress(ProcessLookupError):  # the launcher's session: its ranks too, should any be left
        os.killpg(launcher.pid, signal.SIGKILL)
    launcher.join()
    if launcher.exitcode == -signal.SIGKILL:
        pytest.fail(f"the ranks did not finish within {LAUNCH_DEADLINE_S} s:\n{log.read_text()[-3000:]}")
    return launcher.exitcode


def _tensors(run_dir: Path) -> dict[str, dict[str, torch.Tensor]]:
    return load_checkpoint(latest_checkpoint(run_dir))[0]


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> tuple[Path, str]:
    """``tests/ddp_job.py`` on 2 ranks: its output folder and what it printed."""
    from sheafpolicy.data.collect import main as collect_main

    data = tmp_path_factory.mktemp("data") / "pusht2.zarr"
    assert collect_main(["--task", "pusht2", "--episodes", "2", "--out", str(data), "--quiet", "--obs_mode", "state"]) == 0
    out = tmp_path_factory.mktemp("ddp")
    log = out.parent / "ddp.log"
    status = launch(log, out, data)
    assert status == 0, log.read_text()[-3000:]
    return out, log.read_text()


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


def test_every_rank_raises_what_rank_0_refuses(job):
    job, _ = job
    refused = [json.loads((job / f"rank{r}.json").read_text()).get("refused") for r in (0, 1)]
    assert refused[0] is not None and "already holds a run" in refused[0]
    assert refused[1] == f"rank 0: {refused[0]}"  # the same error type (FileExistsError), rank 0's message


def test_the_train_command_runs_under_torchrun_unchanged(job):
    job, printed = job
    assert printed.count("trained latenttom on pusht2: 2 steps") == 1  # rank 0 reports, alone
    assert [json.loads((job / f"rank{r}.json").read_text())["cli_status"] for r in (0, 1)] == [0, 0]
    state = load_checkpoint(latest_checkpoint(job / "cli"))[1]
    assert state["step"] == 2 and state["world_size"] == 2 and len(state["rng_per_rank"]) == 2


def test_a_global_batch_that_the_processes_cannot_share_is_refused(monkeypatch, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("LOCAL_RANK", "0")
    with pytest.raises(ValueError, match="batch_size=5 is the global batch and must be divisible by the 2 processes"):
        Trainer(regression_config(batch_size=5), Regression(), regression_data(), tmp_path)
