"""handover2 (robosuite TwoArmHandover): construction, spaces, strict options,
the expert, one arm idle. Skipped where robosuite is not installed (the ``sim`` extra)."""

import numpy as np
import pytest

pytest.importorskip("robosuite", reason="handover2 needs robosuite (pip install -e '.[sim]')")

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
