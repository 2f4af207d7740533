"""What both robosuite scenes (lift2, handover2) share: a ``collect`` of 2 expert episodes and the
cameras of ``rgb`` mode. Skipped where robosuite is not installed (the ``sim`` extra)."""

import numpy as np
import pytest

pytest.importorskip("robosuite", reason="the robosuite scenes need robosuite (pip install -e '.[sim]')")

from sheafpolicy.envs import make  # noqa: E402

#: task -> (con/state size, what the expert's episode did to the object: first and last con/state -> bool)
SCENES = {
    "lift2": (19, lambda first, last: last[2] - first[2] > 0.09),  # the pot went up
    "handover2": (13, lambda first, last: last[2] - first[2] > 0.15 and last[1] - first[1] > 0.3),  # up, across to arm 1
}


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(SCENES))
def test_collect_two_episodes(tmp_path, task):
    from sheafpolicy.data import SequenceDataset
    from sheafpolicy.data.collect import collect

    con_size, moved = SCENES[task]
    buf = collect(task, 2, tmp_path / f"{task}.zarr", progress=False)
    assert buf.n_episodes == 2 and buf.attrs["expert"]["successes"] == 2
    assert set(buf.keys) == {"arm0/ego/eef", "arm1/ego/eef", "con/state", "arm0/action", "arm1/action"}
    assert buf.attrs["options"]["env_configuration"] == "parallel" and buf.attrs["control_hz"] == 20
    assert buf.attrs["obs_shapes"]["arm0"] == {"ego/eef": [8], "con/state": [con_size]}
    episode = buf.episode(1)
    assert episode["arm1/action"].shape[1] == 5 and np.abs(episode["arm1/action"]).max() <= 1.0
    assert moved(episode["con/state"][0], episode["con/state"][-1])
    ds = SequenceDataset(tmp_path / f"{task}.zarr", horizon=8, n_obs_steps=2, n_action_steps=4)
    assert ds[0]["action"]["arm1"].shape == (8, 5)


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(SCENES))
@pytest.mark.parametrize("obs_mode", ["rgb", "both"])
def test_image_modes_observe_both_cameras(task, obs_mode):
    env = make(task, obs_mode=obs_mode, image_size=16)
    obs, _ = env.reset(seed=0)
    for agent in env.agents:
        assert env.observation_space(agent).contains(obs[agent])
        assert ("con/state" in obs[agent]) == (obs_mode == "both")
    assert obs["arm0"]["con/camera_rgb"].shape == (16, 16, 3) and obs["arm0"]["con/camera_rgb"].std() > 5
    assert not np.array_equal(obs["arm0"]["ego/wrist_rgb"], obs["arm1"]["ego/wrist_rgb"])
    assert env.render().shape == (240, 320, 3)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(SCENES))
def test_state_mode_renders_the_same_camera_for_videos(task):
    """eval / reproduce record videos of state-mode runs: the state env renders agentview too."""
    state, both = make(task, render_size=(48, 64)), make(task, obs_mode="both", image_size=16, render_size=(48, 64))
    state.reset(seed=3)
    both.reset(seed=3)
    a, b = state.render(), both.render()
    assert a.shape == b.shape == (48, 64, 3) and a.std() > 5
    # the same view, up to the two renderers' settings (0.93 on lift2; an upside-down frame gives -0.11)
    assert np.corrcoef(a.mean(-1).ravel(), b.mean(-1).ravel())[0, 1] > 0.8
    state.close()
    both.close()
