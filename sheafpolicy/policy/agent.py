"""``AgentPolicy``: one agent of a ``LatentToMPolicy``, runnable alone (its own process or robot).

It holds copies of the agent's normaliser statistics, encoders, diffusion head, ToM predictors
and confidence predictor, and the sheaf's restriction maps; its only inputs from the other
agents are their consensus embeddings, received as messages::

    agent = policy.agent(0)
    h_ego, h_con = agent.encode(obs_0)                     # obs_0: {subkey: [B, n_obs_steps, ...]}
    h_con = agent.consensus_step(h_con, {1: h_con_from_1})  # optional SL round(s) (latenttom_sl)
    actions = agent.act(obs_0, h_con=h_con)                # [B, n_action_steps, A]
"""

from __future__ import annotations

import copy
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from sheafpolicy.nn.schedulers import make_noise_scheduler, move_scheduler, sample_with_scheduler
from sheafpolicy.nn.stacking import ModuleStack
from sheafpolicy.policy.config import PolicyConfig
from sheafpolicy.policy.consensus import local_consensus_step
from sheafpolicy.policy.observations import lowdim_condition, member_lowdim_keys, prepare_observation

__all__ = ["AgentPolicy"]


class AgentPolicy(nn.Module):
    """Agent ``index`` of a trained policy; build it with ``LatentToMPolicy.agent(i)``."""

    def __init__(self, cfg: PolicyConfig, index: int, normalizer, ego_encoder, con_encoder, head,
                 tom: Mapping[int, nn.Module] | None, shared_tom: nn.Module | None,
                 confidence_trunk: nn.Module | None, confidence_head: nn.Module | None, sheaf: nn.Module | None):
        super().__init__()
        self.cfg, self.index, self.name = cfg, index, cfg.agents[index]
        self.normalizer, self.ego_encoder, self.con_encoder, self.head = normalizer, ego_encoder, con_encoder, head
        self.tom = nn.ModuleDict({str(v): m for v, m in (tom or {}).items()})
        self.shared_tom = shared_tom
        self.confidence_trunk, self.confidence_head = confidence_trunk, confidence_head
        self.sheaf = sheaf
        self.neighbours = sheaf.graph.neighbors(index) if sheaf is not None else []
        self.scheduler = make_noise_scheduler(cfg.sampler, cfg.num_train_timesteps, clip_sample=cfg.clip_sample)

    @classmethod
    def from_policy(cls, policy, i: int | str) -> "AgentPolicy":
        cfg = policy.cfg
        if cfg.method == "cdp":
            raise ValueError("method 'cdp' is one centralized network; it has no per-agent module")
        index = cfg.agents.index(i) if isinstance(i, str) else int(i)
        if not 0 <= index < cfg.num_agents:
            raise ValueError(f"agent index {i} out of range for {cfg.num_agents} agents")
        name = cfg.agents[index]
        keys = {k: k for k in policy.normalizer.keys if k.startswith(f"{name}/")}
        tom, shared, trunk, head = None, None, None, None
        if policy.uses_tom:
            if isinstance(policy.tom, ModuleStack):
                tom = {v: policy.tom.member(p) for p, (u, v) in enumerate(policy.pair_list) if u == index}
            else:
                shared = copy.deepcopy(policy.tom)
            trunk = copy.deepcopy(policy.confidence_trunks[str(policy.con_dims[index])])
            head = policy.confidence_heads.member(index)
        return cls(
            cfg, index, policy.normalizer.subset(keys),
            policy.ego_encoders.member(index) if policy.ego_encoders is not None else None,
            policy.con_encoders.member(index), policy.heads.member(index),
            tom, shared, trunk, head, copy.deepcopy(policy.sheaf),
        ).to(policy.device).train(policy.training)

    @property
    def device(self) -> torch.device:
        return self.normalizer.fitted.device

    def _apply(self, fn, recurse: bool = True):
        """``to`` / ``cuda`` / ``cpu`` / ``half`` also carry the noise schedulers' tensors (to the new device)."""
        super()._apply(fn, recurse)
        for scheduler in (self.scheduler,):
            move_scheduler(scheduler, self.device)
        return self

    def _prepare(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        c = self.cfg
        return prepare_observation(obs, c.obs_shapes[self.name], self.normalizer, self.name, c.n_obs_steps,
                                   c.crop_fraction, self.training, self.device)

    def encode(self, obs: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``obs {subkey: [B, n_obs_steps, ...]}`` -> ``(h_ego [B, d_ego], h_con [B, d_con])`` (``h_ego`` is
        ``[B, 0]`` for ``ncddp``, whose whole embedding is the consensus one)."""
        return self._encode(self._prepare(obs))

    def _encode(self, p: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        if self.ego_encoder is None:
            h = self.con_encoder(dict(sorted(p.items())))
            return h.new_zeros(h.shape[0], 0), h
        part = lambda prefix: dict(sorted((k, x) for k, x in p.items() if k.startswith(prefix)))  # noqa: E731
        return self.ego_encoder(part("ego/")), self.con_encoder(part("con/"))

    def confidence(self, h_con: Tensor) -> Tensor:
        """:math:`c_u \\in (0, 1)`, ``[B]``."""
        if self.confidence_head is None:
            raise ValueError(f"method {self.cfg.method!r} has no confidence predictor")
        return torch.sigmoid(self.confidence_head(self.confidence_trunk(h_con))).squeeze(-1)

    def predict_neighbours(self, h_con: Tensor) -> dict[str, Tensor]:
        """The ToM estimates of each neighbour's ego embedding from this agent's consensus embedding."""
        if self.shared_tom is not None:
            return {self.cfg.agents[v]: self.shared_tom(h_con, self.index, v) for v in self.neighbours}
        if not len(self.tom):
            raise ValueError(f"method {self.cfg.method!r} has no ToM predictors")
        return {self.cfg.agents[int(v)]: m(h_con) for v, m in self.tom.items()}

    def consensus_step(self, h_con: Tensor, received: Mapping[int | str, Tensor], confidence_weighted: bool | None = None) -> Tensor:
        """One SL round with the neighbours' embeddings ``received {neighbour index or name: [B, d]}``;
        neighbours missing from ``received`` are skipped this round."""
        if self.sheaf is None:
            raise ValueError(f"method {self.cfg.method!r} has no sheaf")
        by_index = {self.cfg.agents.index(k) if isinstance(k, str) else int(k): m for k, m in received.items()}
        weighted = self.cfg.sl_confidence_weighted if confidence_weighted is None else confidence_weighted
        weight = 1.0 - self.confidence(h_con) if weighted else None
        return local_consensus_step(self.sheaf, self.index, h_con, by_index, self.cfg.sl_eta, weight)

    @torch.no_grad()
    def act(self, obs: Mapping[str, Tensor], h_con: Tensor | None = None, noise: Tensor | None = None,
            generator: torch.Generator | None = None, return_chunk: bool = False) -> Tensor:
        """Actions ``[B, n_action_steps, A]`` conditioned on ``[h_ego, h_con]``; ``h_con=None`` uses the
        agent's own consensus embedding (no communication)."""
        c = self.cfg
        prepared = self._prepare(obs)
        h_ego, own = self._encode(prepared)
        parts = [h_ego, own if h_con is None else h_con.to(own)]
        keys = member_lowdim_keys(c)[self.index]
        if c.raw_lowdim_to_head and keys:
            parts.append(lowdim_condition({self.name: prepared}, keys))
        cond = torch.cat(parts, dim=-1)
        shape = (cond.shape[0], c.horizon, c.action_dims[self.name])
        x = torch.randn(shape, generator=generator, device=self.device) if noise is None else noise.to(self.device).float()
        x = sample_with_scheduler(self.scheduler, lambda x, k: self.head(x, k, cond), x, c.num_inference_steps, generator)
        x = self.normalizer.unnormalize(f"{self.name}/action", x)
        start = c.n_obs_steps - 1
        return x if return_chunk else x[:, start : start + c.n_action_steps]
