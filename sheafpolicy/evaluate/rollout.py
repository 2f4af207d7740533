"""Seeded closed-loop episodes of a policy in PettingZoo envs, with faults injected, one at a
time or several in lockstep.

Per control step ``t`` of an episode (Diffusion Policy's receding horizon)::

    seen_t  = faults.observe(obs_t)                      # noise on con/*, then delay
    history = last n_obs_steps of seen (the first frame repeated at the start)
    if the action queue is empty: queue = policy.predict_action(history, noise=x0)[:, :n_action_steps]
    action_t = faults.act(t, queue.pop(0), hold)          # frozen arms hold still
    obs_{t+1}, ..., info = env.step(action_t)

Episode ``i`` with seed ``s_i`` draws its initial samples ``x0`` from its own generator seeded with
``s_i``, so running K episodes in lockstep -- K envs, one batched ``predict_action`` for all
episodes that need a new chunk at a control step (:func:`run_episodes`) -- draws the same noise
as running them one by one (:func:`run_episode` is the case K = 1). With a deterministic sampler
(DDIM) the per-episode results then agree; batched matmuls round differently from batch-1 ones
(about 1e-6 in the actions), which is all that differs. Message drops are drawn per episode and
per message, which a batched call cannot do, so such episodes run one at a time.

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
from sheafpolicy.policy.observations import observation_batch

__all__ = ["EpisodeRun", "hold_action", "lockstep_exact", "message_hook", "outcome_class", "run_episode", "run_episodes",
           "stack_history"]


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
    agents = list(history)
    steps = len(history[agents[0]])
    return observation_batch([{a: history[a][t] for a in agents} for t in range(steps)])


class EpisodeRun:
    """The state of one seeded episode between control steps (module docstring): the env, its
    fault injector, observation history, action queue and its own noise generator."""

    def __init__(self, env: Any, seed: int, n_obs_steps: int, n_action_steps: int,
                 faults: dict[str, AgentFaults] | None = None, record: bool = False):
        self.env, self.seed, self.n_action_steps, self.record = env, seed, n_action_steps, record
        self.obs, _ = env.reset(seed=seed)
        self.agents = list(env.possible_agents)
        self.faults = faults or {agent: AgentFaults() for agent in self.agents}
        self.injector = FaultInjector(self.faults, np.random.default_rng([seed, 1]))
        hold_action(env, self.agents[0])  # an env that cannot hold an arm still fails here, not mid-episode
        self.history: dict[str, deque] = {agent: deque(maxlen=n_obs_steps) for agent in self.agents}
        self.queue: list[dict[str, np.ndarray]] = []
        self.generator = torch.Generator().manual_seed(seed)  # this episode's sampling noise
        self.frames = [env.render()] if record else []
        self.info: dict[str, Any] = {}
        self.t = 0

    @property
    def done(self) -> bool:
        return not self.env.agents

    def observe(self) -> None:
        """What each agent sees now goes into its history (the first frame fills it at the start)."""
        seen = self.injector.observe(self.obs)
        for agent in self.agents:
            if not self.history[agent]:
                self.history[agent].extend([seen[agent]] * self.history[agent].maxlen)
            else:
                self.history[agent].append(seen[agent])

    def initial_noise(self, policy: Any) -> dict[str, torch.Tensor] | None:
        """``{agent: [1, horizon, A]}`` from this episode's generator (None for a policy without
        ``cfg.horizon`` / ``cfg.action_dims``, which samples nothing)."""
        cfg = policy.cfg
        if not (hasattr(cfg, "horizon") and hasattr(cfg, "action_dims")):
            return None
        return {a: torch.randn(1, cfg.horizon, cfg.action_dims[a], generator=self.generator) for a in cfg.agents}

    def plan(self, chunk: dict[str, torch.Tensor], row: int) -> None:
        """Queue row ``row`` of a predicted chunk ``{agent: [B, n_action_steps, A]}``."""
        self.queue = [{a: chunk[a][row, k].cpu().numpy().astype(np.float32) for a in self.agents}
                      for k in range(self.n_action_steps)]

    def step(self) -> None:
        # what holds an arm still now (zeros for displacement actions, the current command for targets)
        hold = {agent: hold_action(self.env, agent) for agent in self.agents}
        actions = self.injector.act(self.t, self.queue.pop(0), hold)
        self.obs, _, _, _, infos = self.env.step(actions)
        self.info = infos[self.agents[0]]
        self.t += 1
        if self.record:
            self.frames.append(self.env.render())

    def result(self) -> tuple[dict[str, Any], list[np.ndarray]]:
        row = {"seed": self.seed, "steps": self.t, **{k: _plain(v) for k, v in self.info.items()}}
        row["outcome"] = outcome_class(self.info)
        row["faults"] = format_faults(self.faults)
        return row, self.frames


def lockstep_exact(policy_config: Any, faults: dict[str, AgentFaults] | None) -> bool:
    """Whether episodes of this policy and fault plan give the same per-episode results batched as
    one by one: a deterministic sampler (DDIM), low-dim observations and no message drops."""
    lowdim = not any(k.endswith("rgb") for shapes in policy_config.obs_shapes.values() for k in shapes)
    drops = any(f.drop > 0 for f in (faults or {}).values())
    return policy_config.sampler == "ddim" and lowdim and not drops


def run_episodes(
    envs: list[Any],
    policy: Any,
    seeds: list[int],
    n_obs_steps: int,
    n_action_steps: int,
    faults: dict[str, AgentFaults] | None = None,
    record: bool = False,
) -> list[tuple[dict[str, Any], list[np.ndarray]]]:
    """Episode ``seeds[i]`` in ``envs[i]``, all in lockstep; ``(row of metrics, frames if record)`` each.

    ``seed`` fixes the env's initial state, the policy's sampling noise and the faults' draws.
    """
    if len(envs) != len(seeds) or not seeds:
        raise ValueError(f"run_episodes needs one env per seed, got {len(envs)} envs for {len(seeds)} seeds")
    runs = [EpisodeRun(env, seed, n_obs_steps, n_action_steps, faults, record) for env, seed in zip(envs, seeds)]
    if len(runs) > 1 and runs[0].injector.drops_messages:
        raise ValueError("message drops are drawn per episode and message; run such episodes one at a time")
    if hasattr(policy, "reset"):
        policy.reset()  # forget the previous episode's consensus messages
    with torch.no_grad():
        while active := [r for r in runs if not r.done]:
            for r in active:
                r.observe()
            planning = [r for r in active if not r.queue]
            if planning:
                histories = [stack_history(r.history) for r in planning]
                obs = {a: {k: torch.cat([h[a][k] for h in histories]) for k in histories[0][a]} for a in histories[0]}
                kwargs = _message_kwargs(policy, planning[0].injector, planning[0].agents)
                noise = [r.initial_noise(policy) for r in planning]
                if noise[0] is not None:
                    kwargs["noise"] = {a: torch.cat([x[a] for x in noise]) for a in noise[0]}
                chunk = policy.predict_action(obs, **kwargs)
                for row, r in enumerate(planning):
                    r.plan(chunk, row)
            for r in active:
                r.step()
    return [r.result() for r in runs]


def run_episode(
    env: Any,
    policy: Any,
    seed: int,
    n_obs_steps: int,
    n_action_steps: int,
    faults: dict[str, AgentFaults] | None = None,
    record: bool = False,
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """One episode (:func:`run_episodes` with K = 1); returns ``(row of metrics, rendered frames if record)``."""
    return run_episodes([env], policy, [seed], n_obs_steps, n_action_steps, faults, record)[0]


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
