"""pour2 and transport_n: building, outcome classes, seeds, experts (fast sample)."""

import numpy as np
import pytest

from sheafpolicy.envs import make, make_expert, run_expert_episode
from sheafpolicy.envs.pour2 import classify_pour


def test_pour_outcome_classes_on_constructed_states():
    assert classify_pour(False, 1.0, 0.0, True) == "FS"
    assert classify_pour(True, 1.0, 0.0, True) == "AC"  # a collision overrides everything
    assert classify_pour(False, 0.1, 0.9, True) == "CF"  # misplaced pot: beans on the table
    assert classify_pour(False, 0.85, 0.1, False) == "SO"
    assert classify_pour(False, 0.95, 0.02, False) == "NR"
    assert classify_pour(False, 0.1, 0.0, True) == "NR"  # beans never poured, none spilled: incomplete, not CF


def test_pour_env_classifies_a_misplaced_pot_and_a_forced_collision():
    env = make("pour2", n_beans=8, max_steps=40)
    env.reset(seed=0)
    # pour with the pot left at rest: every bean lands outside -> CF
    while env.agents:
        _, _, _, _, infos = env.step({"arm0": np.array([0.0, 0.0, 0.0, -0.8]), "arm1": np.zeros(4)})
    assert infos["arm0"]["outcome"] == "CF" and infos["arm0"]["spilled"] > 0.5
    env.reset(seed=0)
    for _ in range(30):  # drive both tools towards each other -> AC
        env.step({"arm0": np.array([1.0, 0.0, -0.3, 0.0]), "arm1": np.array([-1.0, 0.0, 0.5, 0.0])})
        if env.arm_collision:
            break
    assert env.outcome() == "AC"


@pytest.mark.parametrize("n", [3, 4, 8])
def test_transport_builds_for_n_arms_and_reproduces(n):
    env = make("transport_n", n_arms=n)
    obs, _ = env.reset(seed=5)
    assert env.possible_agents == [f"arm{i}" for i in range(n)]
    assert all(env.observation_space(a).contains(obs[a]) for a in env.possible_agents)
    actions = {a: np.array([0.1, 0.0, 0.5], np.float32) for a in env.agents}
    s1 = env.step(actions)[0]["arm0"]["con/state"]
    env.reset(seed=5)
    np.testing.assert_array_equal(env.step(actions)[0]["arm0"]["con/state"], s1)
    assert env.graph().edges.shape[1] == n


def test_transport_rejects_two_arms():
    with pytest.raises(ValueError, match="n_arms"):
        make("transport_n", n_arms=2)


def test_experts_draw_both_modes():
    env = make("pour2", n_beans=4)
    sides = set()
    for seed in range(8):
        ex = make_expert(env, seed)
        env.reset(seed=seed)
        ex.reset(env)
        sides.add(ex.side)
    assert sides == {-1.0, 1.0}


@pytest.mark.parametrize("task,options,seeds", [
    ("pour2", {}, range(2)),
    ("transport_n", {"n_arms": 4}, range(3)),
    pytest.param("pour2", {"n_beans": 48}, range(5), marks=pytest.mark.slow),
    pytest.param("transport_n", {"n_arms": 8}, range(10), marks=pytest.mark.slow),
])
def test_experts_succeed_on_a_seeded_sample(task, options, seeds):
    env = make(task, **options)
    for seed in seeds:
        info = run_expert_episode(env, seed)
        assert info["success"], (seed, info)
