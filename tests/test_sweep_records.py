"""benchmarks/sweep_records.py on a hand-built sweep cell: pooled successes and their interval,
the key read from the run, the kept checkpoints, replacement on a rerun, and its refusals."""

import importlib.util
import json
import statistics
from pathlib import Path

import pytest

from sheafpolicy.data.replay_buffer import ReplayBuffer
from sheafpolicy.envs.properties import wilson_interval

SPEC = importlib.util.spec_from_file_location("sweep_records", Path(__file__).parents[1] / "benchmarks" / "sweep_records.py")
sweep_records = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(sweep_records)


FIRST_HANDOFFS = [1, 2] * 25  # per-episode hand-offs of the sweep's 50 starts
NEXT_HANDOFFS = [0, 2, 4, 2] * 25  # and of the 100 more


def write_eval(directory: Path, episodes: int, wins: int, checkpoint: str = "step_00024000",
               handoffs: list[int] = FIRST_HANDOFFS):
    directory.mkdir(parents=True)
    summary = {"episodes": episodes, "success_mean": wins / episodes, "checkpoint": checkpoint,
               "handoffs_mean": statistics.mean(handoffs), "handoffs_std": statistics.stdev(handoffs)}
    (directory / "summary.json").write_text(json.dumps(summary))


@pytest.fixture
def cell(tmp_path, monkeypatch):
    """A latenttom cell of a relay sweep over 3 agents: its run, the SL cell's evaluation, 2 checkpoints."""
    monkeypatch.chdir(tmp_path)
    ReplayBuffer.create("data/n3.zarr", {"arm0/ego/eef": ((5,), "float32")}, attrs={"agents": ["arm0", "arm1", "arm2"]})
    run = tmp_path / "n3" / "latenttom" / "chain_orthogonal" / "seed_1"
    run.mkdir(parents=True)
    config = {"data": "data/n3.zarr", "method": "latenttom", "seed": 1, "graph": "chain",
              "policy": {"restriction_maps": "orthogonal", "edge_dim": 8}}
    (run / "config.json").write_text(json.dumps(config))
    rows = ["step,diffusion,nc,loss"] + [f"{s},{0.1 if s > 23000 else 9.0},0.002,1" for s in range(7000, 24001, 1000)] \
        + [f"{s},{0.3 if s > 5000 else 7.0},0.004,1" for s in (4000, 5500, 6000)]
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    write_eval(run / "eval" / "nominal", 50, 3)
    write_eval(run / "eval" / "nominal_100ep_seed200000", 100, 7, handoffs=NEXT_HANDOFFS)
    write_eval(run / "eval" / "nominal_100ep_seed200000_sl", 100, 9)
    write_eval(tmp_path / "n3" / "latenttom_sl" / "chain_orthogonal" / "seed_1" / "eval" / "nominal", 50, 4)
    write_eval(run / "eval" / "nominal_50ep_step_00006000", 50, 1, checkpoint="step_00006000")
    return run


def test_final_and_checkpoint_records(cell, tmp_path):
    out, ckpts = tmp_path / "final.json", tmp_path / "ckpts.json"
    for _ in range(2):  # a rerun replaces its records
        assert sweep_records.main([str(cell), "--out", str(out), "--checkpoints-out", str(ckpts)]) == 0
    assert sweep_records.main([str(cell), "--sl", "--out", str(out)]) == 0
    plain, sl = json.loads(out.read_text())["records"]
    episodes = FIRST_HANDOFFS + NEXT_HANDOFFS  # the interval of the 150 episodes' mean, from the episodes themselves
    mean, half = statistics.mean(episodes), 1.96 * statistics.stdev(episodes) / len(episodes) ** 0.5
    key = {"n_arms": 3, "seed": 1, "graph": "chain", "maps": "orthogonal", "edge_dim": 8}
    assert plain == {**key, "method": "latenttom", "checkpoint": "step_00024000", "first_50": 3, "next_100": 7,
                     "successes": 10, "episodes": 150,
                     "success_ci95": [round(b, 4) for b in wilson_interval(10, 150)],
                     "handoffs_mean_first_50": 1.5, "handoffs_mean_next_100": 2.0,
                     "handoffs_mean": round(mean, 2), "handoffs_ci95": [round(mean - half, 2), round(mean + half, 2)],
                     "diffusion_loss_mean_23001_24000": 0.1, "nc_loss_mean_23001_24000": 0.002}
    assert (sl["method"], sl["first_50"], sl["next_100"], sl["successes"]) == ("latenttom_sl", 4, 9, 13)
    (checkpoint,) = json.loads(ckpts.read_text())["records"]
    assert checkpoint == {**key, "method": "latenttom", "step": 6000, "episodes": 50, "success": 0.02,
                          "handoffs_mean": 1.5, "handoffs_std": statistics.stdev(FIRST_HANDOFFS),
                          "diffusion_loss_mean_last_1000": 0.3}


def test_refuses_mismatched_checkpoints_and_missing_evaluations(cell, tmp_path):
    write_eval(cell / "eval" / "nominal_100ep_seed7", 100, 1, checkpoint="step_00023500")
    with pytest.raises(SystemExit, match="played step_00024000, the nominal_100ep_seed7 evaluation step_00023500"):
        sweep_records.main([str(cell), "--more", "nominal_100ep_seed7", "--out", str(tmp_path / "x.json")])
    with pytest.raises(SystemExit, match="no evaluation at .*nominal_100ep_seed9/summary.json"):
        sweep_records.main([str(cell), "--more", "nominal_100ep_seed9", "--out", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()


def test_add_records_waits_for_the_files_lock(tmp_path):
    """Two post-processing jobs finishing together must not drop each other's records: a writer
    holding the records file's lock keeps add_records from reading the file until it lets go."""
    import threading

    from filelock import FileLock

    path = tmp_path / "records.json"
    first = {"n_arms": 3, "method": "nddp", "seed": 0, "successes": 5}
    second = {"n_arms": 3, "method": "latenttom", "seed": 0, "successes": 7}
    with FileLock(str(path) + ".lock"):
        writer = threading.Thread(target=sweep_records.add_records, args=(path, [second], "test"))
        writer.start()
        writer.join(timeout=0.5)
        assert writer.is_alive() and not path.exists()
        path.write_text(json.dumps({"what": "test", "records": [first]}))  # the lock holder's own write
    writer.join(timeout=30)
    assert not writer.is_alive()
    assert json.loads(path.read_text())["records"] == [first, second]
