"""Trainer, checkpoints, configs and the sampler (CPU, the real policy at a toy size, seconds)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from torch import nn

from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.train import CheckpointError, TrainConfig, Trainer, load_checkpoint, load_config, save_checkpoint
from sheafpolicy.train.checkpoint import latest_checkpoint, list_checkpoints
from sheafpolicy.train.metrics import read_metrics
from sheafpolicy.train.sampler import StepBatchSampler
from sheafpolicy.train.state import capture_rng_state, optimizer_from_payload, optimizer_to_payload, restore_rng_state
from sheafpolicy.train.trainer import TRAIN_TIME

from sheafpolicy.envs import make

AGENTS = ("arm0", "arm1")
_PUSHT2 = make("pusht2").observation_space("arm0")
# pusht2's sizes, so test_eval can roll checkpoints out
N_OBS, HORIZON, ACT = 2, 4, 2
EGO, CON = _PUSHT2["ego/eef"].shape[0], _PUSHT2["con/state"].shape[0]


class SyntheticSequences(torch.utils.data.Dataset):
    """Items in the batch layout of docs/architecture.md (no batch dim), fixed by a seed."""

    def __init__(self, n: int = 24, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.items = [
            {
                "obs": {a: {"ego/eef": torch.randn(N_OBS, EGO, generator=g), "con/state": torch.randn(N_OBS, CON, generator=g)} for a in AGENTS},
                "action": {a: torch.randn(HORIZON, ACT, generator=g) for a in AGENTS},
            }
            for _ in range(n)
        ]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int):
        return self.items[i]


def tiny_policy(method: str = "latenttom") -> LatentToMPolicy:
    """The real policy at a toy size (its compute_loss draws noise and timesteps from the RNG)."""
    config = PolicyConfig(
        method=method, agents=list(AGENTS), edges=[[0, 1]],
        obs_shapes={a: {"ego/eef": (EGO,), "con/state": (CON,)} for a in AGENTS},
        action_dims={a: ACT for a in AGENTS}, horizon=HORIZON, n_obs_steps=N_OBS, n_action_steps=2,
        ego_dim=4, con_dim=4, encoder_hidden=(8,), down_dims=(8, 16), diffusion_step_embed_dim=8,
        tom_hidden=(8,), confidence_hidden=8, num_inference_steps=2,
    )
    policy = LatentToMPolicy(config)
    data = SyntheticSequences()
    policy.fit_normalizer({
        "obs": {a: {k: torch.cat([it["obs"][a][k] for it in data.items]) for k in ("ego/eef", "con/state")} for a in AGENTS},
        "action": {a: torch.cat([it["action"][a] for it in data.items]) for a in AGENTS},
    })
    return policy


def tiny_config(**changes) -> TrainConfig:
    base = dict(steps=8, batch_size=5, warmup_steps=2, log_every=1, checkpoint_every=3, progress=False, ema=True, lr=1e-2)
    return TrainConfig(**{**base, **changes})


def train(run_dir: Path, config: TrainConfig, resume: bool = False, stop_at: int | None = None) -> list[float]:
    torch.manual_seed(123)  # the model's initial weights; a resumed run overwrites them
    return Trainer(config, tiny_policy(), SyntheticSequences(), run_dir).fit(resume=resume, stop_at=stop_at)


# ---------------------------------------------------------------- resume


def test_resumed_run_gives_bit_identical_losses(tmp_path):
    config = tiny_config()
    full = train(tmp_path / "full", config)
    first = train(tmp_path / "split", config, stop_at=5)
    second = train(tmp_path / "split", config, resume=True)
    assert len(full) == 8 and len(first) == 5 and len(second) == 3
    assert first + second == full  # float equality: bit-exact
    rows_full = read_metrics(tmp_path / "full" / "metrics.csv")
    rows_split = read_metrics(tmp_path / "split" / "metrics.csv")
    assert [r["loss"] for r in rows_split] == [r["loss"] for r in rows_full]
    a, _ = load_checkpoint(latest_checkpoint(tmp_path / "full"))
    b, _ = load_checkpoint(latest_checkpoint(tmp_path / "split"))
    for group in ("model", "ema", "optimizer"):
        assert a[group].keys() == b[group].keys()
        for name, tensor in a[group].items():
            assert torch.equal(tensor, b[group][name]), (group, name)
    assert any(not torch.equal(a["ema"]["model." + k], v) for k, v in a["model"].items() if v.is_floating_point())


def test_resume_from_a_mid_interval_stop_replays_from_the_last_checkpoint(tmp_path):
    config = tiny_config(checkpoint_every=4)
    full = train(tmp_path / "full", config)
    train(tmp_path / "split", config, stop_at=6)  # checkpoints at 4 and 6 (the stop)
    # simulate a crash after step 4: remove the checkpoint written at the stop
    shutil.rmtree(tmp_path / "split" / "checkpoints" / "step_00000006")
    resumed = train(tmp_path / "split", config, resume=True)
    assert resumed == full[4:]
    assert [r["step"] for r in read_metrics(tmp_path / "split" / "metrics.csv")] == list(range(1, 9))


def test_training_seconds_add_up_over_a_resume_and_are_unknown_where_the_run_did_not_record_them(tmp_path):
    def fit(run_dir, resume=False, stop_at=None):
        torch.manual_seed(123)
        trainer = Trainer(tiny_config(), tiny_policy(), SyntheticSequences(), run_dir)
        trainer.fit(resume=resume, stop_at=stop_at)
        return trainer.train_seconds

    def recorded(run_dir):
        return json.loads((run_dir / TRAIN_TIME).read_text())

    first = fit(tmp_path / "split", stop_at=5)
    assert first > 0 and recorded(tmp_path / "split") == {"step": 5, "seconds": first}
    total = fit(tmp_path / "split", resume=True)
    assert total > first and recorded(tmp_path / "split") == {"step": 8, "seconds": total}  # the resumed part adds

    fit(tmp_path / "old", stop_at=5)
    (tmp_path / "old" / TRAIN_TIME).unlink()  # a run trained before the trainer kept its seconds
    assert fit(tmp_path / "old", resume=True) is None
    fit(tmp_path / "lost", stop_at=6)  # checkpoints at 3 and 6; the time recorded at 6
    shutil.rmtree(tmp_path / "lost" / "checkpoints" / "step_00000006")  # lost: the run resumes from 3
    assert fit(tmp_path / "lost", resume=True) is None


def test_keep_every_keeps_the_multiples_beside_the_newest_and_may_change_on_resume(tmp_path):
    def steps(run_dir):
        return [step for step, _ in list_checkpoints(run_dir)]

    train(tmp_path / "plain", tiny_config(checkpoint_every=2, keep_checkpoints=1))
    assert steps(tmp_path / "plain") == [8]
    train(tmp_path / "curve", tiny_config(checkpoint_every=2, keep_checkpoints=1, keep_every=4), stop_at=6)
    assert steps(tmp_path / "curve") == [4, 6]
    # a resumed run may change it (it changes no number); the rule then applies to every older checkpoint
    train(tmp_path / "curve", tiny_config(checkpoint_every=2, keep_checkpoints=1, keep_every=3), resume=True)
    assert steps(tmp_path / "curve") == [6, 8]
    with pytest.raises(ValueError, match="keep_every must be >= 0"):
        tiny_config(keep_every=-1)


def test_fresh_run_refuses_a_directory_with_checkpoints(tmp_path):
    config = tiny_config(steps=3)
    train(tmp_path, config)
    with pytest.raises(FileExistsError, match="resume"):
        train(tmp_path, config)


def test_resume_with_a_different_config_is_an_error(tmp_path):
    train(tmp_path, tiny_config(steps=3))
    with pytest.raises(ValueError, match="lr"):
        train(tmp_path, tiny_config(steps=3, lr=0.5), resume=True)


def test_loss_goes_down_and_lr_follows_warmup(tmp_path):
    config = tiny_config(steps=30, warmup_steps=5, checkpoint_every=30, lr=3e-2)
    losses = train(tmp_path, config)
    assert sum(losses[-8:]) < sum(losses[:8])
    lrs = [r["lr"] for r in read_metrics(tmp_path / "metrics.csv")]
    assert lrs[0] == 0.0 and lrs[5] == pytest.approx(3e-2) and lrs[-1] < 1e-3
    saved = json.loads((tmp_path / "config.json").read_text())
    assert TrainConfig.from_dict(saved) == config.replace(device="cpu")  # the device "auto" resolved to


def test_periodic_evaluation_sees_the_ema_weights_and_leaves_training_unchanged(tmp_path):
    config = tiny_config(eval_every=3)  # steps=8: evaluations after steps 3, 6 and 8
    calls = []

    def on_evaluate(step, policy):
        calls.append((step, policy, policy.training))
        torch.randn(100)  # draws from the global RNG; the trainer must restore it
        return {"success": step / 10, "pos_err": 1.0}

    torch.manual_seed(123)
    trainer = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path / "eval", on_evaluate=on_evaluate)
    losses = trainer.fit()
    assert [c[0] for c in calls] == [3, 6, 8]
    assert all(c[1] is trainer.ema.model for c in calls) and trainer.policy.training
    rows = read_metrics(tmp_path / "eval" / "eval_metrics.csv")
    assert [(r["step"], r["eval/success"], r["eval/pos_err"]) for r in rows] == [(3, 0.3, 1.0), (6, 0.6, 1.0), (8, 0.8, 1.0)]
    assert losses == train(tmp_path / "plain", tiny_config())  # eval_every may change on --resume: same numbers


def test_gradient_clipping_bounds_the_update(tmp_path):
    config = tiny_config(steps=1, warmup_steps=0, grad_clip=1e-3)
    trainer = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path)
    trainer.fit()
    assert read_metrics(tmp_path / "metrics.csv")[0]["grad_norm"] > 1e-3  # the norm before clipping
    for p in trainer.policy.parameters():
        assert p.grad is None or p.grad.norm() <= 1e-3 + 1e-9


# ---------------------------------------------------------------- checkpoints


def _checkpoint(tmp_path) -> Path:
    return save_checkpoint(
        tmp_path / "ckpt", {"model": {"w": torch.arange(1000, dtype=torch.float32)}}, {"step": 3, "note": "x"}
    )


def test_checkpoint_round_trip(tmp_path):
    tensors, state = load_checkpoint(_checkpoint(tmp_path))
    assert torch.equal(tensors["model"]["w"], torch.arange(1000, dtype=torch.float32))
    assert state == {"step": 3, "note": "x"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp leftovers


def test_truncated_checkpoint_is_a_clear_error(tmp_path):
    path = _checkpoint(tmp_path)
    data = (path / "model.safetensors").read_bytes()
    (path / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(path)


def test_corrupted_checkpoint_is_a_clear_error(tmp_path):
    path = _checkpoint(tmp_path)
    data = bytearray((path / "model.safetensors").read_bytes())
    data[-5] ^= 0xFF
    (path / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(path)


def test_checkpoint_without_manifest_is_incomplete(tmp_path):
    path = _checkpoint(tmp_path)
    (path / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="incomplete"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nothing")


def test_optimizer_and_rng_payloads_round_trip():
    model = nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.99))
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    tensors, meta = optimizer_to_payload(opt.state_dict())
    restored = optimizer_from_payload(tensors, json.loads(json.dumps(meta)))
    fresh = torch.optim.AdamW(model.parameters(), lr=1e-3)
    fresh.load_state_dict(restored)
    for key, value in opt.state_dict()["state"][0].items():
        assert torch.equal(value, fresh.state_dict()["state"][0][key])
    assert fresh.param_groups[0]["betas"] == (0.9, 0.99)
    state = json.loads(json.dumps(capture_rng_state()))
    expected = (torch.rand(3), __import__("numpy").random.rand(), __import__("random").random())
    restore_rng_state(state)
    assert torch.equal(torch.rand(3), expected[0])
    assert __import__("numpy").random.rand() == expected[1]
    assert __import__("random").random() == expected[2]


# ---------------------------------------------------------------- sampler


def test_sampler_is_a_function_of_seed_and_step():
    full = list(StepBatchSampler(10, 4, seed=1, total_steps=6))
    assert list(StepBatchSampler(10, 4, seed=1, total_steps=6, start_step=3)) == full[3:]
    stream = sum(full, [])
    assert sorted(stream[:10]) == list(range(10)) and sorted(stream[10:20]) == list(range(10))
    assert stream[:10] != stream[10:20]  # a new permutation each epoch
    assert sum(StepBatchSampler(10, 4, seed=2, total_steps=6), []) != stream


# ---------------------------------------------------------------- configs


def test_config_from_yaml_toml_and_overrides(tmp_path):
    (tmp_path / "c.yaml").write_text("steps: 7\nlr: 0.001\nbetas: [0.9, 0.99]\npolicy: {horizon: 8}\n")
    (tmp_path / "c.toml").write_text("steps = 7\nlr = 1e-3\nbetas = [0.9, 0.99]\n[policy]\nhorizon = 8\n")
    for name in ("c.yaml", "c.toml"):
        config = load_config(tmp_path / name, ["batch_size=3", "grad_clip=none", "policy.n_obs_steps=2", "method=nddp"])
        assert config.steps == 7 and config.lr == 1e-3 and config.betas == (0.9, 0.99)
        assert config.batch_size == 3 and config.grad_clip is None and config.method == "nddp"
        assert config.policy == {"horizon": 8, "n_obs_steps": 2}  # checked against PolicyConfig
    assert load_config(None, ["lr=3e-4", "betas=0.5,0.6", "ema=false"]).betas == (0.5, 0.6)


@pytest.mark.parametrize(
    "overrides, error, match",
    [
        (["stpes=3"], ValueError, "unknown key 'stpes'"),
        (["steps=three"], TypeError, "steps: expected an int"),
        (["lr=fast"], TypeError, "lr: expected a float"),
        (["ema=maybe"], TypeError, "ema: expected a bool"),
        (["method=magic"], ValueError, "method must be one of"),
        (["betas=0.9"], TypeError, "betas: expected 2"),
        (["steps=0"], ValueError, "steps must be >= 1"),
        (["steps"], ValueError, "key=value"),
    ],
)
def test_bad_overrides_are_clear_errors(overrides, error, match):
    with pytest.raises(error, match=match):
        load_config(None, overrides)


def test_bad_config_file_values_are_clear_errors(tmp_path):
    (tmp_path / "a.yaml").write_text("steps: 2.5\n")
    with pytest.raises(TypeError, match="config.steps: expected an int"):
        load_config(tmp_path / "a.yaml")
    (tmp_path / "b.yaml").write_text("bogus: 1\n")
    with pytest.raises(ValueError, match="unknown key 'bogus'"):
        load_config(tmp_path / "b.yaml")
    (tmp_path / "c.txt").write_text("steps: 1\n")
    with pytest.raises(ValueError, match="unknown format"):
        load_config(tmp_path / "c.txt")
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.yaml")


def test_policy_section_is_checked_against_the_policy_config():
    from dataclasses import dataclass

    @dataclass
    class FakePolicyConfig:
        horizon: int = 16
        down_dims: tuple[int, ...] = (64, 128)

    config = load_config(None, ["policy.horizon=8", "policy.down_dims=32,64,128"], policy_config_cls=FakePolicyConfig)
    assert config.policy == {"horizon": 8, "down_dims": (32, 64, 128)}
    with pytest.raises(ValueError, match="unknown key 'horizn'"):
        load_config(None, ["policy.horizn=8"], policy_config_cls=FakePolicyConfig)
    with pytest.raises(TypeError, match="horizon: expected an int"):
        load_config(None, ["policy.horizon=long"], policy_config_cls=FakePolicyConfig)


# ---------------------------------------------------------------- policy <-> run


class SyntheticDataset(SyntheticSequences):
    """Adds the data layer's ``meta()`` and ``normalizer_data()`` to the synthetic items."""

    def meta(self):
        return {"task": "pusht2", "options": {"max_steps": 10}, "agents": list(AGENTS),
                "obs_shapes": {a: {"ego/eef": [EGO], "con/state": [CON]} for a in AGENTS},
                "action_dims": {a: ACT for a in AGENTS}}

    def normalizer_data(self):
        return {
            "obs": {a: {k: torch.cat([it["obs"][a][k] for it in self.items]) for k in ("ego/eef", "con/state")} for a in AGENTS},
            "action": {a: torch.cat([it["action"][a] for it in self.items]) for a in AGENTS},
        }


TOY_POLICY = dict(horizon=HORIZON, n_action_steps=2, ego_dim=4, con_dim=4, encoder_hidden=(8,), down_dims=(8, 16),
                  diffusion_step_embed_dim=8, tom_hidden=(8,), confidence_hidden=8, num_inference_steps=2)


def train_toy_run(run_dir: Path, method: str, steps: int = 3, **changes) -> Trainer:
    """A run directory as `sheafpolicy train` leaves it, trained on synthetic pusht2-shaped data
    (``changes["policy"]``: policy options over ``TOY_POLICY``)."""
    from sheafpolicy.train.build import build_policy

    dataset = SyntheticDataset()
    config = tiny_config(steps=steps, method=method, policy={**TOY_POLICY, **changes.pop("policy", {})}, **changes)
    policy = build_policy(config, dataset.meta())
    policy.fit_normalizer(dataset.normalizer_data())
    extra = {"policy_config": policy.cfg.to_dict(), "dataset_meta": dataset.meta()}
    trainer = Trainer(config, policy, dataset, run_dir, extra_state=extra)
    trainer.fit()
    return trainer


def test_built_policy_round_trips_through_a_checkpoint(tmp_path):
    from sheafpolicy.train.build import build_policy, load_policy

    trainer = train_toy_run(tmp_path, "latenttom_sl")
    dataset, config = trainer.dataset, trainer.config
    assert trainer.policy.cfg.edges == [[0, 1]] and trainer.policy.cfg.method == "latenttom_sl"
    obs = {a: {k: v[None] for k, v in dataset[0]["obs"][a].items()} for a in AGENTS}
    for use_ema, reference in ((True, trainer.ema.model), (False, trainer.policy)):
        loaded, state = load_policy(tmp_path, use_ema=use_ema)
        assert state["step"] == 3
        torch.manual_seed(0)
        expected = reference.eval().predict_action(obs)
        torch.manual_seed(0)
        got = loaded.predict_action(obs)
        for a in AGENTS:
            assert torch.equal(got[a], expected[a])
    with pytest.raises(ValueError, match="policy.agents is set by the dataset"):
        build_policy(config.replace(policy={"agents": ["x"]}), dataset.meta())


# ---------------------------------------------------------------- nothing lost: one writer per run directory


def test_a_second_training_into_a_locked_run_directory_is_refused_at_once(tmp_path):
    from sheafpolicy.data.lock import RUN_LOCK, LockedError, exclusive_lock

    train(tmp_path / "run", tiny_config(steps=3))
    before = (tmp_path / "run" / "metrics.csv").read_text()
    with exclusive_lock(tmp_path / "run" / RUN_LOCK, "the first run"):  # as a running `sheafpolicy train` holds it
        with pytest.raises(LockedError, match="in use by another process"):
            train(tmp_path / "run", tiny_config(steps=3, lr=3e-4, seed=5), resume=True)
    assert (tmp_path / "run" / "metrics.csv").read_text() == before


def test_a_fresh_run_refuses_a_directory_holding_a_run_without_checkpoints(tmp_path):
    first = train(tmp_path, tiny_config(steps=3, checkpoint_every=10))
    shutil.rmtree(tmp_path / "checkpoints")  # as if killed before its first checkpoint
    metrics = (tmp_path / "metrics.csv").read_text()
    with pytest.raises(FileExistsError, match=r"already holds a run \(config.json, metrics.csv"):
        train(tmp_path, tiny_config(steps=3, lr=3e-4, seed=5))
    assert (tmp_path / "metrics.csv").read_text() == metrics  # nothing deleted
    with pytest.raises(ValueError, match="lr"):  # --resume of another config
        train(tmp_path, tiny_config(steps=3, lr=3e-4), resume=True)
    assert train(tmp_path, tiny_config(steps=3, checkpoint_every=10), resume=True) == first  # starts over


@pytest.mark.parametrize("signum", ["SIGTERM", "SIGINT"])
def test_a_signal_writes_a_checkpoint_and_the_run_resumes_bit_identically(tmp_path, signum):
    import os
    import signal

    from sheafpolicy.train.trainer import TrainingInterrupted

    signum = getattr(signal, signum)
    previous = signal.getsignal(signum)

    config = tiny_config(steps=4, checkpoint_every=100)  # the only checkpoints: the end and the interruption
    torch.manual_seed(123)
    policy, calls = tiny_policy(), []
    compute_loss = policy.compute_loss

    def signalled_at_step_2(batch):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signum)  # arrives mid-step: the step finishes first
        return compute_loss(batch)

    policy.compute_loss = signalled_at_step_2
    with pytest.raises(TrainingInterrupted, match=f"{signal.Signals(signum).name} at step 2") as caught:
        Trainer(config, policy, SyntheticSequences(), tmp_path / "split").fit()
    assert caught.value.checkpoint.name == "step_00000002" and caught.value.signum == signum
    assert signal.getsignal(signum) is previous  # the handler is gone again
    with pytest.raises(FileExistsError):
        train(tmp_path / "split", config)
    if signum == signal.SIGTERM:  # (one signal is enough to compare with an uninterrupted run)
        assert train(tmp_path / "split", config, resume=True) == train(tmp_path / "full", config)[2:]


def test_a_non_finite_loss_names_the_step_and_term_and_keeps_the_last_good_checkpoint(tmp_path):
    class NanAtStep4(nn.Module):
        def __init__(self, policy):
            super().__init__()
            self.policy, self.calls = policy, 0

        def compute_loss(self, batch):
            self.calls += 1
            out = self.policy.compute_loss(batch)
            if self.calls == 4:
                out = {**out, "nc": out["nc"] * float("nan")}
                out["loss"] = out["loss"] + out["nc"]
            return out

    torch.manual_seed(123)
    trainer = Trainer(tiny_config(checkpoint_every=3), NanAtStep4(tiny_policy()), SyntheticSequences(), tmp_path)
    with pytest.raises(FloatingPointError, match=r"at step 4 \(non-finite terms: nc=nan\).*step_00000003"):
        trainer.fit()
    tensors, state = load_checkpoint(latest_checkpoint(tmp_path))
    assert state["step"] == 3 and all(torch.isfinite(t).all() for g in tensors.values() for t in g.values() if t.is_floating_point())


def test_resume_refuses_another_dataset(tmp_path):
    fingerprint = {"episodes": 4, "steps": 40, "episode_ends_sha256": "a" * 64, "attrs_sha256": "b" * 64}
    config = tiny_config(steps=4, checkpoint_every=2)

    def run(print_, stop_at=None, resume=False):
        torch.manual_seed(123)
        trainer = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path, extra_state={"dataset_fingerprint": print_})
        return trainer.fit(resume=resume, stop_at=stop_at)

    run(fingerprint, stop_at=2)
    with pytest.raises(ValueError, match=r"the dataset differs .*episodes 4 -> 5"):
        run({**fingerprint, "episodes": 5, "steps": 50}, resume=True)
    assert len(run(fingerprint, resume=True)) == 2


def test_checkpoint_files_follow_the_umask(tmp_path):
    import os
    import stat

    from sheafpolicy.train.checkpoint import atomic_write_text

    old = os.umask(0o022)
    try:
        path = _checkpoint(tmp_path)
        modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in [path, *path.iterdir()]}
        atomic_write_text(tmp_path / "eval" / "summary.json", "{}")  # config.json, eval outputs, results tables
        assert stat.S_IMODE((tmp_path / "eval" / "summary.json").stat().st_mode) == 0o644
        os.umask(0o077)
        private = save_checkpoint(tmp_path / "private", {"model": {"w": torch.zeros(1)}}, {"step": 1})
    finally:
        os.umask(old)
    assert modes == {"ckpt": 0o755, "model.safetensors": 0o644, "state.json": 0o644, "manifest.json": 0o644}
    assert stat.S_IMODE(private.stat().st_mode) == 0o700 and stat.S_IMODE((private / "state.json").stat().st_mode) == 0o600


@pytest.mark.parametrize(
    "manifest, match",
    [
        ({"format": 1, "files": []}, "malformed manifest.json"),
        ({"format": 1, "files": {"state.json": {"sha256": "x"}}}, "malformed manifest.json entry for state.json"),
        ({"format": 1, "files": {"../state.json": {"bytes": 1, "sha256": "x"}}}, "not a file name"),
        ({"files": {}}, "malformed manifest.json"),
        ([1, 2], "malformed manifest.json"),
    ],
)
def test_malformed_manifests_are_checkpoint_errors(tmp_path, manifest, match):
    path = _checkpoint(tmp_path)
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(path)


def test_a_checkpoint_without_the_trainers_state_is_a_checkpoint_error(tmp_path):
    from sheafpolicy.train.build import load_policy

    path = save_checkpoint(tmp_path / "run" / "checkpoints" / "step_00000001", {"model": {"w": torch.zeros(1)}}, {"step": 1})
    with pytest.raises(CheckpointError, match="lacks policy_config"):
        load_policy(tmp_path / "run")
    with pytest.raises(CheckpointError, match="lacks config, optimizer"):
        Trainer(tiny_config(), tiny_policy(), SyntheticSequences(), tmp_path / "run").load(path)


# ---------------------------------------------------------------- strict configs


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["ema_power=nan"], "ema_power must be a positive finite number"),
        (["ema_power=-1"], "ema_power must be a positive finite number"),
        (["weight_decay=nan"], "weight_decay must be a finite number"),
        (["grad_clip=inf"], "grad_clip must be a positive finite number"),
        (["lr=nan"], "lr must be a positive finite number"),
        (["policy=5"], "policy is a section"),
    ],
)
def test_non_finite_and_out_of_range_train_values_are_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        load_config(None, overrides)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("nc_weight", -1.0, "nc_weight must be a finite number >= 0"),
        ("entropy_weight", float("nan"), "entropy_weight must be a finite number >= 0"),
        ("tom_weight", float("inf"), "tom_weight must be a finite number >= 0"),
        ("sl_eta", float("nan"), "sl_eta must be a positive finite number"),
        ("ego_dim", -1, "ego_dim must be a positive int"),
        ("con_dim", {"arm0": 4, "arm1": 0}, r"con_dim\[arm1\] must be a positive int"),
        ("down_dims", (0, 0, 0), r"down_dims\[0\] must be a positive int"),
        ("down_dims", (), "down_dims needs at least one level"),
        ("down_dims", (8, 12), "divisible by n_groups"),
        ("kernel_size", 4, "kernel_size must be odd"),
        ("encoder_hidden", (8, -2), r"encoder_hidden\[1\] must be a positive int"),
        ("crop_fraction", float("nan"), "crop_fraction"),
    ],
)
def test_non_finite_and_out_of_range_policy_values_are_refused(field, value, match):
    fields = {**tiny_policy().cfg.to_dict(), field: value}
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**fields)


def test_an_unstable_sl_eta_is_refused_when_the_run_starts():
    from sheafpolicy.train.build import build_policy

    meta = SyntheticDataset().meta()  # two agents, identity maps: lambda_max = 2, stable for sl_eta < 1
    config = tiny_config(method="latenttom_sl", policy={**TOY_POLICY, "sl_eta": 1.0})
    with pytest.raises(ValueError, match=r"sl_eta=1 is unstable .* 2/lambda_max = 1 "):
        build_policy(config, meta)
    assert build_policy(config.replace(policy={**TOY_POLICY, "sl_eta": 0.9}), meta).cfg.sl_eta == 0.9
    auto = load_config(None, ["method=latenttom_sl", "policy.sl_eta=auto"])
    assert auto.policy["sl_eta"] == "auto"
    assert 0 < build_policy(config.replace(policy={**TOY_POLICY, "sl_eta": "auto"}), meta).consensus_eta() < 1.0


def test_yaml_duplicate_keys_are_refused_and_exponents_are_floats(tmp_path):
    (tmp_path / "dup.yaml").write_text("lr: 0.001\nsteps: 5\nlr: 0.1\n")
    with pytest.raises(ValueError, match=r"the key 'lr' appears twice \(again on line 3\)"):
        load_config(tmp_path / "dup.yaml")
    (tmp_path / "nested.yaml").write_text("policy:\n  horizon: 8\n  horizon: 16\n")
    with pytest.raises(ValueError, match="'horizon' appears twice"):
        load_config(tmp_path / "nested.yaml")
    (tmp_path / "dup.json").write_text('{"lr": 0.001, "lr": 0.1}')
    with pytest.raises(ValueError, match="'lr' appears twice"):
        load_config(tmp_path / "dup.json")
    (tmp_path / "exp.yaml").write_text("lr: 1e-4\nweight_decay: 1E-6\ngrad_clip: 2e+0\nsteps: 10\n")
    config = load_config(tmp_path / "exp.yaml")
    assert (config.lr, config.weight_decay, config.grad_clip, config.steps) == (1e-4, 1e-6, 2.0, 10)


def test_warmup_longer_than_the_run_and_batches_larger_than_the_data_warn(tmp_path):
    with pytest.warns(UserWarning, match=r"warmup_steps=500 >= steps=3: the learning rate never reaches"):
        train(tmp_path / "a", tiny_config(steps=3, warmup_steps=500), stop_at=1)
    with pytest.warns(UserWarning, match="batch_size=30 exceeds the dataset's 24 windows"):
        train(tmp_path / "b", tiny_config(steps=3, batch_size=30), stop_at=1)


def test_a_run_whose_config_json_predates_the_resolved_policy_section_still_resumes(tmp_path):
    from sheafpolicy.train.build import build_policy, resolve_config

    dataset = SyntheticDataset()
    config = tiny_config(steps=4, checkpoint_every=2, policy=TOY_POLICY)  # overrides only, as config.json held them

    def trainer(config):
        torch.manual_seed(0)
        policy = build_policy(config, dataset.meta())
        policy.fit_normalizer(dataset.normalizer_data())
        return Trainer(config, policy, dataset, tmp_path, extra_state={"policy_config": policy.cfg.to_dict()})

    trainer(config).fit(stop_at=2)
    resolved = resolve_config(config, dataset.meta())
    assert resolved.policy != config.policy and resolved.policy["sl_eta"] == 0.1
    assert len(trainer(resolved).fit(resume=True)) == 2  # the same network: it resumes
    with pytest.raises(ValueError, match=r"the config differs in policy: sl_eta 0.1 -> 0.05"):
        trainer(resolved.replace(policy={**resolved.policy, "sl_eta": 0.05})).load()
