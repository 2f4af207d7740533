"""lift2 (robosuite TwoArmLift): construction, spaces, strict options and
actions, the expert. Skipped where robosuite is not installed (the ``sim`` extra)."""

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("robosuite", reason="lift2 needs robosuite (pip install -e '.[sim]')")

from sheafpolicy.envs import make, run_controller_episode, run_expert_episode  # noqa: E402
from sheafpolicy.envs.robosuite_lift2 import Lift2Expert  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = make("lift2")
    yield e
    e.close()


def test_import_sheafpolicy_does_not_import_robosuite():
    code = "import sys, sheafpolicy, sheafpolicy.envs, sheafpolicy.envs.registry; print('robosuite' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_spaces_and_observation_layout(env):
    obs, infos = env.reset(seed=0)
    assert env.possible_agents == ["arm0", "arm1"] and env.agents == ["arm0", "arm1"]
    space = env.action_space("arm0")
    assert env.action_space("arm0") is space and space.shape == (5,)
    np.testing.assert_array_equal(space.low, -1.0)
    assert env.observation_space("arm1")["ego/eef"].shape == (8,)
    assert env.observation_space("arm1")["con/state"].shape == (19,)
    for agent in env.agents:
        assert env.observation_space(agent).contains(obs[agent])
    ego, con = obs["arm1"]["ego/eef"], obs["arm0"]["con/state"]
    np.testing.assert_allclose(ego[:3], env.grip_pos(1), atol=1e-6)
    np.testing.assert_allclose(con[16:19], ego[:3], atol=1e-6)  # the shared view holds arm1's grip site
    np.testing.assert_array_equal(con, obs["arm1"]["con/state"])
    for q in (ego[3:7], con[3:7]):  # unit quaternions, w >= 0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-5) and q[0] >= 0
    assert 0.03 < ego[7] < 0.09  # fingers apart at the start
    assert con[2] == pytest.approx(env.start_z) and con[2] > 0.8  # the pot on the table
    # handle i is on arm i's side (parallel: arm 0 at -y)
    assert con[8] < con[1] < con[11]
    info = infos["arm0"]
    assert set(info) == {"success", "lift", "max_tilt", "tilt", "outcome"}
    assert not info["success"] and info["outcome"] == "timeout" and info["lift"] == 0.0
    assert info["max_tilt"] == info["tilt"] < np.radians(2)


def test_config_rebuilds_the_env(env):
    assert env.config == {"env_configuration": "parallel", "tilt_limit": 10.0, "obs_mode": "state",
                          "con_view": "shared", "image_size": 84, "max_steps": 200, "action_mode": "delta",
                          "graph": "complete"}
    assert env.graph_spec == "complete" and env.graph().edges.T.tolist() == [[0, 1]]
    assert env.control_hz == 20 and env.con_view == "shared"


def test_reset_is_reproducible_by_seed(env):
    first, _ = env.reset(seed=5)
    env.step({a: env.hold_action(a) for a in env.agents})
    again, _ = env.reset(seed=5)
    other, _ = env.reset(seed=6)
    for agent in first:
        np.testing.assert_array_equal(first[agent]["con/state"], again[agent]["con/state"])
        np.testing.assert_array_equal(first[agent]["ego/eef"], again[agent]["ego/eef"])
    assert np.abs(first["arm0"]["con/state"][:3] - other["arm0"]["con/state"][:3]).max() > 1e-4


@pytest.mark.parametrize("option,value,match", [
    ("env_configuration", "single-robot", "env_configuration"),
    ("con_view", "local", "con_view"),
    ("tilt_limit", 0.0, "tilt_limit"),
    ("tilt_limit", float("nan"), "tilt_limit"),
    ("max_steps", 0, "max_steps"),
    ("action_mode", "velocity", "action_mode"),
    ("obs_mode", "depth", "obs_mode"),
    ("n_arms", 3, "bad options"),
    ("friction", "asymmetric", "bad options"),
])
def test_bad_options_are_refused_by_name(option, value, match):
    with pytest.raises(ValueError, match=match):
        make("lift2", **{option: value})


def test_step_checks_every_action_before_applying_any(env):
    env.reset(seed=0)
    before = env.targets.copy()
    with pytest.raises(ValueError, match="arm1.*not finite"):
        env.step({"arm0": np.ones(5), "arm1": np.array([np.nan, 0, 0, 0, 0])})
    with pytest.raises(ValueError, match=r"arm0 must have shape \(5,\)"):
        env.step({"arm0": np.ones(4), "arm1": np.zeros(5)})
    with pytest.raises(ValueError, match="not live"):
        env.step({"arm0": np.zeros(5), "arm1": np.zeros(5), "arm2": np.zeros(5)})
    with pytest.raises(ValueError, match="missing"):
        env.step({"arm0": np.zeros(5)})
    np.testing.assert_array_equal(env.targets, before)  # arm0's command did not move


def test_actions_move_the_command_and_the_arm(env):
    env.reset(seed=0)
    start = env.grip_pos(0)
    before = env.targets.copy()
    for _ in range(15):
        env.step({"arm0": np.array([0, 0, 1.0, 0, 0]), "arm1": env.hold_action("arm1")})
    assert env.targets[0, 2] - before[0, 2] > 0.15  # up at about MAX_STEP a step, within the wind-up
    assert env.grip_pos(0)[2] - start[2] > 0.1 and env.targets[0, 2] - env.grip_pos(0)[2] <= env.WINDUP + 1e-9
    np.testing.assert_allclose(env.targets[1], before[1], atol=1e-9)  # held
    assert np.linalg.norm(env.grip_pos(1) - before[1, :3]) < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("options", [{}, {"env_configuration": "opposed"}, {"action_mode": "absolute"}],
                         ids=["parallel", "opposed", "absolute"])
def test_expert_episode_succeeds(options):
    info = run_expert_episode(make("lift2", **options), 3)
    assert info["success"] and info["outcome"] == "success"
    assert info["lift"] >= 0.10 and info["max_tilt"] < np.radians(10)


@pytest.mark.slow
def test_one_arm_tilts_the_pot(env):
    """arm 1 idle, arm 0 lifts its handle regardless (the tilt feedback would stop it): the pot tips."""
    info = run_controller_episode(env, Lift2Expert(np.random.default_rng(0), idle=(1,), tilt_gain=0.0), 0)
    assert not info["success"] and info["outcome"] == "tilt" and info["max_tilt"] > np.radians(env.tilt_limit)


@pytest.mark.slow
def test_renderers_of_every_kind_close_cleanly_at_exit():
    """A process that renders our scenes, a state-mode lift2 and robosuite's own off-screen context
    exits without an EGLError: every renderer is closed before mujoco's and robosuite's EGL exit hooks
    terminate the display."""
    code = ("from sheafpolicy.envs import make\n"
            "for task, options in [('pusht2', {}), ('lift2', {}), ('lift2', {'obs_mode': 'both', 'image_size': 16}),"
            " ('pusht2', {})]:\n"
            "    env = make(task, **options); env.reset(seed=0); env.render()\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert run.returncode == 0, run.stderr[-2000:]
    assert "EGLError" not in run.stderr and "Exception ignored" not in run.stderr, run.stderr[-2000:]
