r"""The agents' consensus embeddings over an episode, before and after sheaf-Laplacian consensus.

For each decision of one seeded episode, every agent ``u`` encodes its own observation,
:math:`h_u^{con} = \mathrm{encode}_u(o_u)` (``AgentPolicy.encode``), and the SL rounds give
:math:`h \leftarrow h - \eta L_F h` (``LatentToMPolicy.exchange``, ``sl_steps`` rounds). The
figure projects both sets on the same two principal axes (PCA of all of them together), one
trajectory per agent, as in the paper's figure 1: agreeing agents' trajectories lie close.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from sheafpolicy.evaluate.plots import plt, save_figure
from sheafpolicy.evaluate.rollout import run_episode

__all__ = ["consensus_embeddings", "plot_consensus_pca"]


class _RecordingPolicy:
    """Forwards ``predict_action`` and keeps every observation batch it was given."""

    def __init__(self, policy: Any):
        self.policy, self.cfg, self.observations = policy, policy.cfg, []

    def reset(self) -> None:
        self.policy.reset()

    def predict_action(self, obs, **kwargs):
        self.observations.append(obs)
        return self.policy.predict_action(obs, **kwargs)


@torch.no_grad()
def consensus_embeddings(policy: Any, env: Any, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    """``(before [D, N, d], after [D, N, d] or None)`` over the ``D`` decisions of one episode.

    ``after`` is None for methods without a sheaf (``cdp``, ``nddp``). Needs equal ``con_dim``s.
    """
    if policy.cfg.method == "cdp":
        raise ValueError("cdp has one centralized embedding, not one per agent")
    recorder = _RecordingPolicy(policy)
    run_episode(env, recorder, seed, policy.cfg.n_obs_steps, policy.cfg.n_action_steps)
    members = [policy.agent(i) for i in range(policy.cfg.num_agents)]
    before, after = [], []
    for obs in recorder.observations:
        h_con = [m.encode(obs[m.name])[1] for m in members]
        before.append(torch.cat(h_con).cpu().numpy())
        if policy.sheaf is not None:
            after.append(torch.cat(policy.exchange(h_con)).cpu().numpy())
    return np.stack(before), (np.stack(after) if after else None)


def plot_consensus_pca(before: np.ndarray, after: np.ndarray | None, agents: list[str], path: str | Path,
                       title: str = "") -> Path:
    """Two panels (before / after SL) of the embeddings ``[D, N, d]`` on their two principal axes."""
    stacks = [before] + ([after] if after is not None else [])
    flat = np.concatenate([s.reshape(-1, s.shape[-1]) for s in stacks])
    mean = flat.mean(0)
    _, _, vt = np.linalg.svd(flat - mean, full_matrices=False)
    axes_2d = vt[:2].T  # [d, 2]
    fig, panels = plt.subplots(1, len(stacks), figsize=(5 * len(stacks), 4.2), squeeze=False, sharex=True, sharey=True)
    for ax, stack, name in zip(panels[0], stacks, ("before consensus", "after SL consensus")):
        for i, agent in enumerate(agents):
            xy = (stack[:, i] - mean) @ axes_2d
            ax.plot(xy[:, 0], xy[:, 1], marker=".", label=agent)
            ax.scatter(xy[:1, 0], xy[:1, 1], marker="o", s=60, edgecolors="k", zorder=3)
        ax.set(title=f"{title} {name}".strip(), xlabel="PC 1", ylabel="PC 2")
        ax.legend()
    return save_figure(fig, path)
