"""handover2 (robosuite TwoArmHandover): construction, spaces, PettingZoo conformance, strict options,
the expert, one arm idle, collect. Skipped where robosuite is not installed (the ``sim`` extra)."""

import numpy as np
import pytest

pytest.importorskip("robosuite", reason="handover2 needs robosuite (pip install -e '.[sim]')")

from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test  # noqa: E402
from pettingzoo.utils.conversions import parallel_to_aec  # noqa: E402

from sheafpolicy.envs import make, run_controller_episode, run_expert_episode  # noqa: E402
from sheafpolicy.envs.robosuite_handover2 import Handover2Expert  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = make("handover2")
    yield e
    e.close()


def test_spaces_and_observation_layout(env):
    obs, infos = env.reset(seed=0)
    assert env.possible_agents == ["arm0", "arm1"] and env.agents == ["arm0", "arm1"]
    space = env.action_space("arm0")
    assert space.shape == (5,)
    np.testing.assert_array_equal(space.low, -1.0)
    assert env.observation_space("arm1")["ego/eef"].shape == (8,)
    assert env.observation_space("arm1")["con/state"].shape == (13,)
    for agent in env.agents:
        assert env.observation_space(agent).contains(obs[agent])
    ego, con = obs["arm1"]["ego/eef"], obs["arm0"]["con/state"]
    np.testing.assert_allclose(ego[:3], env.grip_pos(1), atol=1e-6)
    np.testing.assert_allclose(con[10:13], ego[:3], atol=1e-6)  # the shared view holds arm1's grip site
    np.testing.assert_allclose(con[7:10], obs["arm0"]["ego/eef"][:3], atol=1e-6)
    np.testing.assert_array_equal(con, obs["arm1"]["con/state"])
    for q in (ego[3:7], con[3:7]):  # unit quaternions, w >= 0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-5) and q[0] >= 0
    assert 0.03 < ego[7] < 0.09  # fingers apart at the start
    # the hammer lies flat on the table's strip on arm 0's side (-y), its handle horizontal
    assert -0.55 < con[1] < -0.35 and con[2] == pytest.approx(0.8 + env.robosuite.hammer.handle_radius, abs=2e-3)
    _, mat = env.hammer_pose()
    assert abs(mat[2, 2]) < 0.05
    np.testing.assert_allclose(env.handle_point(0.1) - con[:3], 0.1 * mat[:, 2], atol=1e-6)
    info = infos["arm0"]
    assert set(info) == {"success", "height", "max_height", "arm0_grasp", "arm1_grasp", "outcome"}
    assert not info["success"] and info["outcome"] == "timeout" and abs(info["height"]) < 0.005
    assert not info["arm0_grasp"] and not info["arm1_grasp"]


def test_config_rebuilds_the_env(env):
    assert env.config == {"env_configuration": "parallel", "obs_mode": "state", "con_view": "shared",
                          "image_size": 84, "max_steps": 300, "action_mode": "delta", "graph": "complete"}
    assert env.graph().edges.T.tolist() == [[0, 1]] and env.control_hz == 20
    assert env.handle_length == pytest.approx(0.243, abs=1e-3)  # HAMMER_SEED's hammer, in every env


def test_reset_is_reproducible_by_seed(env):
    first, _ = env.reset(seed=5)
    env.step({a: env.hold_action(a) for a in env.agents})
    again, _ = env.reset(seed=5)
    for agent in first:
        np.testing.assert_array_equal(first[agent]["con/state"], again[agent]["con/state"])
        np.testing.assert_array_equal(first[agent]["ego/eef"], again[agent]["ego/eef"])
    poses = {tuple(np.round(env.reset(seed=s)[0]["arm0"]["con/state"][:7], 4)) for s in range(6)}
    assert len(poses) == 6  # placement and which way up the hammer lies vary with the seed


@pytest.mark.parametrize("option,value,match", [
    ("env_configuration", "single-robot", "env_configuration"),
    ("con_view", "partial", "con_view"),
    ("max_steps", 0, "max_steps"),
    ("action_mode", "velocity", "action_mode"),
    ("obs_mode", "depth", "obs_mode"),
    ("tilt_limit", 10.0, "bad options"),
    ("n_arms", 3, "bad options"),
])
def test_bad_options_are_refused_by_name(option, value, match):
    with pytest.raises(ValueError, match=match):
        make("handover2", **{option: value})


def test_step_checks_every_action_before_applying_any(env):
    env.reset(seed=0)
    before = env.targets.copy()
    with pytest.raises(ValueError, match="arm1.*not finite"):
        env.step({"arm0": np.ones(5), "arm1": np.array([np.nan, 0, 0, 0, 0])})
    with pytest.raises(ValueError, match="missing"):
        env.step({"arm0": np.zeros(5)})
    np.testing.assert_array_equal(env.targets, before)


@pytest.mark.parametrize("options", [{}, {"env_configuration": "opposed", "action_mode": "absolute"}],
                         ids=["parallel", "opposed-absolute"])
def test_pettingzoo_conformance(options):
    parallel_api_test(make("handover2", **options), num_cycles=12)
    parallel_seed_test(lambda: make("handover2", **options), num_cycles=12)
    api_test(parallel_to_aec(make("handover2", **options)), num_cycles=12)


@pytest.mark.slow
@pytest.mark.parametrize("options", [{}, {"env_configuration": "opposed"}, {"action_mode": "absolute"}],
                         ids=["parallel", "opposed", "absolute"])
def test_expert_episode_hands_the_hammer_over(options):
    env = make("handover2", **options)
    info = run_expert_episode(env, 3)
    assert info["success"] and info["outcome"] == "success"
    assert info["arm1_grasp"] and not info["arm0_grasp"] and info["height"] > 0.10
    env.close()


@pytest.mark.slow
def test_idle_receiver_drops_the_hammer(env):
    """arm 1 idle: the giver presents the hammer, lets go, and it falls."""
    info = run_controller_episode(env, Handover2Expert(np.random.default_rng(0), idle=(1,)), 0)
    assert not info["success"] and info["outcome"] == "drop" and info["max_height"] > 0.15


@pytest.mark.slow
def test_idle_giver_leaves_the_hammer_out_of_reach(env):
    """arm 0 idle: the receiver cannot reach the hammer on arm 0's side of the table."""
    info = run_controller_episode(env, Handover2Expert(np.random.default_rng(0), idle=(0,)), 0)
    assert not info["success"] and info["outcome"] == "timeout" and info["max_height"] < 0.01


@pytest.mark.slow
def test_collect_two_episodes(tmp_path):
    from sheafpolicy.data import SequenceDataset
    from sheafpolicy.data.collect import collect

    buf = collect("handover2", 2, tmp_path / "handover2.zarr", progress=False)
    assert buf.n_episodes == 2 and buf.attrs["expert"]["successes"] == 2
    assert set(buf.keys) == {"arm0/ego/eef", "arm1/ego/eef", "con/state", "arm0/action", "arm1/action"}
    assert buf.attrs["options"]["env_configuration"] == "parallel" and buf.attrs["control_hz"] == 20
    assert buf.attrs["obs_shapes"]["arm0"] == {"ego/eef": [8], "con/state": [13]}
    episode = buf.episode(1)
    assert episode["arm1/action"].shape[1] == 5 and np.abs(episode["arm1/action"]).max() <= 1.0
    assert episode["con/state"][-1, 2] - episode["con/state"][0, 2] > 0.15  # the hammer went up
    assert episode["con/state"][-1, 1] - episode["con/state"][0, 1] > 0.3  # and across to arm 1
    ds = SequenceDataset(tmp_path / "handover2.zarr", horizon=8, n_obs_steps=2, n_action_steps=4)
    assert ds[0]["action"]["arm1"].shape == (8, 5)


@pytest.mark.slow
def test_rgb_mode_observes_both_cameras_and_state_mode_renders():
    env = make("handover2", obs_mode="rgb", image_size=16)
    obs, _ = env.reset(seed=0)
    for agent in env.agents:
        assert env.observation_space(agent).contains(obs[agent]) and "con/state" not in obs[agent]
    assert obs["arm0"]["con/camera_rgb"].shape == (16, 16, 3) and obs["arm0"]["con/camera_rgb"].std() > 5
    assert not np.array_equal(obs["arm0"]["ego/wrist_rgb"], obs["arm1"]["ego/wrist_rgb"])
    env.close()
    state = make("handover2", render_size=(48, 64))
    state.reset(seed=0)
    frame = state.render()
    assert frame.shape == (48, 64, 3) and frame.std() > 5
    state.close()
