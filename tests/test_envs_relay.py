"""relay_n: layout, spans, hand-offs (together, dropped, at the other point), partial views, expert."""

import numpy as np
import pytest

from sheafpolicy.envs import make, run_expert_episode
from sheafpolicy.envs import properties as P
from sheafpolicy.envs.relay import BOX_HALF, GRIP_GAP, SPAN_HALF, RelayExpert, side
from sheafpolicy.graph import AgentGraph

SEED = 900000


@pytest.mark.parametrize("n", [3, 4, 8])
def test_relay_builds_for_n_arms_and_reproduces(n):
    env = make("relay_n", n_arms=n)
    obs, _ = env.reset(seed=5)
    assert env.possible_agents == [f"arm{i}" for i in range(n)] and env.graph() == AgentGraph.chain(n)
    assert all(env.observation_space(a).contains(obs[a]) for a in env.possible_agents)
    assert obs["arm0"]["ego/eef"].shape == (5,) and obs["arm0"]["con/state"].shape == (5 + 3 * n,)
    assert env.action_space("arm0").shape == (3,) and env.holding.tolist() == [True] + [False] * (n - 1)
    actions = {a: np.array([0.5, 0.0, 0.0], np.float32) for a in env.agents}
    s1 = env.step(actions)[0]["arm0"]["con/state"]
    env.reset(seed=5)
    np.testing.assert_array_equal(env.step(actions)[0]["arm0"]["con/state"], s1)


def test_each_arm_reaches_only_its_span_so_no_arm_can_finish_alone():
    env = make("relay_n", n_arms=4, max_steps=60)
    env.reset(seed=0)
    for _ in range(40):  # arm 0 pushes east as far as it can, holding the box
        env.step({a: np.array([1.0, 0.0, 0.0 if a != "arm0" else 1.0], np.float32) for a in env.agents})
        if not env.agents:
            break
    assert env.scene.tips()[0][0] <= env.xs[0] + SPAN_HALF + 0.01 and env.holding[0]
    assert env.box_pos()[0] < env.xs[2] - SPAN_HALF  # short of arm 2's span: only arm 1 could take it on
    assert P.relay_one_arm_rate(3, 2, SEED).successes == 0


def test_the_box_stays_at_the_holders_tip_as_the_arm_turns():
    env = make("relay_n", n_arms=3)
    env.reset(seed=1)
    for _ in range(12):  # arm 0 carries the box 0.2 m along the line: its tool turns by ~40 degrees
        env.step({a: np.array([1.0 if a == "arm0" else 0.0, 0.0, 0.0], np.float32) for a in env.agents})
    tip = env.scene.tips()[0]
    held = tip - [0.0, side(0) * (BOX_HALF + GRIP_GAP), 0.0]
    assert env.box_pos()[0] > env.start_x + 0.15 and np.linalg.norm(env.box_pos() - held) < 0.006


def _expert_until_box_at_handoff(env, expert):
    """Run the expert until the box is at overlap 0's hand-off point, before arm 1 closes."""
    for _ in range(60):
        box = env.box_pos()
        if abs(box[0] - env.handoff_points(0)[expert.give[0]]) <= 0.006:
            return
        env.step(expert.act(env))
    raise AssertionError("the box never reached the hand-off point")


def test_a_giver_letting_go_before_the_receiver_holds_drops_the_box():
    env = make("relay_n", n_arms=3)
    env.reset(seed=2)
    expert = RelayExpert(np.random.default_rng(2))
    expert.reset(env)
    _expert_until_box_at_handoff(env, expert)
    actions = expert.act(env)
    actions["arm0"][-1], actions["arm1"][-1] = -1.0, -1.0  # arm 0 opens, arm 1 does not close
    _, _, done, _, infos = env.step(actions)
    assert done["arm0"] and infos["arm0"]["outcome"] == "dropped" and not env.agents


def test_a_receiver_at_the_other_handoff_point_stalls_the_relay():
    env = make("relay_n", n_arms=3)
    env.reset(seed=3)
    expert = RelayExpert(np.random.default_rng(3))
    expert.reset(env)
    expert.receive = 1 - expert.give  # the receivers wait at the other points
    while env.agents:
        _, _, _, _, infos = env.step(expert.act(env))
    assert infos["arm0"]["outcome"] == "stalled" and infos["arm0"]["handoffs"] == 0 and env.holding[0]


def test_closing_away_from_the_box_grasps_nothing():
    env = make("relay_n", n_arms=3)
    env.reset(seed=0)
    env.step({a: np.array([0.0, 0.0, 1.0], np.float32) for a in env.agents})  # everyone closes where it stands
    assert env.holding.tolist() == [True, False, False] and env.closed.all()


def test_partial_views_show_the_box_over_the_arms_span_and_the_chain_neighbours():
    env = make("relay_n", n_arms=4, con_view="partial")
    obs, _ = env.reset(seed=0)
    # con/state: box (3), goal (2), 4 tips (3 each), then flags: box, arm0..arm3
    flags = {a: obs[a]["con/state"][-5:] for a in env.possible_agents}
    assert flags["arm0"].tolist() == [1, 1, 1, 0, 0] and flags["arm3"].tolist() == [0, 0, 0, 1, 1]
    assert np.all(obs["arm3"]["con/state"][:3] == 0) and np.any(obs["arm3"]["con/state"][3:5] != 0)  # the goal is seen
    env = make("relay_n", n_arms=4, con_view="partial", graph="complete")
    assert env.reset(seed=0)[0]["arm3"]["con/state"][-4:].tolist() == [1, 1, 1, 1]  # every tip, still not the box


@pytest.mark.parametrize("options", [{"n_arms": 3}, {"n_arms": 4}, {"n_arms": 6},
                                     {"n_arms": 4, "action_mode": "absolute", "con_view": "local"},
                                     {"n_arms": 3, "con_view": "partial"}])
def test_expert_succeeds_on_a_seeded_sample(options):
    env = make("relay_n", **options)
    for seed in range(3):
        info = run_expert_episode(env, seed)
        assert info["success"] and info["handoffs"] == env.n_arms - 1, (seed, info)


@pytest.mark.slow
@pytest.mark.parametrize("n_arms", [12, 16])
def test_relay_expert_at_large_n(n_arms):
    assert P.expert_rate("relay_n", 2, SEED, n_arms=n_arms).successes == 2


def test_independent_handoff_points_miscoordinate():
    """Each pair agrees with probability 1/2, so the whole relay with probability 2^-(N-1)."""
    rate = P.relay_independent_rate(6, 6, SEED)
    assert rate.successes <= 1 and rate.outcomes.get("stalled", 0) >= 5
