"""Replay buffer, sequence sampler and ``collect`` (fast)."""

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from sheafpolicy.data import ReplayBuffer, SequenceDataset
from sheafpolicy.data.collect import collect, main, parse_task_options

SCHEMA = {"arm0/ego/eef": ((2,), "<f4"), "con/state": ((3,), "<f4"), "arm0/action": ((2,), "<f4"),
          "arm0/ego/wrist_rgb": ((4, 4, 3), "|u1")}


def _episode(length, start):
    t = np.arange(start, start + length, dtype=np.float32)
    return {"arm0/ego/eef": np.stack([t, -t], 1), "con/state": np.stack([t, t, t], 1),
            "arm0/action": np.stack([t, 2 * t], 1),
            "arm0/ego/wrist_rgb": np.broadcast_to(t[:, None, None, None] % 256, (length, 4, 4, 3)).astype(np.uint8)}


@pytest.fixture
def store(tmp_path):
    buf = ReplayBuffer.create(tmp_path / "s.zarr", SCHEMA, {"agents": ["arm0"], "task": "toy"})
    buf.append_episode(_episode(5, 0))
    buf.append_episode(_episode(3, 100))
    return tmp_path / "s.zarr"


def test_round_trip(store):
    buf = ReplayBuffer.open(store)
    assert buf.n_episodes == 2 and buf.n_steps == 8
    np.testing.assert_array_equal(buf.episode_ends, [5, 8])
    for i, (length, start) in enumerate([(5, 0), (3, 100)]):
        for k, v in _episode(length, start).items():
            np.testing.assert_array_equal(buf.episode(i)[k], v)
    assert buf.attrs["task"] == "toy"


def test_sequence_windows_pad_with_edge_frames(store):
    ds = SequenceDataset(store, horizon=4, n_obs_steps=2, n_action_steps=2)
    # episode of 5: starts -1..2 (4 windows); episode of 3: one window start -1..0 (2 windows)
    assert len(ds) == 4 + 2
    first = ds[0]
    np.testing.assert_array_equal(first["obs"]["arm0"]["ego/eef"][:, 0].numpy(), [0, 0])  # padded start
    np.testing.assert_array_equal(first["action"]["arm0"][:, 0].numpy(), [0, 0, 1, 2])
    last = ds[len(ds) - 1]
    np.testing.assert_array_equal(last["obs"]["arm0"]["ego/eef"][:, 0].numpy(), [100, 101])
    # no action_mode in the store: displacements, so the steps past the end hold still (zeros)
    assert ds.action_mode == "delta"
    np.testing.assert_array_equal(last["action"]["arm0"].numpy(), [[100, 200], [101, 202], [102, 204], [0, 0]])
    assert first["obs"]["arm0"]["con/state"].dtype == torch.float32
    assert first["obs"]["arm0"]["ego/wrist_rgb"].dtype == torch.uint8
    assert first["obs"]["arm0"]["ego/wrist_rgb"].shape == (2, 4, 4, 3)
    norm = ds.normalizer_data()
    assert norm["obs"]["arm0"]["ego/eef"].shape == (8, 2)
    # the hold action is a training target, so the normaliser's action range must contain it
    assert norm["action"]["arm0"].shape == (9, 2) and not norm["action"]["arm0"][-1].any()
    assert ds.meta()["agents"] == ["arm0"]


@pytest.mark.parametrize("mode, padded", [("delta", [0, 0]), ("absolute", [102, 204]), ("relative", [0, 0])])
def test_action_padding_follows_the_action_mode(tmp_path, mode, padded):
    buf = ReplayBuffer.create(tmp_path / "s.zarr", SCHEMA, {"agents": ["arm0"], "task": "toy", "options": {"action_mode": mode}})
    buf.append_episode(_episode(3, 100))
    ds = SequenceDataset(tmp_path / "s.zarr", horizon=6, n_obs_steps=2, n_action_steps=4)
    last = ds[len(ds) - 1]["action"]["arm0"].numpy()
    np.testing.assert_array_equal(last, [[100, 200], [101, 202], [102, 204], padded, padded, padded])
    np.testing.assert_array_equal(ds[0]["action"]["arm0"][0].numpy(), [100, 200])  # before the start: the first action
    assert ds.action_mode == mode
    assert len(ds.normalizer_data()["action"]["arm0"]) == (3 if mode == "absolute" else 4)
    bad = ReplayBuffer.create(tmp_path / "b.zarr", SCHEMA, {"agents": ["arm0"], "task": "toy", "options": {"action_mode": "velocity"}})
    bad.append_episode(_episode(3, 0))
    with pytest.raises(ValueError, match="action_mode must be one of"):
        SequenceDataset(tmp_path / "b.zarr", horizon=4, n_obs_steps=2, n_action_steps=2)


@pytest.mark.parametrize("mode", ["delta", "absolute"])
def test_windows_to_the_episode_end_condition_on_every_step(tmp_path, mode):
    """Diffusion Policy's sampler never conditions on an episode's last ``horizon - n_obs_steps -
    n_action_steps + 1`` steps; ``pad_to_end=True`` makes every step the current observation of
    exactly one window, its actions past the end padded as the action mode says."""
    buf = ReplayBuffer.create(tmp_path / "s.zarr", SCHEMA, {"agents": ["arm0"], "task": "toy", "options": {"action_mode": mode}})
    buf.append_episode(_episode(10, 0))
    buf.append_episode(_episode(12, 100))
    kw = dict(horizon=6, n_obs_steps=2, n_action_steps=2)
    default, to_end = SequenceDataset(tmp_path / "s.zarr", **kw), SequenceDataset(tmp_path / "s.zarr", **kw, pad_to_end=True)
    current = lambda ds: [int(ds[k]["obs"]["arm0"]["ego/eef"][-1, 0]) for k in range(len(ds))]  # noqa: E731
    assert current(to_end) == [*range(10), *range(100, 112)]
    assert current(default) == [*range(10 - 3), *range(100, 112 - 3)]  # 6 - 2 - 2 + 1 = 3 steps left out per episode
    last = to_end[9]  # current step 9, the first episode's last
    hold = [0, 0] if mode == "delta" else [9, 18]
    np.testing.assert_array_equal(last["action"]["arm0"].numpy(), [[8, 16], [9, 18], hold, hold, hold, hold])


def test_bad_window_arguments(store):
    with pytest.raises(ValueError, match="n_obs_steps"):
        SequenceDataset(store, horizon=4, n_obs_steps=3, n_action_steps=3)
    with pytest.raises(ValueError, match="agents"):
        SequenceDataset(store, horizon=4, n_obs_steps=2, n_action_steps=2, agents=["arm7"])


def test_truncated_store_fails_clearly(store):
    zarr.open_group(str(store), mode="a")["data/con/state"].resize((6, 3))
    with pytest.raises(ValueError, match="truncated"):
        ReplayBuffer.open(store)


def test_hand_edited_stores_fail_clearly(store, tmp_path):
    g = zarr.open_group(str(store), mode="a")
    g["meta/episode_ends"][:] = [5, 4]
    with pytest.raises(ValueError, match="increasing"):
        ReplayBuffer.open(store)
    g["meta/episode_ends"][:] = [5, 8]
    g.create_array("data/arm0/extra", shape=(8,), dtype="f4")
    with pytest.raises(ValueError, match="not in the schema"):
        ReplayBuffer.open(store)
    with pytest.raises(ValueError, match="no replay buffer"):
        ReplayBuffer.open(tmp_path / "missing.zarr")
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w")
    with pytest.raises(ValueError, match="not a sheafpolicy replay buffer"):
        ReplayBuffer.open(tmp_path / "plain.zarr")


def test_interrupted_append_keeps_complete_episodes(store):
    g = zarr.open_group(str(store), mode="a")
    for k, v in _episode(4, 200).items():  # data written, episode end never committed
        g[f"data/{k}"].append(v)
    buf = ReplayBuffer.open(store, mode="a")
    assert buf.n_episodes == 2 and buf.n_steps == 8
    buf.append_episode(_episode(2, 300))  # trims the unfinished one first
    buf = ReplayBuffer.open(store)
    np.testing.assert_array_equal(buf.episode_ends, [5, 8, 10])
    np.testing.assert_array_equal(buf.episode(2)["con/state"][:, 0], [300, 301])


def test_collect_writes_the_layout_and_resumes(tmp_path):
    out = tmp_path / "p.zarr"
    buf = collect("pusht2", 2, out, progress=False, options={"friction": "asymmetric"})
    assert buf.n_episodes == 2
    attrs = buf.attrs
    assert attrs["options"]["friction"] == "asymmetric" and attrs["edges"] == [[0, 1]]
    assert set(buf.keys) == {"arm0/ego/eef", "arm1/ego/eef", "con/state", "arm0/action", "arm1/action"}
    assert attrs["expert"]["attempts"] >= 2 and attrs["obs_shapes"]["arm0"]["con/state"] == [12]
    first = buf.episode(0)
    buf = collect("pusht2", 3, out, resume=True, progress=False)
    assert buf.n_episodes == 3 and len(buf.attrs["episode_seeds"]) == 3
    np.testing.assert_array_equal(buf.episode(0)["con/state"], first["con/state"])
    with pytest.raises(ValueError, match="other options"):
        collect("pusht2", 4, out, resume=True, progress=False, options={"friction": "symmetric"})
    with pytest.raises(ValueError, match="exists"):
        collect("pusht2", 1, out, progress=False)
    ds = SequenceDataset(out, horizon=16, n_obs_steps=2, n_action_steps=8)
    assert set(ds[0]["obs"]["arm1"]) == {"ego/eef", "con/state"}


def test_collect_cli(tmp_path, capsys):
    assert main(["--task", "pusht2", "--episodes", "1", "--out", str(tmp_path / "c.zarr"), "--quiet",
                 "--max-steps", "100"]) == 0
    assert "1 episodes" in capsys.readouterr().out
    assert main(["--task", "pusht2", "--episodes", "1", "--out", str(tmp_path / "d.zarr"), "--quiet",
                 "--bogus", "1"]) == 2
    assert parse_task_options(["--n-arms", "4", "--friction", "asymmetric", "--x", "0.5"]) == {
        "n_arms": 4, "friction": "asymmetric", "x": 0.5}


@pytest.mark.parametrize("task,options,action_dim", [("pour2", {"n_beans": 6}, 4), ("transport_n", {"n_arms": 3}, 3)])
def test_collect_each_task(tmp_path, task, options, action_dim):
    buf = collect(task, 1, tmp_path / f"{task}.zarr", progress=False, options=options, keep_failures=True)
    agents = buf.attrs["agents"]
    assert buf.n_episodes == 1 and agents == [f"arm{i}" for i in range(len(agents))]
    assert all(buf.array(f"{a}/action").shape[1] == action_dim for a in agents)
    ds = SequenceDataset(tmp_path / f"{task}.zarr", horizon=8, n_obs_steps=2, n_action_steps=4)
    assert ds[0]["action"][agents[-1]].shape == (8, action_dim)


def test_collect_with_workers_matches_one_process(tmp_path):
    one = collect("pusht2", 3, tmp_path / "one.zarr", progress=False)
    two = collect("pusht2", 3, tmp_path / "two.zarr", workers=2, progress=False)
    np.testing.assert_array_equal(one.episode_ends, two.episode_ends)
    for key in one.keys:
        np.testing.assert_array_equal(one.array(key), two.array(key))


def test_collect_workers_take_the_default_sigterm(tmp_path, monkeypatch):
    """``Pool.terminate()`` ends the workers with SIGTERM. Forked workers inherited their parent's
    handler (``ray.init`` leaves one), and in ``make test`` once a worker outlived ``terminate()``
    blocked on the pool's queue lock, hanging ``collect``; workers must run with SIGTERM's default."""
    import sheafpolicy.data.collect as collect_module

    original = collect_module.run_episode

    def recording_run_episode(*args):
        (tmp_path / f"worker_{os.getpid()}").write_text(str(signal.getsignal(signal.SIGTERM) == signal.SIG_DFL))
        return original(*args)

    monkeypatch.setattr(collect_module, "run_episode", recording_run_episode)
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: None)
    try:
        collect("pusht2", 2, tmp_path / "d.zarr", workers=2, progress=False, keep_failures=True,
                options={"max_steps": 12})
    finally:
        signal.signal(signal.SIGTERM, previous)
    reports = [f.read_text() for f in tmp_path.glob("worker_*")]
    assert reports and set(reports) == {"True"}, reports


# ---------------------------------------------------------------- nothing lost, nothing duplicated


SHORT = {"max_steps": 12}  # pusht2 episodes of 12 steps: every attempt stored with keep_failures


def test_a_kill_between_append_and_bookkeeping_does_not_duplicate_an_episode(tmp_path, monkeypatch):
    reference = collect("pusht2", 3, tmp_path / "ref.zarr", progress=False, keep_failures=True, options=SHORT)
    calls, update = [], ReplayBuffer.update_attrs

    def killed_on_the_second_bookkeeping(self, **attrs):
        calls.append(1)
        if len(calls) == 2:  # episode 1 is appended, its seed not yet recorded
            raise KeyboardInterrupt
        update(self, **attrs)

    monkeypatch.setattr(ReplayBuffer, "update_attrs", killed_on_the_second_bookkeeping)
    with pytest.raises(KeyboardInterrupt):
        collect("pusht2", 3, tmp_path / "s.zarr", progress=False, keep_failures=True, options=SHORT)
    monkeypatch.setattr(ReplayBuffer, "update_attrs", update)
    assert ReplayBuffer.open(tmp_path / "s.zarr").n_episodes == 2 and len(ReplayBuffer.open(tmp_path / "s.zarr").attrs["episode_seeds"]) == 1
    with pytest.warns(UserWarning, match="appended without their bookkeeping"):
        buf = collect("pusht2", 3, tmp_path / "s.zarr", resume=True, progress=False)
    assert buf.attrs["episode_seeds"] == [0, 1, 2] and buf.n_episodes == 3
    assert buf.attrs["expert"] == reference.attrs["expert"]
    np.testing.assert_array_equal(buf.episode_ends, reference.episode_ends)
    for key in buf.keys:
        np.testing.assert_array_equal(buf.array(key), reference.array(key))


def test_resume_refuses_another_seed_or_keep_failures(tmp_path, capsys):
    out = tmp_path / "s.zarr"
    collect("pusht2", 1, out, seed=5, progress=False, keep_failures=True, options=SHORT)
    with pytest.raises(ValueError, match="collected with --seed 5, not 0"):
        collect("pusht2", 2, out, seed=0, resume=True, progress=False)
    with pytest.raises(ValueError, match="collected with --keep-failures"):
        collect("pusht2", 2, out, resume=True, keep_failures=False, progress=False)
    assert main(["--task", "pusht2", "--episodes", "2", "--out", str(out), "--resume", "--seed", "3", "--quiet"]) == 2
    assert "--seed 5, not 3" in capsys.readouterr().err
    buf = collect("pusht2", 2, out, resume=True, progress=False)  # the store's own seed and setting
    assert buf.attrs["episode_seeds"] == [5, 6]


def test_action_noise_moves_the_states_but_stores_the_experts_actions(tmp_path, monkeypatch):
    """DART: the env executes perturbed actions, the store keeps what the expert chose in each state."""
    from sheafpolicy.envs.base import MultiArmEnv

    clean = collect("pusht2", 1, tmp_path / "clean.zarr", progress=False, keep_failures=True, options=SHORT)
    executed = []
    perturb = MultiArmEnv.perturb_action
    monkeypatch.setattr(MultiArmEnv, "perturb_action", lambda self, agent, a, std, rng: executed.append(
        (agent, np.asarray(a).copy())) or perturb(self, agent, a, std, rng))
    noisy = collect("pusht2", 1, tmp_path / "noisy.zarr", progress=False, keep_failures=True, options=SHORT,
                    action_noise=0.5)
    assert noisy.attrs["action_noise"] == 0.5 and clean.attrs["action_noise"] == 0.0
    np.testing.assert_array_equal(noisy.array("arm0/action"), np.stack([a for g, a in executed if g == "arm0"]))
    assert not np.allclose(noisy.array("con/state")[1:], clean.array("con/state")[1:])
    again = collect("pusht2", 1, tmp_path / "again.zarr", progress=False, keep_failures=True, options=SHORT,
                    action_noise=0.5)
    np.testing.assert_array_equal(again.array("con/state"), noisy.array("con/state"))  # the noise follows the seed
    with pytest.raises(ValueError, match="collected with --action-noise 0.5, not 0.2"):
        collect("pusht2", 2, tmp_path / "noisy.zarr", resume=True, progress=False, action_noise=0.2)
    with pytest.raises(ValueError, match="--action-noise must be"):
        collect("pusht2", 1, tmp_path / "bad.zarr", progress=False, action_noise=float("nan"))


def test_a_store_being_written_is_locked(tmp_path, capsys):
    from sheafpolicy.data.lock import LockedError, exclusive_lock, store_lock_file

    out = tmp_path / "s.zarr"
    with exclusive_lock(store_lock_file(out), "another collect"):
        with pytest.raises(LockedError, match="in use by another process"):
            collect("pusht2", 1, out, progress=False, options=SHORT)
        assert main(["--task", "pusht2", "--episodes", "1", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "in use by another process" in err and err.count("\n") == 1
    assert not out.exists()


def test_unwritable_output_is_one_line_rc_2(capsys):
    unwritable = Path("/sys/sheafpolicy-test/s.zarr")  # not even root may create files in sysfs
    if not Path("/sys/kernel").is_dir():
        pytest.skip("no sysfs here")
    assert main(["--task", "pusht2", "--episodes", "1", "--out", str(unwritable), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sheafpolicy collect: error: Operation not permitted: /sys/sheafpolicy-test") and err.count("\n") == 1


def test_a_chunk_with_flipped_bytes_is_a_clear_error(store):
    chunk = next(p for p in (store / "data" / "con" / "state" / "c").rglob("*") if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    buf = ReplayBuffer.open(store)  # the structure is intact
    with pytest.raises(ValueError, match=r"data/con/state is corrupted .*checksum"):
        ReplayBuffer.open(store, verify=True)
    with pytest.raises(ValueError, match="data/con/state is corrupted"):
        buf.episode(0)
    with pytest.raises(ValueError, match="data/con/state is corrupted"):
        SequenceDataset(store, horizon=4, n_obs_steps=2, n_action_steps=2)


def test_the_fingerprint_changes_with_the_episodes(store):
    buf = ReplayBuffer.open(store, mode="a")
    first = buf.fingerprint()
    assert ReplayBuffer.open(store).fingerprint() == first and first["episodes"] == 2
    buf.append_episode(_episode(2, 7))
    assert buf.fingerprint()["episodes"] == 3 and buf.fingerprint()["episode_ends_sha256"] != first["episode_ends_sha256"]
    buf.update_attrs(task="other")
    assert buf.fingerprint()["attrs_sha256"] != first["attrs_sha256"]
