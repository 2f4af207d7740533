"""Fixed-length training windows over a replay buffer (Diffusion Policy's sequence sampler).

A window of ``horizon`` steps may start ``n_obs_steps - 1`` steps before an episode and end
``n_action_steps - 1`` steps after it (Diffusion Policy's sampler), so the episode's last
``horizon - n_obs_steps - n_action_steps + 1`` steps are never a window's current observation;
with ``pad_to_end=True`` windows run on until the last step is one, every step of an episode
being the current observation of exactly one window. Observations outside the episode repeat
its edge frame.
Actions past the episode's end depend on the dataset's action mode (the store's
``options["action_mode"]``, ``"delta"`` when absent):

* ``"delta"`` (displacements): the hold action, zeros -- repeating the last displacement would
  teach the policy to keep moving after the task is done;
* ``"absolute"`` (target positions): the last action repeated, i.e. holding the last target;
* ``"relative"`` (targets as offsets from the measured tip): zeros, the tip's own position --
  repeating the last offset would keep pushing with the last force.

Actions before the start repeat the first action (Diffusion Policy's convention; they are never
executed). Item ``k``::

    {"obs":    {"arm0": {"ego/eef": [n_obs_steps, D], "con/state": [n_obs_steps, C], ...}, ...},
     "action": {"arm0": [horizon, A], ...}}

Low-dim observations and actions are float32 tensors; images (keys ending in ``rgb``) stay
uint8 ``[n_obs_steps, H, W, 3]``.  A shared ``con/<name>`` key is given to every agent.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch.utils.data import Dataset

from sheafpolicy.data.replay_buffer import ReplayBuffer

#: how a task's actions are read: displacements of the arm, target positions, or targets relative
#: to the measured tip (``sheafpolicy.envs.base.ACTION_MODES``; not imported, the data layer needs no simulator)
ACTION_MODES = ("delta", "absolute", "relative")
#: the modes whose hold / release action past an episode's end is zeros
ZERO_PADDED = ("delta", "relative")


def action_mode(meta: dict) -> str:
    """The action mode of a dataset from its store attributes (``"delta"`` when not recorded)."""
    mode = (meta.get("options") or {}).get("action_mode", "delta")
    if mode not in ACTION_MODES:
        raise ValueError(f"dataset action_mode must be one of {ACTION_MODES}, got {mode!r}")
    return mode


def _agent_keys(keys: list[str], agent: str) -> dict[str, str]:
    """Observation subkey -> store key for ``agent`` (its own keys, then the shared ``con/``)."""
    own = {k[len(agent) + 1:]: k for k in keys if k.startswith(agent + "/") and not k.endswith("/action")}
    shared = {k: k for k in keys if k.startswith("con/") and k not in own}
    return {**shared, **own}


class SequenceDataset(Dataset):
    """``torch`` dataset of windows (see the module docstring); loads the store into memory."""

    def __init__(self, path_or_buffer: str | os.PathLike | ReplayBuffer, horizon: int, n_obs_steps: int,
                 n_action_steps: int, agents: list[str] | None = None, pad_to_end: bool = False):
        buf = path_or_buffer if isinstance(path_or_buffer, ReplayBuffer) else ReplayBuffer.open(path_or_buffer)
        if not (horizon >= 1 and 1 <= n_obs_steps <= horizon and 1 <= n_action_steps
                and n_obs_steps - 1 + n_action_steps <= horizon):
            raise ValueError(
                f"need 1 <= n_obs_steps <= horizon and n_obs_steps - 1 + n_action_steps <= horizon, "
                f"got horizon={horizon}, n_obs_steps={n_obs_steps}, n_action_steps={n_action_steps}")
        if buf.n_episodes == 0:
            raise ValueError(f"{buf.path}: the replay buffer has no complete episode")
        stored_agents = list(buf.attrs.get("agents", []))
        agents = list(agents) if agents is not None else stored_agents
        unknown = set(agents) - set(stored_agents)
        if unknown or not agents:
            raise ValueError(f"agents {sorted(unknown) or agents} not in the store (it has {stored_agents})")
        self.buffer, self.agents = buf, agents
        self.horizon, self.n_obs_steps, self.n_action_steps = horizon, n_obs_steps, n_action_steps
        self.pad_to_end = pad_to_end
        self.obs_keys = {a: _agent_keys(buf.keys, a) for a in agents}
        needed = {k for a in agents for k in self.obs_keys[a].values()} | {f"{a}/action" for a in agents}
        self.arrays = {k: buf.array(k) for k in needed}
        self.action_mode = action_mode(buf.attrs)
        self.indices, self.past_end = self._window_indices(buf.episode_ends)

    def _window_indices(self, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[N, horizon]`` store rows of every window (edge rows repeated as padding) and the
        ``[N, horizon]`` mask of the steps past the episode's end."""
        pad_before = self.n_obs_steps - 1
        pad_after = self.horizon - self.n_obs_steps if self.pad_to_end else self.n_action_steps - 1
        rows, past = [], []
        starts = np.concatenate([[0], ends[:-1]])
        offsets = np.arange(self.horizon)
        for s, e in zip(starts, ends):
            first = np.arange(s - pad_before, e - self.horizon + pad_after + 1)
            if len(first) == 0:  # an episode shorter than the window: one padded window
                first = np.array([s - pad_before])
            unclipped = first[:, None] + offsets[None]
            rows.append(np.clip(unclipped, s, e - 1))
            past.append(unclipped >= e)
        return np.concatenate(rows).astype(np.int64), np.concatenate(past)

    def __len__(self) -> int:
        return len(self.indices)

    @staticmethod
    def _tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x if x.dtype == np.uint8 else x.astype(np.float32)))

    def __getitem__(self, k: int) -> dict:
        rows = self.indices[k]
        obs_rows = rows[: self.n_obs_steps]
        return {
            "obs": {a: {sub: self._tensor(self.arrays[key][obs_rows]) for sub, key in self.obs_keys[a].items()}
                    for a in self.agents},
            "action": {a: self._action_window(a, k) for a in self.agents},
        }

    def _action_window(self, agent: str, k: int) -> torch.Tensor:
        actions = self.arrays[f"{agent}/action"][self.indices[k]].astype(np.float32)
        if self.action_mode in ZERO_PADDED:
            actions[self.past_end[k]] = 0.0  # hold still (delta) or let go (relative) after the episode's end
        return self._tensor(actions)

    def normalizer_data(self) -> dict:
        """Every step of every episode, in the nesting of an item: ``[T_total, ...]`` tensors. For
        zero-padded actions (``ZERO_PADDED``) a zero row is appended: the padding is a training
        target, so the action range must contain it."""
        actions = {a: self.arrays[f"{a}/action"] for a in self.agents}
        if self.action_mode in ZERO_PADDED:
            actions = {a: np.concatenate([x, np.zeros_like(x[:1])]) for a, x in actions.items()}
        return {
            "obs": {a: {sub: self._tensor(self.arrays[key]) for sub, key in self.obs_keys[a].items()}
                    for a in self.agents},
            "action": {a: self._tensor(x) for a, x in actions.items()},
        }

    def meta(self) -> dict:
        """The store's attributes: task, options, agents, edges, obs_shapes, action_dims, expert stats."""
        return self.buffer.attrs
