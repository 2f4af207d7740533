"""PettingZoo's own conformance tests on every task and variant, and strict options and actions."""

import importlib.util

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from pettingzoo.utils.conversions import parallel_to_aec

from sheafpolicy.envs import make

#: the robosuite scenes (the ``sim`` extra) are checked where robosuite is installed
_ROBOSUITE = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None, reason="needs robosuite (the sim extra)")

VARIANTS = [
    ("pusht2", {}),
    ("pusht2", {"friction": "asymmetric"}),
    ("pusht2", {"con_view": "local", "con_noise": 0.01, "con_dropout": 0.2}),
    ("pusht2", {"action_mode": "absolute", "con_view": "local"}),
    ("pusht2", {"action_mode": "relative", "con_view": "local"}),
    ("pusht2", {"obs_mode": "both", "image_size": 16}),
    ("pour2", {"n_beans": 4}),
    ("pour2", {"n_beans": 4, "con_view": "local", "action_mode": "absolute"}),
    ("transport_n", {"n_arms": 3}),
    ("transport_n", {"n_arms": 5, "con_view": "local"}),
    ("transport_n", {"n_arms": 12}),
    ("transport_n", {"n_arms": 3, "obs_mode": "rgb", "image_size": 16, "con_view": "local"}),
    ("transport_n", {"n_arms": 4, "con_view": "partial", "graph": "chain"}),
    ("relay_n", {"n_arms": 3}),
    ("relay_n", {"n_arms": 6, "con_view": "partial"}),
    ("relay_n", {"n_arms": 4, "action_mode": "absolute", "con_view": "local", "graph": "complete"}),
    ("relay_n", {"n_arms": 3, "obs_mode": "both", "image_size": 16, "con_view": "partial"}),
    *(pytest.param((task, options), marks=_ROBOSUITE) for task in ("lift2", "handover2")
      for options in ({}, {"env_configuration": "opposed", "action_mode": "absolute"})),
]


def _id(case):
    task, options = case.values[0] if hasattr(case, "values") else case
    return task + "".join(f"-{k}={v}" for k, v in options.items())


@pytest.mark.parametrize("case", VARIANTS, ids=[_id(c) for c in VARIANTS])
def test_pettingzoo_conformance(case):
    task, options = case
    parallel_api_test(make(task, **options), num_cycles=12)
    parallel_seed_test(lambda: make(task, **options), num_cycles=12)
    api_test(parallel_to_aec(make(task, **options)), num_cycles=12)


def test_action_space_is_one_seedable_object():
    env = make("pusht2")
    space = env.action_space("arm0")
    assert env.action_space("arm0") is space
    space.seed(3)
    a = space.sample()
    space.seed(3)
    np.testing.assert_array_equal(space.sample(), a)


@pytest.mark.parametrize("task,option,value,match", [
    ("pusht2", "max_steps", 0, "max_steps"),
    ("pusht2", "max_steps", -5, "max_steps"),
    ("pusht2", "max_steps", 2.5, "max_steps"),
    ("pusht2", "image_size", 0, "image_size"),
    ("pusht2", "friction_left", float("nan"), "friction_left"),
    ("pusht2", "t_mass", -1.0, "t_mass"),
    ("pusht2", "action_mode", "velocity", "action_mode"),
    ("pour2", "n_beans", 24.7, "n_beans"),
    ("pour2", "n_beans", 0, "n_beans"),
    ("transport_n", "n_arms", 25, "at most 24"),
    ("transport_n", "n_arms", 3.5, "n_arms"),
    ("relay_n", "n_arms", 2, "n_arms"),
    ("relay_n", "n_arms", 25, "at most 24"),
    ("relay_n", "graph", "grid:2x3", "expected 4"),
    ("relay_n", "con_view", "hidden", "con_view"),
])
def test_bad_options_are_refused_by_name(task, option, value, match):
    with pytest.raises(ValueError, match=match):
        make(task, **{option: value})


def test_nan_noise_is_refused():
    with pytest.raises(ValueError, match="con_noise"):
        make("pusht2", con_view="local", con_noise=float("nan"))


def test_state_before_reset_is_a_clear_error():
    with pytest.raises(RuntimeError, match="before reset"):
        make("pusht2").state()


def test_step_checks_every_action_before_applying_any():
    env = make("pusht2")
    env.reset(seed=0)
    before = env.targets.copy()
    with pytest.raises(ValueError, match="arm1.*not finite"):
        env.step({"arm0": np.array([1.0, 1.0]), "arm1": np.array([np.nan, 0.0])})
    np.testing.assert_array_equal(env.targets, before)  # arm0's command did not move
    with pytest.raises(ValueError, match="not live"):
        env.step({"arm0": np.zeros(2), "arm1": np.zeros(2), "arm7": np.zeros(2)})


@pytest.mark.parametrize("mode", ["absolute", "relative"])
@pytest.mark.parametrize("con_view", ["shared", "local"])
def test_target_actions_match_delta_actions(con_view, mode):
    """An expert's episode is the same whether its commands arrive as moves, as targets or as
    targets relative to the measured tip."""
    from sheafpolicy.envs import run_expert_episode

    delta = run_expert_episode(make("pusht2", con_view=con_view), 3)
    other = run_expert_episode(make("pusht2", con_view=con_view, action_mode=mode), 3)
    assert delta["success"] and other["success"]
    assert other["pos_err"] == pytest.approx(delta["pos_err"], abs=1e-6)


@pytest.mark.parametrize("con_view", ["shared", "local"])
def test_relative_action_is_the_offset_from_the_measured_tip(con_view):
    """``action_mode="relative"``: the command becomes the measured tip plus the action (rotated out
    of the agent's frame), and the action space is the wind-up box."""
    env = make("pusht2", action_mode="relative", con_view=con_view)
    env.reset(seed=1)
    measured = [env.measured_command(i) for i in range(2)]
    offset = np.array([0.03, -0.05])
    env.step({"arm0": offset, "arm1": np.zeros(2)})
    yaw = env.frame(0)[2]
    world = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]) @ offset
    np.testing.assert_allclose(env.targets[0][:2], measured[0][:2] + world, atol=1e-6)
    np.testing.assert_allclose(env.targets[1][:2], measured[1][:2], atol=1e-6)  # zeros: the command at the tip
    space = env.action_space("arm0")
    assert np.all(space.high >= env.WINDUP - 1e-6) and np.all(space.high <= np.sqrt(2) * env.WINDUP + 1e-6)


def test_hold_action_keeps_the_command_in_every_mode():
    for mode in ("delta", "absolute", "relative"):
        env = make("pour2", n_beans=4, action_mode=mode, con_view="local")
        env.reset(seed=0)
        before = env.targets.copy()
        env.step({a: env.hold_action(a) for a in env.agents})
        np.testing.assert_allclose(env.targets, before, atol=1e-9)


def test_perturb_action_moves_the_command_alike_in_every_mode():
    """The same noise draw moves the command by ``std * MAX_STEP * eps`` whatever the action mode,
    stays in the action space and leaves a gripper as it is."""
    moves = {}
    for mode in ("delta", "absolute", "relative"):
        env = make("relay_n", n_arms=3, action_mode=mode, con_view="local")
        env.reset(seed=0)
        before = env.targets.copy()
        hold = env.hold_action("arm1")
        noisy = env.perturb_action("arm1", hold, 0.5, np.random.default_rng(7))
        space = env.action_space("arm1")
        assert space.contains(noisy) and noisy[-1] == hold[-1]
        env.step({a: noisy if a == "arm1" else env.hold_action(a) for a in env.agents})
        moves[mode] = env.targets[1] - before[1]
        assert np.array_equal(env.perturb_action("arm1", hold, 0.0, np.random.default_rng(7)), hold)
    assert np.abs(moves["delta"]).max() > 1e-3
    np.testing.assert_allclose(moves["delta"], moves["absolute"], atol=1e-6)
    np.testing.assert_allclose(moves["delta"], moves["relative"], atol=1e-6)
