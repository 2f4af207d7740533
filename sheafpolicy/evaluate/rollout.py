"""One seeded closed-loop episode of a policy in a PettingZoo env, with faults injected.

Per control step ``t`` (Diffusion Policy's receding horizon)::

    seen_t  = faults.observe(obs_t)                      # noise on con/*, then delay
    history = last n_obs_steps of seen (the first frame repeated at the start)
    if the action queue is empty: queue = policy.predict_action(history)[:, :n_action_steps]
    action_t = faults.act(t, queue.pop(0), hold)          # frozen arms hold still
    obs_{t+1}, ..., info = env.step(action_t)

The episode's outcome is the env's last ``info`` (its ``metrics()``), plus ``steps`` and an
``outcome`` class: the env's own ``outcome`` when it reports one (pouring: FS/NR/SO/AC/CF),
else ``success`` / ``collision`` / ``fail``.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import torch

from sheafpolicy.evaluate.faults import AgentFaults, FaultInjector, format_faults

__all__ = ["hold_action", "message_hook", "outcome_class", "run_episode", "stack_history"]


def hold_action(env: Any, agent: str) -> np.ndarray:
    """The action that keeps ``agent``'s arm still: the env's ``hold_action``, else zeros for
    displacement actions (``env.action_mode == "delta"``, the default)."""
    if hasattr(env, "hold_action"):
        return np.asarray(env.hold_action(agent), dtype=np.float32)
    if getattr(env, "action_mode", "delta") != "delta":
        raise ValueError(f"env {getattr(env, 'name', env)!r} acts with {env.action_mode!r} actions, so holding still "
                         "needs env.hold_action(agent) (zeros hold only displacement actions)")
    return np.zeros(env.action_space(agent).shape, dtype=np.float32)


def outcome_class(metrics: dict[str, Any]) -> str:
    if "outcome" in metrics:
        return str(metrics["outcome"])
    if metrics.get("success"):
        return "success"
    if metrics.get("arm_collision"):
        return "collision"
    return "fail"


def stack_history(history: dict[str, deque]) -> dict[str, dict[str, torch.Tensor]]:
    """``{agent: deque of obs dicts}`` -> ``{agent: {key: [1, n_obs_steps, ...]}}`` (images stay uint8)."""
    batch = {}
    for agent, frames in history.items():
        batch[agent] = {
            key: torch.from_numpy(np.stack([frame[key] for frame in frames]))[None] for key in frames[0]
        }
    return batch


def run_episode(
    env: Any,
    policy: Any,
    seed: int,
    n_obs_steps: int,
    n_action_steps: int,
    faults: dict[str, AgentFaults] | None = None,
    record: bool = False,
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Run one episode; returns ``(row of metrics, rendered frames if record)``.

    ``seed`` fixes the env's initial state, the policy's sampling noise and the faults' draws.
    """
    torch.manual_seed(seed)
    if hasattr(policy, "reset"):
        policy.reset()  # forget the previous episode's consensus messages
    obs, _ = env.reset(seed=seed)
    agents = list(env.possible_agents)
    faults = faults or {agent: AgentFaults() for agent in agents}
    injector = FaultInjector(faults, np.random.default_rng([seed, 1]))
    hold = {agent: hold_action(env, agent) for agent in agents}
    history: dict[str, deque] = {agent: deque(maxlen=n_obs_steps) for agent in agents}
    queue: list[dict[str, np.ndarray]] = []
    frames = [env.render()] if record else []
    info: dict[str, Any] = {}
    t = 0
    with torch.no_grad():
        while env.agents:
            seen = injector.observe(obs)
            for agent in agents:
                if not history[agent]:
                    history[agent].extend([seen[agent]] * n_obs_steps)
                else:
                    history[agent].append(seen[agent])
            if not queue:
                chunk = policy.predict_action(stack_history(history), **_message_kwargs(policy, injector, agents))
                queue = [
                    {agent: chunk[agent][0, k].cpu().numpy().astype(np.float32) for agent in agents}
                    for k in range(n_action_steps)
                ]
            actions = injector.act(t, queue.pop(0), hold)
            obs, _, _, _, infos = env.step(actions)
            info = infos[agents[0]]
            t += 1
            if record:
                frames.append(env.render())
    row = {"seed": seed, "steps": t, **{k: _plain(v) for k, v in info.items()}}
    row["outcome"] = outcome_class(info)
    row["faults"] = format_faults(faults)
    return row, frames


def _plain(value: Any) -> Any:
    if isinstance(value, (np.generic,)):
        return value.item()
    return value


def message_hook(injector: FaultInjector, agents: list[str]):
    """A ``LatentToMPolicy`` message hook that keeps message ``u -> v`` only if it reaches ``agents[v]``."""

    def hook(round_index: int, messages: dict[tuple[int, int], torch.Tensor]) -> dict[tuple[int, int], torch.Tensor]:
        return {(u, v): m for (u, v), m in messages.items() if injector.deliver(agents[v])}

    return hook


def _message_kwargs(policy: Any, injector: FaultInjector, agents: list[str]) -> dict[str, Any]:
    """``message_hook=`` for ``predict_action`` when messages can be dropped (policies that exchange them)."""
    if injector.drops_messages and hasattr(policy, "exchange"):
        return {"message_hook": message_hook(injector, agents)}
    return {}
