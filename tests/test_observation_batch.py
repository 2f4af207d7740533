"""observation_batch: an env's raw observation history -> the predict_action batch."""

import numpy as np
import pytest
import torch

from sheafpolicy import LatentToMPolicy, PolicyConfig, observation_batch
from sheafpolicy.envs import make


def test_an_env_history_becomes_the_policy_batch():
    env = make("relay_n", n_arms=3, obs_mode="both", image_size=16, con_view="partial")
    first, _ = env.reset(seed=0)
    second = env.step({a: env.hold_action(a) for a in env.agents})[0]
    batch = observation_batch([first, second])
    assert set(batch) == {"arm0", "arm1", "arm2"} and batch["arm1"]["ego/eef"].shape == (1, 2, 5)
    assert batch["arm0"]["ego/wrist_rgb"].dtype == torch.uint8 and batch["arm0"]["ego/wrist_rgb"].shape == (1, 2, 16, 16, 3)
    np.testing.assert_array_equal(batch["arm2"]["con/state"][0, 1].numpy(), second["arm2"]["con/state"])
    newest = observation_batch([first, second], n_obs_steps=1)
    np.testing.assert_array_equal(newest["arm0"]["ego/eef"][0, 0].numpy(), second["arm0"]["ego/eef"])
    padded = observation_batch([second], n_obs_steps=3)  # an episode's first step: the oldest frame repeats
    assert padded["arm0"]["ego/eef"].shape == (1, 3, 5) and torch.equal(padded["arm0"]["ego/eef"][0, 0],
                                                                       padded["arm0"]["ego/eef"][0, 2])
    with pytest.raises(ValueError, match="non-empty list of env observations"):
        observation_batch([])
    with pytest.raises(ValueError, match="n_obs_steps must be >= 1"):
        observation_batch([first], n_obs_steps=0)


def test_predict_action_takes_it_and_names_it_for_raw_observations():
    env = make("relay_n", n_arms=3)
    obs, _ = env.reset(seed=0)
    agents = env.possible_agents
    shapes = {a: {k: tuple(s.shape) for k, s in env.observation_space(a).items()} for a in agents}
    cfg = PolicyConfig(method="latenttom_sl", agents=agents, edges=env.graph().edges.T.tolist(), obs_shapes=shapes,
                       action_dims={a: 3 for a in agents}, horizon=8, n_obs_steps=2, n_action_steps=4,
                       down_dims=(8, 16), num_inference_steps=2)
    policy = LatentToMPolicy(cfg).eval()
    actions = policy.predict_action(observation_batch([obs], cfg.n_obs_steps))
    assert actions["arm0"].shape == (1, 4, 3)
    with pytest.raises(ValueError, match=r"must be \[B, T, \.\.\.\].*observation_batch\(history\) stacks"):
        policy.predict_action(obs)
