"""Fault specs, fault injection and seeded rollouts (stand-in policy, the real pusht2 env)."""

from __future__ import annotations

import os
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from sheafpolicy.evaluate.faults import AgentFaults, FaultInjector, format_faults, parse_faults
from sheafpolicy.evaluate.report import format_table, summarize
from sheafpolicy.evaluate.rollout import run_episode

AGENTS = ["arm0", "arm1"]


# ---------------------------------------------------------------- spec parsing


def test_fault_spec_parses_every_kind():
    plan = parse_faults("arm0=freeze:5:10,noise:0.1; 1=delay:3,drop:0.25", AGENTS)
    assert plan["arm0"] == AgentFaults(freeze_start=5, freeze_length=10, noise=0.1)
    assert plan["arm1"] == AgentFaults(delay=3, drop=0.25)
    assert [plan["arm0"].frozen(t) for t in (4, 5, 14, 15)] == [False, True, True, False]
    assert parse_faults(format_faults(plan), AGENTS) == plan
    assert parse_faults(None, AGENTS) == {a: AgentFaults() for a in AGENTS}
    assert format_faults(parse_faults("", AGENTS)) == "none"
    assert set(parse_faults("all=noise:0.2", AGENTS).values()) == {AgentFaults(noise=0.2)}


@pytest.mark.parametrize(
    "spec, match",
    [
        ("arm0=melt:3", "unknown fault 'melt'"),
        ("arm7=delay:1", "unknown agent 'arm7'"),
        ("arm0=freeze:3", "freeze takes 2 argument"),
        ("arm0=freeze:a:3", "START must be an integer"),
        ("arm0=freeze:3:0", "LEN >= 1"),
        ("arm0=delay:-1", "K must be >= 0"),
        ("arm0=drop:1.5", r"P must lie in \[0, 1\]"),
        ("arm0=noise:nan", "SIGMA must be a finite"),
        ("arm0=delay:1,delay:2", "given twice"),
        ("arm0=delay:1;arm0=drop:0.1", "given twice"),
        ("delay:1", "not of the form"),
    ],
)
def test_bad_fault_specs_are_clear_errors(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_faults(spec, AGENTS)


# ---------------------------------------------------------------- injector semantics


def _obs(t: float) -> dict:
    return {a: {"ego/eef": np.full(2, t, np.float32), "con/state": np.full(3, t, np.float32)} for a in AGENTS}


def test_delay_noise_and_drop_take_effect():
    plan = parse_faults("arm0=delay:2;arm1=noise:0.5,drop:1", AGENTS)
    injector = FaultInjector(plan, np.random.default_rng(0))
    seen = [injector.observe(_obs(t)) for t in range(5)]
    assert [float(s["arm0"]["ego/eef"][0]) for s in seen] == [0, 0, 0, 1, 2]  # two steps late
    assert [float(s["arm0"]["con/state"][0]) for s in seen] == [0, 0, 0, 1, 2]
    for t, s in enumerate(seen):
        assert np.array_equal(s["arm1"]["ego/eef"], np.full(2, t))  # ego untouched
        assert not np.allclose(s["arm1"]["con/state"], t)  # consensus view noisy
    noise = np.concatenate([s["arm1"]["con/state"] - t for t, s in enumerate(seen)])
    assert 0.2 < noise.std() < 1.0
    assert not any(injector.deliver("arm1") for _ in range(20))  # drop:1 loses every message to arm1
    assert all(injector.deliver("arm0") for _ in range(20))


def test_noise_on_images_stays_uint8():
    injector = FaultInjector(parse_faults("arm0=noise:0.1", AGENTS), np.random.default_rng(0))
    image = np.full((4, 4, 3), 128, np.uint8)
    seen = injector.observe({a: {"ego/wrist_rgb": image, "con/camera_rgb": image} for a in AGENTS})
    assert seen["arm0"]["con/camera_rgb"].dtype == np.uint8
    assert not np.array_equal(seen["arm0"]["con/camera_rgb"], image)
    assert np.array_equal(seen["arm0"]["ego/wrist_rgb"], image)
    assert np.array_equal(seen["arm1"]["con/camera_rgb"], image)


# ---------------------------------------------------------------- rollouts in pusht2


class ConstantPolicy(torch.nn.Module):
    """Stand-in with the policy interface: pushes every arm along +x and records what it sees."""

    def __init__(self, n_obs_steps: int = 2, n_action_steps: int = 1):
        super().__init__()
        self.cfg = SimpleNamespace(n_obs_steps=n_obs_steps, n_action_steps=n_action_steps)
        self.seen: list[dict] = []

    def predict_action(self, obs):
        self.seen.append({a: {k: v.clone() for k, v in o.items()} for a, o in obs.items()})
        batch = next(iter(obs["arm0"].values())).shape[0]
        return {a: torch.tensor([1.0, 0.0]).repeat(batch, self.cfg.n_action_steps, 1) for a in obs}


@pytest.fixture(scope="module")
def env():
    from sheafpolicy.envs.pusht2 import PushT2Env

    env = PushT2Env(max_steps=12)
    yield env
    env.close()


def test_hold_action_follows_the_action_mode():
    from sheafpolicy.evaluate.rollout import hold_action

    space = SimpleNamespace(shape=(2,))
    delta = SimpleNamespace(name="toy", action_space=lambda agent: space)
    np.testing.assert_array_equal(hold_action(delta, "arm0"), [0, 0])  # displacements: zeros hold still
    absolute = SimpleNamespace(name="toy", action_mode="absolute", action_space=lambda agent: space)
    with pytest.raises(ValueError, match="needs env.hold_action"):
        hold_action(absolute, "arm0")
    absolute.hold_action = lambda agent: np.array([0.3, -0.1])
    np.testing.assert_allclose(hold_action(absolute, "arm0"), [0.3, -0.1])


def test_frozen_arm_does_not_move(env):
    policy = ConstantPolicy()
    row, _ = run_episode(env, policy, seed=3, n_obs_steps=2, n_action_steps=1, faults=parse_faults("arm0=freeze:0:8", AGENTS))
    eef = {a: np.stack([s[a]["ego/eef"][0, -1].numpy() for s in policy.seen]) for a in AGENTS}
    frozen = np.abs(eef["arm0"][:9] - eef["arm0"][0]).max()
    assert frozen < 1e-3, frozen  # held still for steps 0..7 (observed up to step 8)
    assert np.abs(eef["arm1"][8] - eef["arm1"][0]).max() > 0.05  # the other arm moved
    assert np.abs(eef["arm0"][-1] - eef["arm0"][8]).max() > 0.02  # and arm0 moves after the freeze
    assert row["faults"] == "arm0=freeze:0:8" and row["steps"] == 12


def test_rollouts_are_seeded_and_delay_reaches_the_policy(env, tmp_path):
    from sheafpolicy.envs import save_video

    first, second = ConstantPolicy(n_action_steps=4), ConstantPolicy(n_action_steps=4)
    row_a, frames = run_episode(env, first, seed=5, n_obs_steps=2, n_action_steps=4, record=True)
    row_b, _ = run_episode(env, second, seed=5, n_obs_steps=2, n_action_steps=4)
    assert row_a == row_b and len(first.seen) == 3  # 12 steps / 4 actions per chunk
    assert len(frames) == 13 and frames[0].ndim == 3
    import imageio.v2 as imageio

    video = save_video(frames, tmp_path / "episode.mp4", fps=10)
    assert len(imageio.mimread(video)) == 13
    assert {"success", "pos_err", "coverage", "outcome"} <= set(row_a)
    delayed = ConstantPolicy(n_action_steps=1)
    run_episode(env, delayed, seed=5, n_obs_steps=2, n_action_steps=1, faults=parse_faults("arm1=delay:3", AGENTS))
    clean = ConstantPolicy(n_action_steps=1)
    run_episode(env, clean, seed=5, n_obs_steps=2, n_action_steps=1)
    late = np.stack([s["arm1"]["ego/eef"][0, -1].numpy() for s in delayed.seen])
    now = np.stack([s["arm1"]["ego/eef"][0, -1].numpy() for s in clean.seen])
    np.testing.assert_array_equal(late[3:], now[:-3])  # arm1 sees its own state 3 steps late
    np.testing.assert_array_equal(late[:3], np.repeat(now[:1], 3, 0))


def test_summary_and_table():
    rows = [{"success": True, "pos_err": 0.01, "steps": 10, "outcome": "success"},
            {"success": False, "pos_err": 0.03, "steps": 20, "outcome": "fail"}]
    summary = summarize(rows)
    assert summary["success_mean"] == 0.5 and summary["pos_err_mean"] == pytest.approx(0.02)
    assert summary["outcomes"] == {"fail": 1, "success": 1}
    table = format_table(["a", "b"], [["x", 1.0], ["yy", 2]])
    assert table.splitlines()[1].startswith("--") and "1.000" in table
    with pytest.raises(ValueError, match="no episodes"):
        summarize([])


def test_dropped_message_leaves_the_receivers_embedding_unchanged():
    from sheafpolicy.evaluate.rollout import message_hook
    from sheafpolicy.policy import LatentToMPolicy, PolicyConfig

    config = PolicyConfig(
        method="latenttom_sl", agents=AGENTS, edges=[[0, 1]],
        obs_shapes={a: {"ego/eef": (2,), "con/state": (3,)} for a in AGENTS}, action_dims={a: 2 for a in AGENTS},
        horizon=4, n_action_steps=2, ego_dim=4, con_dim=4, encoder_hidden=(8,), down_dims=(8, 16),
        diffusion_step_embed_dim=8, tom_hidden=(8,), confidence_hidden=8, sl_steps=3,
    )
    policy = LatentToMPolicy(config)
    h_con = [torch.randn(1, 4), torch.randn(1, 4)]
    injector = FaultInjector(parse_faults("arm1=drop:1", AGENTS), np.random.default_rng(0))
    policy.reset()
    repaired = policy.exchange(h_con, message_hook(injector, AGENTS))
    assert torch.equal(repaired[1], h_con[1])  # arm1 never heard from arm0
    assert not torch.allclose(repaired[0], h_con[0])  # arm0 did hear from arm1
    policy.reset()
    clean = policy.exchange(h_con, message_hook(FaultInjector(parse_faults(None, AGENTS), np.random.default_rng(0)), AGENTS))
    assert not torch.allclose(clean[1], h_con[1])
    torch.testing.assert_close(clean, policy.exchange(h_con))  # no drop == the plain sheaf diffusion


# ---------------------------------------------------------------- checkpoints -> episodes


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    from test_train import train_toy_run

    run_dir = tmp_path_factory.mktemp("run")
    train_toy_run(run_dir, "latenttom_sl")
    return run_dir


def test_checkpoint_evaluation_is_seeded_and_checks_faults(toy_run, tmp_path):
    from sheafpolicy.evaluate import evaluate_checkpoint

    rows = evaluate_checkpoint(toy_run, 2, faults_spec="arm1=drop:0.5", video_dir=tmp_path, progress=False)
    assert [r["episode"] for r in rows] == [0, 1] and all(r["steps"] == 10 for r in rows)  # max_steps from the meta
    assert rows[0]["faults"] == "arm1=drop:0.5" and (tmp_path / "episode_000.mp4").is_file() and "video" not in rows[1]
    again = evaluate_checkpoint(toy_run, 1, faults_spec="arm1=drop:0.5", progress=False)
    assert again[0] == {k: v for k, v in rows[0].items() if k != "video"}
    with pytest.raises(ValueError, match="unknown agent 'arm5'"):
        evaluate_checkpoint(toy_run, 1, faults_spec="arm5=delay:1", progress=False)


@pytest.mark.slow
def test_worker_processes_give_the_same_rows(toy_run):
    from sheafpolicy.evaluate import evaluate_checkpoint

    serial = evaluate_checkpoint(toy_run, 3, faults_spec="arm0=noise:0.1", progress=False)
    parallel = evaluate_checkpoint(toy_run, 3, faults_spec="arm0=noise:0.1", workers=2, progress=False)
    assert parallel == serial


def test_in_process_episodes_run_on_one_thread(toy_run, monkeypatch):
    """As in the workers: threads would oversubscribe cores that parallel jobs share."""
    import sheafpolicy.evaluate.evaluator as evaluator

    seen, run_task = [], evaluator._run_task
    monkeypatch.setattr(evaluator, "_run_task", lambda task: (seen.append(torch.get_num_threads()), run_task(task))[1])
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        evaluator.evaluate_checkpoint(toy_run, 2, lockstep=1, progress=False)
        assert seen == [1, 1] and torch.get_num_threads() == 2  # restored afterwards
    finally:
        torch.set_num_threads(before)


def test_a_latenttom_run_evaluated_with_sl_equals_a_latenttom_sl_run(tmp_path, capsys):
    """The two methods train identically (from one seed), so SL at inference on a latenttom run is the
    latenttom_sl run."""
    import json

    from test_train import train_toy_run

    from sheafpolicy.evaluate import evaluate_checkpoint
    from sheafpolicy.train.build import load_policy, with_consensus_at_inference
    from sheafpolicy.train.trainer import seed_everything

    runs = {}
    for method in ("latenttom", "latenttom_sl", "cdp"):
        seed_everything(0)  # as `sheafpolicy train` does before building the policy
        runs[method] = tmp_path / method
        dataset = train_toy_run(runs[method], method).dataset
    plain = runs["latenttom"]
    rows = evaluate_checkpoint(plain, 2, consensus_at_inference=True, progress=False)
    assert rows == evaluate_checkpoint(runs["latenttom_sl"], 2, progress=False)
    obs = {a: {k: v[None] for k, v in dataset[0]["obs"][a].items()} for a in AGENTS}
    actions = {}
    for name, policy in (("trained_sl", load_policy(runs["latenttom_sl"])[0]), ("plain", load_policy(plain)[0]),
                         ("sl_at_inference", with_consensus_at_inference(load_policy(plain)[0]))):
        torch.manual_seed(0)
        actions[name] = torch.cat(list(policy.predict_action(obs).values()), dim=-1)
    assert torch.equal(actions["sl_at_inference"], actions["trained_sl"])
    assert not torch.allclose(actions["sl_at_inference"], actions["plain"])  # the SL rounds change the actions
    assert _eval("--ckpt", str(plain), "--sl") == 0
    assert json.loads((plain / "eval" / "nominal_1ep_sl" / "summary.json").read_text())["consensus_at_inference"] is True
    with pytest.raises(ValueError, match="needs a run trained as one of .*got 'cdp'"):
        evaluate_checkpoint(runs["cdp"], 1, consensus_at_inference=True, progress=False)
    assert _eval("--ckpt", str(runs["cdp"]), "--sl") == 2
    assert "--sl needs a run trained as one of" in capsys.readouterr().err


def test_eval_sl_eta_replaces_a_step_the_graph_cannot_take(tmp_path, capsys):
    """A latenttom run trained with an SL step beyond 2 / lambda_max (= 1 for two agents and identity
    maps) is refused at ``--sl`` with the way out, and ``--sl-eta`` evaluates it without retraining."""
    import json

    from test_train import train_toy_run

    from sheafpolicy.train.build import load_policy

    run = tmp_path / "lt"
    dataset = train_toy_run(run, "latenttom", policy={"sl_eta": 1.5}).dataset
    assert _eval("--ckpt", str(run), "--sl") == 2
    assert "policy.sl_eta=1.5 is unstable" in (err := capsys.readouterr().err) and "--sl-eta auto" in err
    assert _eval("--ckpt", str(run), "--sl", "--sl-eta", "auto") == 0
    summary = json.loads((run / "eval" / "nominal_1ep_sl_sl-eta-auto" / "summary.json").read_text())
    assert summary["sl_eta"] == "auto" and summary["consensus_at_inference"] is True
    assert _eval("--ckpt", str(run), "--sl", "--sl-eta", "0.2") == 0
    assert (run / "eval" / "nominal_1ep_sl_sl-eta0.2" / "summary.json").is_file()
    obs = {a: {k: v[None] for k, v in dataset[0]["obs"][a].items()} for a in AGENTS}
    actions = []
    for eta in (0.2, 0.9):
        policy = load_policy(run, consensus_at_inference=True, sl_eta=eta)[0]
        assert policy.cfg.sl_eta == eta
        torch.manual_seed(0)
        actions.append(torch.cat(list(policy.predict_action(obs).values()), dim=-1))
    assert not torch.allclose(*actions)  # the step reaches the SL rounds
    assert _eval("--ckpt", str(run), "--sl-eta", "0.2") == 2
    assert "--sl-eta is the step of consensus at inference; it needs --sl" in capsys.readouterr().err
    with pytest.raises(ValueError, match="sl_eta must be a positive finite number or 'auto', got -1"):
        load_policy(run, consensus_at_inference=True, sl_eta=-1.0)
    with pytest.raises(SystemExit):
        _eval("--ckpt", str(run), "--sl", "--sl-eta", "fast")
    assert "--sl-eta: must be a number or 'auto', got 'fast'" in capsys.readouterr().err


def test_consensus_embeddings_move_closer_after_sl(toy_run, tmp_path):
    from sheafpolicy.evaluate.embeddings import consensus_embeddings, plot_consensus_pca
    from sheafpolicy.evaluate.loading import load_run

    policy, env, _ = load_run(toy_run)
    before, after = consensus_embeddings(policy, env, seed=7)
    assert before.shape == after.shape == (5, 2, 4)  # 10 steps / 2 actions per chunk, 2 agents, con_dim 4
    gap = lambda h: np.linalg.norm(h[:, 0] - h[:, 1], axis=-1)  # noqa: E731
    assert np.all(gap(after) < gap(before))  # identity maps: the SL rounds shrink the disagreement
    path = plot_consensus_pca(before, after, AGENTS, tmp_path / "pca.png")
    assert path.stat().st_size > 0


# ---------------------------------------------------------------- `sheafpolicy eval`: nothing lost or mislabelled


def _eval(*args):
    from sheafpolicy.evaluate import cli as eval_cli

    return eval_cli.main(["--episodes", "1", "--workers", "1", *args])


def test_each_setting_gets_its_own_folder_and_summary(toy_run, capsys):
    import json

    assert _eval("--ckpt", str(toy_run)) == 0
    assert _eval("--ckpt", str(toy_run), "--no-ema") == 0
    assert _eval("--ckpt", str(toy_run), "--seed", "7") == 0
    out = capsys.readouterr().out
    assert "weights:             ema of step_00000003" in out and "weights:             raw of step_00000003" in out
    folders = {p.name: json.loads((p / "summary.json").read_text()) for p in (toy_run / "eval").iterdir()}
    assert set(folders) == {"nominal_1ep", "nominal_1ep_no-ema", "nominal_1ep_seed7"}
    assert [folders[n]["weights"] for n in sorted(folders)] == ["ema", "raw", "ema"]
    assert folders["nominal_1ep_seed7"]["seed"] == 7 and folders["nominal_1ep"]["seed"] == 100_000
    assert folders["nominal_1ep"]["checkpoint"] == "step_00000003" and len(folders["nominal_1ep"]["manifest_sha256"]) == 64
    assert _eval("--ckpt", str(toy_run / "checkpoints" / "step_00000003")) == 0  # one checkpoint: named, beside the others
    assert (toy_run / "eval" / "nominal_1ep_step_00000003" / "summary.json").is_file()


def test_n_action_steps_replans_more_often_without_retraining(toy_run, capsys, monkeypatch):
    import json

    from sheafpolicy.evaluate import evaluator
    from sheafpolicy.train.checkpoint import latest_checkpoint, load_state

    calls = []
    monkeypatch.setattr(evaluator, "_POLICIES", {})  # load afresh, through the counting loader
    original = evaluator.load_policy

    def counting(*args, **kwargs):
        policy, state = original(*args, **kwargs)
        predict = policy.predict_action
        policy.predict_action = lambda *a, **k: calls.append(policy.cfg.n_action_steps) or predict(*a, **k)
        return policy, state

    monkeypatch.setattr(evaluator, "load_policy", counting)
    trained = json.loads((toy_run / "config.json").read_text())["policy"]
    assert _eval("--ckpt", str(toy_run), "--n-action-steps", "1", "--lockstep", "1") == 0
    summary = json.loads((toy_run / "eval" / "nominal_1ep_act1" / "summary.json").read_text())
    assert summary["n_action_steps"] == 1 and summary["steps_mean"] == 10
    assert calls == [1] * 10 and trained["n_action_steps"] > 1  # one plan per control step, the run unchanged
    assert json.loads((toy_run / "config.json").read_text())["policy"] == trained
    stored = load_state(latest_checkpoint(toy_run))["policy_config"]  # every field, defaults included
    room = stored["horizon"] - stored["n_obs_steps"] + 1
    assert _eval("--ckpt", str(toy_run), "--n-action-steps", str(room + 1)) == 2
    assert f"--n-action-steps must be in [1, {room}]" in capsys.readouterr().err


def test_out_is_checked_before_any_episode(toy_run, tmp_path, capsys, monkeypatch):
    import sheafpolicy.evaluate.cli as eval_cli

    monkeypatch.setattr(eval_cli, "evaluate_checkpoint", lambda *a, **k: pytest.fail("an episode ran"))
    (tmp_path / "file").write_text("x")
    assert _eval("--ckpt", str(toy_run), "--out", str(tmp_path / "file")) == 2
    assert "--out" in capsys.readouterr().err and (tmp_path / "file").read_text() == "x"
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "summary.json").write_text('{"faults": "arm0=delay:1", "episodes": 1}')
    assert _eval("--ckpt", str(toy_run), "--out", str(tmp_path / "taken")) == 2
    assert "holds an evaluation with other settings (faults 'arm0=delay:1' -> 'none'" in capsys.readouterr().err
    assert _eval("--ckpt", str(toy_run), "--faults", "arm0=delay:99999999999999999999") == 2
    assert "K counts control steps and must be <= 1000000000" in capsys.readouterr().err


def test_a_checkpoint_without_ema_weights_is_not_evaluated_as_if_it_had_them(tmp_path, capsys):
    from test_train import train_toy_run

    train_toy_run(tmp_path / "raw", "nddp", ema=False)
    assert _eval("--ckpt", str(tmp_path / "raw")) == 2
    err = capsys.readouterr().err
    assert "has no EMA weights (the run trained with ema=false); pass --no-ema" in err and err.count("\n") == 1
    assert _eval("--ckpt", str(tmp_path / "raw"), "--no-ema") == 0
    assert "weights:             raw" in capsys.readouterr().out


def test_a_fault_after_the_last_step_warns(toy_run, tmp_path):
    with pytest.warns(UserWarning, match=r"arm0=freeze:50:5 starts after the last step \(9\)"):
        assert _eval("--ckpt", str(toy_run), "--faults", "arm0=freeze:50:5", "--out", str(tmp_path / "late")) == 0
    with pytest.warns(UserWarning, match="arm1=delay:10 is not shorter than the episode"):
        assert _eval("--ckpt", str(toy_run), "--faults", "arm1=delay:10", "--out", str(tmp_path / "delay")) == 0


def test_evaluating_a_run_still_in_training_warns(toy_run, tmp_path):
    """A run whose trainer holds its lock has a newest checkpoint that is not its last: the evaluation
    says so and names the checkpoint it plays; a named checkpoint, or a run no one trains, does not warn."""
    import warnings

    from sheafpolicy.data.lock import RUN_LOCK, exclusive_lock, is_locked

    with exclusive_lock(toy_run / RUN_LOCK, "the trainer's"):
        assert is_locked(toy_run / RUN_LOCK)
        with pytest.warns(UserWarning, match=r"is being trained by another process .* newest checkpoint so far, step_"):
            assert _eval("--ckpt", str(toy_run), "--out", str(tmp_path / "busy")) == 0
    assert not is_locked(toy_run / RUN_LOCK) and not is_locked(tmp_path / "absent.lock")
    assert not (tmp_path / "absent.lock").exists()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert _eval("--ckpt", str(toy_run), "--out", str(tmp_path / "idle")) == 0
    assert not [w for w in caught if "being trained" in str(w.message)]


# ---------------------------------------------------------------- lockstep (vectorised) evaluation


def _tiny_policy(method: str, env) -> "torch.nn.Module":
    from sheafpolicy.policy import LatentToMPolicy, PolicyConfig

    shapes = {a: {k: sp.shape for k, sp in env.observation_space(a).items()} for a in env.possible_agents}
    cfg = PolicyConfig(method=method, agents=list(shapes), edges=[[0, 1]], obs_shapes=shapes, action_dims={a: 2 for a in shapes},
                       horizon=4, n_obs_steps=2, n_action_steps=2, ego_dim=8, con_dim=8, encoder_hidden=(16,),
                       down_dims=(8, 16), n_groups=4, diffusion_step_embed_dim=8, num_inference_steps=4,
                       tom_hidden=(8,), confidence_hidden=8)
    torch.manual_seed(0)
    policy = LatentToMPolicy(cfg).eval()
    g = torch.Generator().manual_seed(0)
    data = {"obs": {a: {k: 2 * torch.rand(50, *s, generator=g) - 1 for k, s in shapes[a].items()} for a in shapes},
            "action": {a: 0.2 * torch.rand(50, 2, generator=g) - 0.1 for a in shapes}}
    policy.fit_normalizer(data)
    return policy


def _assert_same_rows(serial: list[dict], together: list[dict]) -> None:
    """Equal rows; floats to rounding (batched matmuls round differently, ~1e-6 in the actions)."""
    assert len(serial) == len(together)
    for a, b in zip(serial, together):
        assert a.keys() == b.keys()
        for key in a:
            assert b[key] == (pytest.approx(a[key], rel=1e-4, abs=1e-6) if isinstance(a[key], float) else a[key]), key


@pytest.mark.parametrize("method", ["cdp", "latenttom_sl"])
def test_lockstep_episodes_equal_the_serial_loop(method):
    """K episodes in lockstep (one batched predict_action per step) give each episode the row the
    serial loop gives it: the same seeds draw the same per-episode noise, faults included."""
    from sheafpolicy.envs.pusht2 import PushT2Env
    from sheafpolicy.evaluate.rollout import lockstep_exact, run_episodes

    envs = [PushT2Env(max_steps=14) for _ in range(4)]
    policy = _tiny_policy(method, envs[0])
    faults = parse_faults("arm0=noise:0.05;arm1=freeze:3:4", AGENTS)
    assert lockstep_exact(policy.cfg, faults)
    seeds = [11, 12, 13, 14]
    serial = [run_episode(envs[0], policy, s, 2, 2, faults=faults)[0] for s in seeds]
    together = [row for row, _ in run_episodes(envs, policy, seeds, 2, 2, faults=faults)]
    assert len({r["pos_err"] for r in serial}) == 4  # the episodes differ from each other
    _assert_same_rows(serial, together)
    for env in envs:
        env.close()
    with pytest.raises(ValueError, match="one at a time"):
        run_episodes(envs[:2], policy, [1, 2], 2, 2, faults=parse_faults("arm1=drop:0.5", AGENTS))


def test_lockstep_is_used_only_where_exact(toy_run):
    from sheafpolicy.evaluate import evaluate_checkpoint
    from sheafpolicy.evaluate.rollout import lockstep_exact
    from sheafpolicy.policy import PolicyConfig
    from sheafpolicy.train.build import load_policy

    cfg = load_policy(toy_run)[0].cfg
    assert lockstep_exact(cfg, None) and not lockstep_exact(cfg, parse_faults("arm0=drop:0.1", AGENTS))
    assert not lockstep_exact(PolicyConfig.from_dict({**cfg.to_dict(), "sampler": "ddpm"}), None)
    together = evaluate_checkpoint(toy_run, 3, progress=False)  # default: lockstep
    serial = evaluate_checkpoint(toy_run, 3, lockstep=1, progress=False)
    assert [r["episode"] for r in together] == [0, 1, 2]
    _assert_same_rows(serial, together)
    with pytest.raises(ValueError, match="lockstep must be >= 1"):
        evaluate_checkpoint(toy_run, 3, lockstep=0, progress=False)
