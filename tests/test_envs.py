"""Scenes, the PettingZoo API, seeds and the pusht2 task (fast)."""

import mujoco
import numpy as np
import pytest

from sheafpolicy.envs import Scene, SceneSpec, make, ring_bases, run_expert_episode
from sheafpolicy.envs.arm import ArmGeometry
from sheafpolicy.envs.base import Field, express


@pytest.mark.parametrize("n", [2, 3, 4, 8])
def test_scene_builds_and_ik_reaches(n):
    scene = Scene(SceneSpec(bases=ring_bases(n, 0.5)))
    assert scene.n_arms == n
    targets = []
    for i in range(n):
        x, y, _ = scene.base_pose[i]
        targets.append(np.array([0.45 * x, 0.45 * y, 0.05]))
        scene.set_arm(i, targets[-1], -np.pi / 2)
    mujoco.mj_forward(scene.model, scene.data)
    np.testing.assert_allclose(scene.tips(), np.array(targets), atol=1e-4)
    assert scene.arm_contacts() == []


def test_ik_inverts_forward_kinematics():
    geom = ArmGeometry()
    rng = np.random.default_rng(0)
    for _ in range(50):
        target = np.array([rng.uniform(0.15, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.2)])
        phi = rng.uniform(-np.pi / 2, 0.0)
        q = geom.inverse_kinematics(target, phi)
        np.testing.assert_allclose(geom.forward_kinematics(q), target, atol=1e-9)
        assert abs(-(q[1] + q[2] + q[3]) - phi) < 1e-9


def test_arm_arm_contact_is_detected():
    scene = Scene(SceneSpec(bases=[(-0.3, 0.0, 0.0), (0.3, 0.0, np.pi)]))
    for i in range(2):
        scene.set_arm(i, np.array([0.0, 0.0, 0.05]), -np.pi / 2)  # both tips at one point
    mujoco.mj_forward(scene.model, scene.data)
    assert scene.arm_contacts() == [(0, 1)]
    assert scene.any_arm_contact()


def test_local_frame_expression():
    fields = [Field("point2", np.array([1.0, 0.0])), Field("yaw", 0.5), Field("scalar", 2.0)]
    v = express(fields, (1.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(v, [0.0, 0.0, np.cos(0.5 - np.pi / 2), np.sin(0.5 - np.pi / 2), 2.0], atol=1e-7)


def test_pusht2_api_spaces_and_seeds():
    env = make("pusht2")
    assert env.possible_agents == ["arm0", "arm1"]
    obs, infos = env.reset(seed=3)
    for agent in env.possible_agents:
        assert env.observation_space(agent).contains(obs[agent])
        assert env.action_space(agent).shape == (2,)
    state_a = env.state()
    actions = {a: np.array([0.3, 0.5], np.float32) for a in env.agents}
    first = env.step(actions)[0]
    env.reset(seed=3)
    np.testing.assert_array_equal(env.state(), state_a)
    np.testing.assert_array_equal(env.step(actions)[0]["arm1"]["con/state"], first["arm1"]["con/state"])
    assert not np.array_equal(env.reset(seed=4)[0]["arm0"]["con/state"], state_a[-12:])


def test_pusht2_bad_options_are_named():
    with pytest.raises(ValueError, match="friction"):
        make("pusht2", friction="sticky")
    with pytest.raises(ValueError, match="obs_mode"):
        make("pusht2", obs_mode="depth")
    with pytest.raises(ValueError, match="local"):
        make("pusht2", con_noise=0.1)
    with pytest.raises(ValueError, match="unknown task"):
        make("juggle")
    env = make("pusht2")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step({"arm0": np.zeros(3), "arm1": np.zeros(2)})


def test_pusht2_local_view_is_in_the_agent_frame_with_noise():
    env = make("pusht2", con_view="local", con_noise=0.01, seed=0)
    obs, _ = env.reset(seed=1)
    clean = make("pusht2", con_view="local")
    clean_obs, _ = clean.reset(seed=1)
    # arm frames differ, so the same T pose reads differently for the two arms
    assert not np.allclose(clean_obs["arm0"]["con/state"], clean_obs["arm1"]["con/state"])
    diff = obs["arm0"]["con/state"] - clean_obs["arm0"]["con/state"]
    assert 0 < np.abs(diff).max() < 0.1


@pytest.mark.parametrize("friction", ["symmetric", "asymmetric"])
def test_pusht2_expert_succeeds_on_a_seeded_sample(friction):
    env = make("pusht2", friction=friction)
    for seed in range(4):
        m = run_expert_episode(env, seed)
        assert m["success"], (seed, m)
        assert m["pos_err"] <= 0.015 and m["max_yaw_err"] <= np.deg2rad(15) and not m["arm_collision"]


def test_pusht2_idle_arms_fail_and_coverage_is_full_at_goal():
    env = make("pusht2", max_steps=5)
    env.reset(seed=0)
    while env.agents:
        _, _, term, trunc, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert trunc["arm0"] and not term["arm0"] and not infos["arm0"]["success"]
    env.reset(seed=0)
    d = env.scene.data
    d.qpos[env.t_qadr: env.t_qadr + 2] = env.goal
    mujoco.mj_forward(env.scene.model, d)
    env.update_metrics()
    assert env.coverage() == pytest.approx(1.0) and env.is_done()


def test_rgb_observations_and_video(tmp_path):
    from sheafpolicy.envs import record_episode, save_video

    env = make("pusht2", obs_mode="both", image_size=32, max_steps=3)
    obs, _ = env.reset(seed=0)
    for agent in env.possible_agents:
        assert obs[agent]["ego/wrist_rgb"].shape == (32, 32, 3)
        assert obs[agent]["con/camera_rgb"].dtype == np.uint8
        assert obs[agent]["ego/wrist_rgb"].std() > 0  # not a blank frame
    info = record_episode(env, lambda o: {a: np.zeros(2) for a in o}, tmp_path / "ep.gif", seed=0)
    assert (tmp_path / "ep.gif").stat().st_size > 0 and "pos_err" in info
    save_video([env.render()] * 3, tmp_path / "ep.mp4")
    assert (tmp_path / "ep.mp4").stat().st_size > 0
    with pytest.raises(ValueError, match="gif or .mp4"):
        save_video([env.render()], tmp_path / "ep.avi")
    env.close()  # free the EGL renderers before interpreter shutdown


def test_local_rgb_view_uses_each_agents_own_camera():
    env = make("pusht2", obs_mode="rgb", con_view="local", image_size=32)
    obs, _ = env.reset(seed=0)
    assert "con/state" not in obs["arm0"]
    assert not np.array_equal(obs["arm0"]["con/camera_rgb"], obs["arm1"]["con/camera_rgb"])
    env.close()


@pytest.mark.parametrize("dropout", [0.0, 0.999])
def test_con_dropout_repeats_the_last_view(dropout):
    env = make("pusht2", con_view="local", con_noise=0.01, con_dropout=dropout, seed=0)
    obs, _ = env.reset(seed=0)
    before = obs["arm0"]["con/state"]
    obs = env.step({a: np.zeros(2) for a in env.agents})[0]
    assert np.array_equal(obs["arm0"]["con/state"], before) == (dropout > 0)  # fresh noise vs stale view


def test_spaces_are_available_before_reset():
    env = make("pusht2")
    # T pose, goal, initial yaw (angles as cos/sin) and both tips
    assert env.agents == [] and env.observation_space("arm1")["con/state"].shape == (12,)
    with pytest.raises(ValueError, match="unknown agent"):
        env.action_space("arm2")


def test_pusht2_goal_object_view_holds_the_world_views_information():
    """``object_view="goal"``: the T's offset to the goal and its yaw error, in the same 12 numbers."""
    world, goal = make("pusht2"), make("pusht2", object_view="goal")
    for seed in (0, 1, 2):
        w, g = world.reset(seed=seed)[0]["arm0"]["con/state"], goal.reset(seed=seed)[0]["arm0"]["con/state"]
        assert w.shape == g.shape == (12,) and np.allclose(w[4:], g[4:])  # goal, initial yaw and tips as before
        assert np.allclose(g[0:2], w[4:6] - w[0:2], atol=1e-6)  # goal - position
        error = np.arctan2(w[3], w[2]) - np.arctan2(w[7], w[6])
        assert np.allclose(g[2:4], [np.cos(error), np.sin(error)], atol=1e-6)
        step = {a: world.hold_action(a) for a in world.agents}
        w1, g1 = world.step(step)[0]["arm0"]["con/state"], goal.step(step)[0]["arm0"]["con/state"]
        assert np.allclose(g1[0:2], w1[4:6] - w1[0:2], atol=1e-6)
    with pytest.raises(ValueError, match=r"object_view must be one of \('world', 'goal'\), got 'arm'"):
        make("pusht2", object_view="arm")


def test_pusht2_without_force_sensing_leaves_the_stretch_out_of_ego():
    """``force_sensing=False``: ``ego/eef`` is the tip alone, the stretch (command - tip) is gone."""
    sensed, blind = make("pusht2"), make("pusht2", force_sensing=False)
    assert blind.observation_space("arm0")["ego/eef"].shape == (2,)
    for seed in (0, 1):
        s, b = sensed.reset(seed=seed)[0], blind.reset(seed=seed)[0]
        step = {a: np.array([0.5, 0.5], np.float32) for a in sensed.agents}
        s, b = sensed.step(step)[0], blind.step(step)[0]
        for agent in ("arm0", "arm1"):
            np.testing.assert_allclose(b[agent]["ego/eef"], s[agent]["ego/eef"][:2], atol=1e-6)
            assert np.abs(s[agent]["ego/eef"][2:]).max() > 1e-3  # the stretch it leaves out is there
            np.testing.assert_allclose(b[agent]["con/state"], s[agent]["con/state"], atol=1e-6)
    with pytest.raises(ValueError, match="force_sensing must be true or false, got 'no'"):
        make("pusht2", force_sensing="no")


def test_pusht2_goal_yaw_spread_turns_the_goal_only():
    """``goal_yaw_spread_deg``: the goal (and what yaw errors are measured against) is turned by up to
    that much from the T's start; 0 draws nothing, so the default's starts are unchanged."""
    plain, zero, spread = make("pusht2"), make("pusht2", goal_yaw_spread_deg=0.0), make("pusht2", goal_yaw_spread_deg=8.0)
    offsets = []
    for seed in range(12):
        p, z, s = (e.reset(seed=seed)[0]["arm0"]["con/state"] for e in (plain, zero, spread))
        np.testing.assert_array_equal(p, z)
        np.testing.assert_allclose(s[:6], p[:6], atol=1e-6)  # the T and the goal's position as without spread
        t_yaw, goal_yaw = spread.t_pose()[1], spread.yaw0
        offsets.append(np.rad2deg(np.arctan2(np.sin(goal_yaw - t_yaw), np.cos(goal_yaw - t_yaw))))
        assert spread.yaw_err == pytest.approx(abs(np.deg2rad(offsets[-1])), abs=1e-6)
    assert max(np.abs(offsets)) <= 8.0 and np.std(offsets) > 1.0
    with pytest.raises(ValueError, match="goal_yaw_spread_deg"):
        make("pusht2", goal_yaw_spread_deg=20.0)
