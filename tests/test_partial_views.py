"""con_view="partial": the local view masked by what each arm sees, one flag per field group."""

import numpy as np
import pytest

from sheafpolicy.envs import make, make_expert
from sheafpolicy.envs.base import view_groups


@pytest.mark.parametrize("task,options", [
    ("pusht2", {}), ("pour2", {"n_beans": 4}), ("transport_n", {"n_arms": 5}), ("relay_n", {"n_arms": 4}),
])
def test_partial_is_the_local_view_masked_with_one_flag_per_group(task, options):
    local, partial = make(task, con_view="local", **options), make(task, con_view="partial", **options)
    lo, _ = local.reset(seed=4)
    po, _ = partial.reset(seed=4)
    fields = partial.con_fields()
    groups = view_groups(fields)
    assert groups[-partial.n_arms:] == [f"arm{i}" for i in range(partial.n_arms)]
    for i, agent in enumerate(partial.possible_agents):
        full, seen = lo[agent]["con/state"], po[agent]["con/state"]
        flags = seen[len(full):]
        assert len(flags) == len(groups) and set(np.unique(flags)) <= {0.0, 1.0}
        assert partial.observation_space(agent)["con/state"].shape == (len(full) + len(groups),)
        visible = dict(zip(groups, flags.astype(bool)))
        assert visible[f"arm{i}"]  # an arm always sees its own tip
        start = 0
        for f in fields:
            part = slice(start, start + f.size())
            expected = full[part] if f.group is None or visible[f.group] else np.zeros(f.size(), np.float32)
            np.testing.assert_array_equal(seen[part], expected, err_msg=f"{agent} {f.group}")
            start += f.size()
        np.testing.assert_array_equal(po[agent]["ego/eef"], lo[agent]["ego/eef"])  # ego views are whole


def test_the_tips_seen_follow_the_graph():
    for graph, neighbours_of_0 in (("chain", {1}), ("ring", {1, 4}), ("star", {1, 2, 3, 4}), ("complete", {1, 2, 3, 4})):
        env = make("transport_n", n_arms=5, con_view="partial", graph=graph)
        flags = env.reset(seed=0)[0]["arm0"]["con/state"][-5:]
        assert set(np.flatnonzero(flags)) == {0} | neighbours_of_0, graph


def test_the_box_comes_into_view_as_it_is_passed_along():
    env = make("relay_n", n_arms=4, con_view="partial")
    obs, _ = env.reset(seed=1)
    expert = make_expert(env, 1)
    expert.reset(env)
    seen = {a: [] for a in env.possible_agents}
    while env.agents:
        for a in env.possible_agents:
            seen[a].append(obs[a]["con/state"][-5])  # the box's flag
        obs, _, _, _, infos = env.step(expert.act(env))
    assert infos["arm0"]["success"]
    assert seen["arm0"][0] == 1 and seen["arm0"][-1] == 0  # the box leaves arm 0's view
    assert seen["arm3"][0] == 0 and seen["arm3"][-1] == 1  # and comes into arm 3's
    assert all(min(s) == 0 for s in seen.values())  # nobody sees it all the way: the relay carries what one arm can't see


def test_partial_views_take_noise_and_dropout_and_are_stored_per_agent(tmp_path):
    from sheafpolicy.data import ReplayBuffer
    from sheafpolicy.data.collect import collect

    env = make("relay_n", n_arms=3, con_view="partial", con_noise=0.01, con_dropout=0.2)
    assert env.reset(seed=0)[0]["arm0"]["con/state"].shape == (5 + 9 + 4,)
    collect("relay_n", 1, tmp_path / "r.zarr", options={"n_arms": 3, "con_view": "partial"}, progress=False)
    buf = ReplayBuffer.open(tmp_path / "r.zarr")
    assert buf.attrs["con_view"] == "partial" and buf.attrs["graph"] == "chain"
    assert all(buf.attrs["obs_shapes"][f"arm{i}"]["con/state"] == [18] for i in range(3))
