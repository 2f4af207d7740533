"""A trained run -> ``(policy, env, checkpoint state)``: the env is the dataset's task and options."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["load_run", "make_env_for"]


def make_env_for(meta: dict[str, Any], **overrides: Any):
    """The env a dataset was collected in (``meta["task"]``, ``meta["options"]``), options overridden."""
    from sheafpolicy.envs import make

    return make(meta["task"], **{**meta.get("options", {}), **overrides})


def load_run(path: str | Path, use_ema: bool = True, env_overrides: dict[str, Any] | None = None, device: str = "cpu",
             consensus_at_inference: bool = False, sl_eta: float | str | None = None):
    """Load the newest checkpoint of a run (or a checkpoint directory) onto ``device`` and make its env
    (the simulator runs on the CPU whatever the policy's device); ``consensus_at_inference``: a
    ``latenttom`` run as ``latenttom_sl``, with SL's step ``sl_eta`` (``load_policy``'s)."""
    from sheafpolicy.train.build import load_policy

    policy, state = load_policy(path, use_ema=use_ema, device=device, consensus_at_inference=consensus_at_inference,
                                 sl_eta=sl_eta)
    env = make_env_for(state["dataset_meta"], **(env_overrides or {}))
    return policy, env, state
