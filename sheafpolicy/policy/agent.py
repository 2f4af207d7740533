"""``AgentPolicy``: one agent of a ``LatentToMPolicy``, runnable alone (its own process or robot).

It holds copies of the agent's normaliser statistics, encoders, diffusion head, ToM predictors
and confidence predictor, and the restriction maps of its own edges (``CellularSheaf.star``);
its only inputs from the other agents are their consensus embeddings, received as messages::

    agent = policy.agent(0)
    h_ego, h_con = agent.encode(obs_0)                     # obs_0: {subkey: [B, n_obs_steps, ...]}
    w = agent.consensus_weight(h_con)                      # [B], or None (sl_confidence_weighted off)
    h_new = agent.consensus_step(h_con, {1: h_con_from_1}, w)  # SL round(s) (latenttom_sl)
    actions = agent.act(obs_0, h_con=h_new, h_ego=h_ego)   # [B, n_action_steps, A]

``AgentPolicy.build(cfg, i)`` makes the same modules untrained, from the config alone (nothing of
the other agents' networks is built), for ``load_state_dict`` of exported weights
(``sheafpolicy.deploy.artifacts``).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from sheafpolicy.nn.normalizer import Normalizer, is_image_key
from sheafpolicy.nn.schedulers import make_noise_scheduler, move_scheduler, sample_with_scheduler
from sheafpolicy.nn.stacking import ModuleStack
from sheafpolicy.policy.config import TOM_METHODS, PolicyConfig
from sheafpolicy.policy.consensus import local_consensus_step
from sheafpolicy.policy.modules import SharedToMPredictor, confidence_trunk, tom_predictor
from sheafpolicy.policy.observations import lowdim_condition, member_lowdim_keys, prepare_observation

__all__ = ["AgentPolicy"]


def _neighbours(cfg: PolicyConfig, index: int) -> list[int]:
    """Sorted graph neighbours of agent ``index`` in ``cfg.edges``."""
    return sorted({v for u, v in cfg.edges if u == index} | {u for u, v in cfg.edges if v == index})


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

    @staticmethod
    def _index(cfg: PolicyConfig, i: int | str) -> int:
        if cfg.method == "cdp":
            raise ValueError("method 'cdp' is one centralized network; it has no per-agent module")
        if isinstance(i, str) and i not in cfg.agents:
            raise ValueError(f"unknown agent {i!r}; agents are {cfg.agents}")
        index = cfg.agents.index(i) if isinstance(i, str) else int(i)
        if not 0 <= index < cfg.num_agents:
            raise ValueError(f"agent index {i} out of range for {cfg.num_agents} agents")
        return index

    @classmethod
    def from_policy(cls, policy, i: int | str) -> "AgentPolicy":
        """Agent ``i``'s copies; ``sl_eta="auto"`` is resolved to the whole sheaf's step here (an
        agent holds only its own edges' maps, too little to find the step alone)."""
        cfg = policy.cfg
        if cfg.sl_eta == "auto" and policy.sheaf is not None:
            cfg = dataclasses.replace(cfg, sl_eta=policy.consensus_eta())
        index = cls._index(cfg, i)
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
            tom, shared, trunk, head, policy.sheaf.star(index) if policy.sheaf is not None else None,
        ).to(policy.device).train(policy.training)

    @classmethod
    def build(cls, cfg: PolicyConfig, i: int | str) -> "AgentPolicy":
        """Agent ``i``'s modules for ``cfg``, untrained (on the CPU, in eval mode): the structure that
        ``load_state_dict`` of a ``policy.agent(i).state_dict()`` fills. The other agents' encoders
        and heads are only laid out on the meta device (no memory), never built."""
        from sheafpolicy.policy.policy import WHOLE_EMBEDDING_METHODS, _embedding_dims, _head_widths, _member_networks, _sheaf

        index = cls._index(cfg, i)
        name = cfg.agents[index]
        with torch.device("meta"):
            ego, con, heads = _member_networks(cfg, _head_widths(cfg))
        ego_dims, con_dims = _embedding_dims(cfg, cfg.method not in WHOLE_EMBEDDING_METHODS)
        own = lambda modules: modules[index].to_empty(device="cpu") if modules is not None else None  # noqa: E731
        normalizer = Normalizer({f"{name}/{k}": s[0] for k, s in cfg.obs_shapes[name].items() if not is_image_key(k)}
                                | {f"{name}/action": cfg.action_dims[name]})
        tom, shared, trunk, head = None, None, None, None
        if cfg.method in TOM_METHODS:
            if cfg.tom_predictor == "per_edge":
                tom = {v: tom_predictor(con_dims[index], cfg.tom_hidden, ego_dims[v]) for v in _neighbours(cfg, index)}
            else:
                shared = SharedToMPredictor(cfg.num_agents, con_dims[0], cfg.tom_hidden, ego_dims[0])
            trunk = confidence_trunk(con_dims[index], cfg.confidence_hidden)
            head = nn.Linear(cfg.confidence_hidden, 1)
        sheaf = _sheaf(cfg)
        return cls(cfg, index, normalizer, own(ego), own(con), own(heads), tom, shared, trunk, head,
                   sheaf.star(index) if sheaf is not None else None).eval()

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

    def consensus_weight(self, h_con: Tensor) -> Tensor | None:
        """The step scale :math:`w_u = 1 - c_u` ``[B]`` of every SL round, from the embedding before the
        first round (as ``LatentToMPolicy.exchange``); None unless ``cfg.sl_confidence_weighted``."""
        if not self.cfg.sl_confidence_weighted or self.confidence_head is None:
            return None
        return 1.0 - self.confidence(h_con)

    def consensus_step(self, h_con: Tensor, received: Mapping[int | str, Tensor], weight: Tensor | None = None) -> Tensor:
        """One SL round with the neighbours' embeddings ``received {neighbour index or name: [B, d]}``;
        neighbours missing from ``received`` are skipped this round. ``weight [B]``: the step scale,
        :meth:`consensus_weight` of the embedding before the first round (None: unweighted)."""
        if self.sheaf is None:
            raise ValueError(f"method {self.cfg.method!r} has no sheaf")
        if self.cfg.sl_eta == "auto":
            raise ValueError("sl_eta='auto' needs the whole sheaf: make the agent with LatentToMPolicy.agent(i), "
                             "which resolves the step, or give sl_eta a number")
        by_index = {self.cfg.agents.index(k) if isinstance(k, str) else int(k): m for k, m in received.items()}
        return local_consensus_step(self.sheaf, self.index, h_con, by_index, self.cfg.sl_eta, weight)

    @torch.no_grad()
    def act(self, obs: Mapping[str, Tensor], h_con: Tensor | None = None, noise: Tensor | None = None,
            generator: torch.Generator | None = None, return_chunk: bool = False, h_ego: Tensor | None = None) -> Tensor:
        """Actions ``[B, n_action_steps, A]`` conditioned on ``[h_ego, h_con]``; ``h_con=None`` uses the
        agent's own consensus embedding (no communication); ``h_ego`` given (from :meth:`encode` of
        the same ``obs``) with ``h_con`` skips encoding again."""
        c = self.cfg
        prepared = self._prepare(obs)
        if h_ego is None or h_con is None:
            ego, own = self._encode(prepared)
            h_ego, h_con = (ego if h_ego is None else h_ego), (own if h_con is None else h_con)
        parts = [h_ego.to(self.device), h_con.to(self.device)]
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
