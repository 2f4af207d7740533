"""Policy <-> run: build a policy for a dataset and a run config, rebuild one from a checkpoint.

The policy's task fields (agents, edges, observation shapes, action sizes) come from the
dataset's meta; ``config.method`` and ``config.policy`` (overrides of ``PolicyConfig`` fields,
on top of the preset ``config.policy_preset``) give the rest. A checkpoint stores
``policy_config`` (``PolicyConfig.to_dict()``) and the dataset meta, so evaluation rebuilds the
network and the env without the training command.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from sheafpolicy.graph import AgentGraph
from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.train.checkpoint import latest_checkpoint, load_checkpoint
from sheafpolicy.train.config import TrainConfig

__all__ = ["TASK_FIELDS", "build_policy", "load_policy", "policy_window", "task_fields"]

#: PolicyConfig fields that the dataset and the method fix; ``policy.<field>`` cannot override them.
TASK_FIELDS = ("method", "agents", "edges", "obs_shapes", "action_dims")


def policy_window(config: TrainConfig) -> dict[str, int]:
    """``horizon``, ``n_obs_steps``, ``n_action_steps`` of the run (overrides, else PolicyConfig defaults)."""
    defaults = {f.name: f.default for f in dataclasses.fields(PolicyConfig)}
    return {k: int(config.policy.get(k, defaults[k])) for k in ("horizon", "n_obs_steps", "n_action_steps")}


def task_fields(meta: dict[str, Any]) -> dict[str, Any]:
    """The PolicyConfig task fields from a dataset's meta (edges: meta's, else the complete graph)."""
    agents = list(meta["agents"])
    edges = meta.get("edges")
    if edges is None:
        edges = AgentGraph.complete(len(agents)).edges.T.tolist() if len(agents) > 1 else []
    return dict(
        agents=agents,
        edges=[list(map(int, e)) for e in edges],
        obs_shapes={a: {k: tuple(s) for k, s in meta["obs_shapes"][a].items()} for a in agents},
        action_dims={a: int(meta["action_dims"][a]) for a in agents},
    )


def build_policy(config: TrainConfig, meta: dict[str, Any]) -> LatentToMPolicy:
    """A fresh policy for ``config.method`` on the dataset described by ``meta``."""
    fixed = sorted(set(config.policy) & set(TASK_FIELDS))
    if fixed:
        raise ValueError(f"policy.{fixed[0]} is set by the dataset or --method and cannot be overridden")
    policy_config = PolicyConfig.from_preset(
        config.policy_preset, method=config.method, **task_fields(meta), **config.policy
    )
    return LatentToMPolicy(policy_config)


def load_policy(path: str | Path, use_ema: bool = True) -> tuple[LatentToMPolicy, dict[str, Any]]:
    """Rebuild the policy of a run directory (newest checkpoint) or checkpoint directory.

    use_ema: load the EMA weights when the checkpoint has them (what evaluation should use).
    Returns ``(policy in eval mode, checkpoint state)``.
    """
    tensors, state = load_checkpoint(latest_checkpoint(path))
    policy = LatentToMPolicy(PolicyConfig.from_dict(state["policy_config"]))
    if use_ema and "ema" in tensors:
        prefix = "model."
        weights = {k[len(prefix):]: v for k, v in tensors["ema"].items() if k.startswith(prefix)}
    else:
        weights = tensors["model"]
    policy.load_state_dict(weights, strict=True)
    return policy.eval(), state
