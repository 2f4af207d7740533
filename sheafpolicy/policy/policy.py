r"""``LatentToMPolicy``: N agents' diffusion policies with sheaf consensus (and the paper's baselines).

Usage (see docs/architecture.md for the formats)::

    policy = LatentToMPolicy(cfg)                      # cfg: PolicyConfig
    policy.fit_normalizer(dataset.normalizer_data())   # statistics become buffers
    out = policy.compute_loss(batch)                   # {"loss": total, "diffusion": ..., "nc": ..., ...}
    actions = policy.predict_action(obs)               # {"arm0": [B, n_action_steps, A], ...}
    agent = policy.agent(0)                            # a standalone per-agent module (AgentPolicy)

Architecture per agent ``u``: ego and consensus encoders give :math:`h_u^{ego}, h_u^{con}`; the
diffusion head (a ``ConditionalUnet1D``) predicts noise conditioned on ``[h_u^ego, h_u^con]``; the
consensus embeddings are 0-cochains of a ``CellularSheaf`` on the agent graph. ``latenttom`` adds one
ToM predictor per directed edge and a confidence predictor. ``ncddp`` and ``cdp`` have one encoder
(``con_encoders``) whose output is the whole embedding (``h_ego`` is empty); ``cdp`` has a single
member that sees every agent's observation and predicts the joint action. The agents' networks are
``ModuleStack``\ s: one vmapped call for all agents (``cfg.batched_agents``), or a loop.

Fault injection (dropped consensus messages) for ``latenttom_sl``
-----------------------------------------------------------------
Each of the ``sl_steps`` SL rounds is one round of messages: every agent ``u`` sends its current
:math:`h_u^{con}` to each neighbour ``v``. Pass ``message_hook(round, messages) -> delivered`` to
:meth:`predict_action` (or :meth:`exchange`): ``messages`` is ``{(u, v): [B, d_u]}`` for every
directed edge ``u -> v`` (agent indices); return the messages that arrive. A key left out is a
dropped message: ``v`` then uses the last message it received from ``u`` (kept in the policy's
inbox across rounds and calls; :meth:`reset` empties it at an episode start), and if it never
received one, the edge is skipped in ``v``'s update. A value may also be replaced (a delayed or
corrupted message). Example, drop everything ``arm1`` sends during a fault::

    policy.reset()
    hook = lambda r, msgs: {k: m for k, m in msgs.items() if k[0] != 1} if faulty else msgs
    actions = policy.predict_action(obs, message_hook=hook)

Without a hook, all messages arrive and the rounds are ``CellularSheaf.diffuse`` (the inbox is
only kept by hooked calls, so an evaluator that injects faults passes a hook on every call). In a
real deployment each agent runs :meth:`AgentPolicy.consensus_step` with what it received.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from sheafpolicy.graph import AgentGraph
from sheafpolicy.nn.encoders import ObservationEncoder
from sheafpolicy.nn.mlp_head import ConditionalResidualMLP
from sheafpolicy.nn.normalizer import Normalizer, is_image_key
from sheafpolicy.nn.schedulers import make_noise_scheduler, move_scheduler, sample_with_scheduler
from sheafpolicy.nn.stacking import ModuleStack
from sheafpolicy.nn.unet import ConditionalUnet1D
from sheafpolicy.policy import losses
from sheafpolicy.policy.agent import AgentPolicy
from sheafpolicy.policy.config import CONSENSUS_METHODS, TOM_METHODS, WHOLE_EMBEDDING_METHODS, PolicyConfig
from sheafpolicy.policy.consensus import local_consensus_step
from sheafpolicy.policy.modules import SharedToMPredictor, confidence_trunk, tom_predictor
from sheafpolicy.policy.observations import crop_size, lowdim_condition, member_lowdim_keys, prepare_observation
from sheafpolicy.sheaf import CellularSheaf

__all__ = ["LatentToMPolicy", "MessageHook", "parameter_count"]

#: ``hook(round, {(u, v): h_u}) -> delivered messages`` (see the module docstring).
MessageHook = Callable[[int, dict[tuple[int, int], Tensor]], Mapping[tuple[int, int], Tensor]]


def _graph(cfg: PolicyConfig) -> AgentGraph:
    edges = torch.tensor(cfg.edges, dtype=torch.long).reshape(-1, 2).T
    return AgentGraph(edges, num_nodes=cfg.num_agents)


def _embedding_dims(cfg: PolicyConfig, split: bool) -> tuple[list[int], list[int]]:
    """Per agent ``d_ego`` (0 without an ego/con split) and ``d_con`` (the whole embedding without one)."""
    ego = [cfg.dim_of("ego_dim", a) if split else 0 for a in cfg.agents]
    con = [cfg.dim_of("con_dim", a) + (0 if split else cfg.dim_of("ego_dim", a)) for a in cfg.agents]
    return ego, con


def _sheaf_dims(cfg: PolicyConfig) -> list[int]:
    """The sheaf's node stalks: ``d_con`` per agent, or for ``ncddp_proj`` its projection's dims."""
    con_dims = _embedding_dims(cfg, cfg.method not in WHOLE_EMBEDDING_METHODS)[1]
    return [cfg.nc_projection_dim or d for d in con_dims] if cfg.method == "ncddp_proj" else con_dims


def _sheaf(cfg: PolicyConfig) -> CellularSheaf | None:
    """The (untrained) sheaf on the agent graph of a method trained with L_nc, else None."""
    if cfg.method not in CONSENSUS_METHODS:
        return None
    return CellularSheaf(_graph(cfg), node_dim=_sheaf_dims(cfg), edge_dim=cfg.edge_dim, maps=cfg.restriction_maps)


def _encoder_shapes(cfg: PolicyConfig, agent: str) -> dict[str, tuple[int, ...]]:
    """What the encoders see per frame: images as cropped ``(3, h, w)``, low-dim keys as they are."""
    return {k: (3, *crop_size(s, cfg.crop_fraction)) if is_image_key(k) else s for k, s in cfg.obs_shapes[agent].items()}


def _head_widths(cfg: PolicyConfig) -> tuple[int, ...]:
    """The head's widths: the U-Net's ``down_dims`` or the MLP's ``(mlp_width,)``."""
    return cfg.down_dims if cfg.head == "unet" else (cfg.mlp_width,)


def _make_head(cfg: PolicyConfig, action_dim: int, cond_dim: int, widths: tuple[int, ...]) -> nn.Module:
    if cfg.head == "mlp":
        return ConditionalResidualMLP(action_dim, cfg.horizon, cond_dim, cfg.diffusion_step_embed_dim, widths[0], cfg.mlp_blocks)
    return ConditionalUnet1D(action_dim, cond_dim, cfg.diffusion_step_embed_dim, widths, cfg.kernel_size, cfg.n_groups)


def _member_networks(cfg: PolicyConfig, widths: tuple[int, ...]):
    """``(ego encoders or None, consensus encoders, heads)``, one module per member, before stacking."""
    split = cfg.method not in WHOLE_EMBEDDING_METHODS
    ego_dims, con_dims = _embedding_dims(cfg, split)
    shapes = {a: _encoder_shapes(cfg, a) for a in cfg.agents}
    raw = [sum(cfg.n_obs_steps * cfg.obs_shapes[a][k][0] for a, k in keys) if cfg.raw_lowdim_to_head else 0
           for keys in member_lowdim_keys(cfg)]
    enc = lambda keys, dim: ObservationEncoder(  # noqa: E731
        keys, cfg.n_obs_steps, dim, cfg.encoder_hidden, cfg.image_width, cfg.image_features, cfg.num_keypoints
    )
    if cfg.method == "cdp":
        joint = {f"{a}/{k}": s for a in cfg.agents for k, s in shapes[a].items()}
        return None, [enc(joint, sum(con_dims))], [_make_head(cfg, sum(cfg.action_dims.values()), sum(con_dims) + raw[0], widths)]
    ego = None
    if split:
        ego = [enc({k: s for k, s in shapes[a].items() if k.startswith("ego/")}, d) for a, d in zip(cfg.agents, ego_dims)]
        con_keys = [{k: s for k, s in shapes[a].items() if k.startswith("con/")} for a in cfg.agents]
    else:
        con_keys = [shapes[a] for a in cfg.agents]
    con = [enc(keys, d) for keys, d in zip(con_keys, con_dims)]
    heads = [_make_head(cfg, cfg.action_dims[a], e + c + r, widths) for a, e, c, r in zip(cfg.agents, ego_dims, con_dims, raw)]
    return ego, con, heads


def _network_size(cfg: PolicyConfig, widths: tuple[int, ...]) -> int:
    """Parameters of the encoders and heads of ``cfg`` with head ``widths``, built on the meta device (no memory)."""
    with torch.device("meta"):
        ego, con, heads = _member_networks(cfg, widths)
    return parameter_count([*(ego or []), *con, *heads])


def _matched_cdp_widths(cfg: PolicyConfig) -> tuple[int, ...]:
    """``_matched_widths`` of the config, remembered per process (the search builds ~50 networks, ~2 s)."""
    return _matched_widths(json.dumps(cfg.to_dict(), sort_keys=True))


@functools.lru_cache(maxsize=32)
def _matched_widths(cfg_json: str) -> tuple[int, ...]:
    """Head widths for ``cdp`` whose encoder + head parameter count is nearest NDDP's total for the
    same config: the widths scaled by a common factor (bisection), then moved level by level, by
    one rounding step each way (every combination), while that brings the count nearer."""
    cfg = PolicyConfig.from_dict(json.loads(cfg_json))
    target = _network_size(dataclasses.replace(cfg, method="nddp", cdp_match_nddp=False), _head_widths(cfg))
    base = _head_widths(cfg)
    step = cfg.n_groups if cfg.head == "unet" else 8
    sizes: dict[tuple[int, ...], int] = {}

    def miss(widths: tuple[int, ...]) -> int:
        if widths not in sizes:
            sizes[widths] = _network_size(cfg, widths)
        return abs(sizes[widths] - target)

    scaled = lambda m: tuple(max(step, step * round(w * m / step)) for w in base)  # noqa: E731
    lo, hi = 0.25, 1.0
    while _network_size(cfg, scaled(hi)) < target:
        hi *= 2.0
    for _ in range(12):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _network_size(cfg, scaled(mid)) < target else (lo, mid)
    best = min((scaled(lo), scaled(hi)), key=miss)
    moves = [m for m in itertools.product((-step, 0, step), repeat=len(base)) if any(m)]
    while True:
        trials = [tuple(w + d for w, d in zip(best, m)) for m in moves]
        trial = min((t for t in trials if min(t) >= step), key=miss, default=best)
        if miss(trial) >= miss(best):
            return best
        best = trial


def parameter_count(module: nn.Module | Sequence[nn.Module]) -> int:
    """Number of parameters of a module (or of several)."""
    modules = [module] if isinstance(module, nn.Module) else list(module)
    return sum(p.numel() for m in modules for p in m.parameters())


class LatentToMPolicy(nn.Module):
    """The N-agent policy for every method of ``PolicyConfig.method`` (module docstring)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        if not isinstance(cfg, PolicyConfig):
            raise TypeError(f"LatentToMPolicy needs a PolicyConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.graph = _graph(cfg)
        self.split = cfg.method not in WHOLE_EMBEDDING_METHODS
        self.uses_sheaf = cfg.method in CONSENSUS_METHODS
        self.uses_tom = cfg.method in TOM_METHODS
        n = cfg.num_agents
        if self.uses_tom and self.graph.num_edges == 0:
            raise ValueError(f"method {cfg.method!r} needs at least one edge between agents")

        self.normalizer = Normalizer(
            {f"{a}/{k}": s[0] for a in cfg.agents for k, s in cfg.obs_shapes[a].items() if not is_image_key(k)}
            | {f"{a}/action": cfg.action_dims[a] for a in cfg.agents}
        )
        self.ego_dims, self.con_dims = _embedding_dims(cfg, self.split)
        self.head_widths = _matched_cdp_widths(cfg) if cfg.cdp_match_nddp else _head_widths(cfg)
        ego, con, heads = _member_networks(cfg, self.head_widths)
        self.ego_encoders = ModuleStack(ego) if ego is not None else None
        self.con_encoders = ModuleStack(con)
        self.heads = ModuleStack(heads)

        # ncddp_proj: L_nc acts on a learned linear projection of each agent's embedding
        self.nc_projections = None
        if cfg.method == "ncddp_proj":
            sheaf_dims = _sheaf_dims(cfg)
            self.nc_projections = ModuleStack([nn.Linear(d, p) for d, p in zip(self.con_dims, sheaf_dims)])
        self.sheaf = _sheaf(cfg)
        self.register_buffer("pairs", self.graph.edge_index.clone(), persistent=False)  # [2, P]: u -> v
        # the same pairs as Python ints: reading them never waits on (or needs data from) the device
        self.pair_list: tuple[tuple[int, int], ...] = tuple((int(u), int(v)) for u, v in self.graph.edge_index.T.tolist())
        self.tom: nn.Module | None = None
        if self.uses_tom:
            pairs = self.pair_list
            if cfg.tom_predictor == "per_edge":
                self.tom = ModuleStack([tom_predictor(self.con_dims[u], cfg.tom_hidden, self.ego_dims[v]) for u, v in pairs])
            else:
                if len(set(self.con_dims)) > 1 or len(set(self.ego_dims)) > 1:
                    raise ValueError("tom_predictor='shared' needs the same ego_dim and con_dim for every agent")
                self.tom = SharedToMPredictor(n, self.con_dims[0], cfg.tom_hidden, self.ego_dims[0])
            self.confidence_trunks = nn.ModuleDict({str(d): confidence_trunk(d, cfg.confidence_hidden) for d in sorted(set(self.con_dims))})
            self.confidence_heads = ModuleStack([nn.Linear(cfg.confidence_hidden, 1) for _ in range(n)])
        self.train_scheduler = make_noise_scheduler("ddpm", cfg.num_train_timesteps, clip_sample=cfg.clip_sample)
        self.sample_scheduler = make_noise_scheduler(cfg.sampler, cfg.num_train_timesteps, clip_sample=cfg.clip_sample)
        self._inbox: dict[tuple[int, int], Tensor] = {}

    @property
    def device(self) -> torch.device:
        return self.normalizer.fitted.device

    def _apply(self, fn, recurse: bool = True):
        """``to`` / ``cuda`` / ``cpu`` / ``half`` also carry the noise schedulers' tensors (to the new device)."""
        super()._apply(fn, recurse)
        for scheduler in (self.train_scheduler, self.sample_scheduler):
            move_scheduler(scheduler, self.device)
        return self

    @property
    def num_members(self) -> int:
        """Networks: 1 for ``cdp``, otherwise one per agent."""
        return len(self.heads)

    # ------------------------------------------------------------------ normaliser
    def fit_normalizer(self, data: Mapping) -> None:
        """Fit min-max statistics from ``{"obs": {agent: {subkey: [T, D]}}, "action": {agent: [T, A]}}``
        (``SequenceDataset.normalizer_data()``); image keys are skipped (fixed normalisation)."""
        if not isinstance(data, Mapping) or "obs" not in data or "action" not in data:
            raise ValueError("fit_normalizer expects {'obs': {agent: {key: array}}, 'action': {agent: array}}")
        flat = {}
        for a in self.cfg.agents:
            if a not in data["obs"] or a not in data["action"]:
                raise ValueError(f"normalizer data lacks agent {a!r}")
            for k in self.cfg.obs_shapes[a]:
                if not is_image_key(k):
                    if k not in data["obs"][a]:
                        raise ValueError(f"normalizer data lacks {a}/{k}")
                    flat[f"{a}/{k}"] = np.asarray(data["obs"][a][k]).reshape(-1, self.cfg.obs_shapes[a][k][0])
            flat[f"{a}/action"] = np.asarray(data["action"][a]).reshape(-1, self.cfg.action_dims[a])
        self.normalizer.fit(flat)

    # ------------------------------------------------------------------ encoding
    def _prepare(self, obs: Mapping, train: bool) -> list[dict[str, Tensor]]:
        if not isinstance(obs, Mapping):
            raise TypeError(f"obs must be a dict {{agent: {{key: array}}}}, got {type(obs).__name__}")
        missing = [a for a in self.cfg.agents if a not in obs]
        if missing:
            raise ValueError(f"obs lacks agents {missing}")
        c = self.cfg
        return [
            prepare_observation(obs[a], c.obs_shapes[a], self.normalizer, a, c.n_obs_steps, c.crop_fraction, train, self.device)
            for a in c.agents
        ]

    def encode(self, obs: Mapping, train: bool | None = None) -> tuple[list[Tensor], list[Tensor]]:
        """``obs {agent: {key: [B, T, ...]}}`` -> per member (agent; the one joint network for ``cdp``)
        ``h_ego [B, d_ego]`` (``[B, 0]`` without an ego/con split) and ``h_con [B, d_con]``.
        ``train`` (default: ``self.training``) picks random rather than centre image crops."""
        return self._encode(self._prepare(obs, train=self.training if train is None else train))

    def _conditions(self, h_ego: Sequence[Tensor], h_con: Sequence[Tensor], prepared: list[dict[str, Tensor]]) -> list[Tensor]:
        """The heads' observation conditions per member: ``[h_ego, h_con]`` and, with
        ``raw_lowdim_to_head``, the member's normalised low-dim observations, ``[B, G]`` each."""
        cond = [torch.cat([e, h], dim=-1) for e, h in zip(h_ego, h_con)]
        if not self.cfg.raw_lowdim_to_head:
            return cond
        by_agent = dict(zip(self.cfg.agents, prepared))
        return [torch.cat([g, lowdim_condition(by_agent, keys)], dim=-1) if keys else g
                for g, keys in zip(cond, member_lowdim_keys(self.cfg))]

    def _encode(self, prepared: list[dict[str, Tensor]]) -> tuple[list[Tensor], list[Tensor]]:
        batched = self.cfg.batched_agents
        if self.cfg.method == "cdp":
            joint = {f"{a}/{k}": x for a, p in zip(self.cfg.agents, prepared) for k, x in p.items()}
            h_con = self.con_encoders([(dict(sorted(joint.items())),)], batched)
        elif self.split:
            part = lambda p, prefix: dict(sorted((k, x) for k, x in p.items() if k.startswith(prefix)))  # noqa: E731
            h_ego = self.ego_encoders([(part(p, "ego/"),) for p in prepared], batched)
            h_con = self.con_encoders([(part(p, "con/"),) for p in prepared], batched)
            return h_ego, h_con
        else:
            h_con = self.con_encoders([(dict(sorted(p.items())),) for p in prepared], batched)
        return [h.new_zeros(h.shape[0], 0) for h in h_con], h_con

    def consensus_features(self, h_con: Sequence[Tensor]) -> list[Tensor]:
        r"""What ``L_nc`` compares, the sheaf's 0-cochain: ``h_con`` itself, or for ``ncddp_proj`` its
        learned projection :math:`P_u h_u` (``[B, nc_projection_dim]``), which the heads never see."""
        if self.nc_projections is None:
            return list(h_con)
        return self.nc_projections([(h,) for h in h_con], self.cfg.batched_agents)

    def predict_neighbour_ego(self, h_con: Sequence[Tensor]) -> list[Tensor]:
        r""":math:`\psi_{u\to v}(h_u^{con})` for every directed pair of ``self.pairs``: ``[B, d_ego_v]`` each."""
        pairs = self.pair_list
        if isinstance(self.tom, SharedToMPredictor):
            return [self.tom(h_con[u], u, v) for u, v in pairs]
        return self.tom([(h_con[u],) for u, _ in pairs], self.cfg.batched_agents)

    def confidence_logits(self, h_con: Sequence[Tensor]) -> Tensor:
        r"""Logits :math:`z_u` of :math:`c_u = \sigma(W_u\, \mathrm{trunk}(sg(h_u^{con})))`: ``[B, N]``. The
        input is detached: the confidence judges the embedding, it does not shape it."""
        feats = [self.confidence_trunks[str(h.shape[-1])](h.detach()) for h in h_con]
        return torch.cat(self.confidence_heads([(z,) for z in feats], self.cfg.batched_agents), dim=-1)

    # ------------------------------------------------------------------ training
    def _normalized_actions(self, action: Mapping) -> list[Tensor]:
        c = self.cfg
        out = []
        for a in c.agents:
            if a not in action:
                raise ValueError(f"batch['action'] lacks agent {a!r}")
            x = torch.as_tensor(action[a], device=self.device, dtype=torch.float32)
            if x.ndim != 3 or x.shape[1:] != (c.horizon, c.action_dims[a]):
                raise ValueError(f"action of {a!r} must be [B, {c.horizon}, {c.action_dims[a]}], got {tuple(x.shape)}")
            out.append(self.normalizer.normalize(f"{a}/action", x))
        return [torch.cat(out, dim=-1)] if c.method == "cdp" else out

    def compute_loss(self, batch: Mapping) -> dict[str, Tensor]:
        r"""Total :math:`\sum_u L^{diff}_u + \alpha L_{nc} + \beta L_{tom} + \gamma L_{conf}` (the terms the
        method uses) and its parts, all scalars; ``"confidence/<agent>"`` is the mean :math:`c_u`."""
        if not isinstance(batch, Mapping) or "obs" not in batch or "action" not in batch:
            raise ValueError("compute_loss expects a batch {'obs': ..., 'action': ...}")
        c = self.cfg
        prepared = self._prepare(batch["obs"], train=self.training)
        h_ego, h_con = self._encode(prepared)
        targets = self._normalized_actions(batch["action"])
        b = targets[0].shape[0]
        noise = [torch.randn_like(x) for x in targets]
        steps = [torch.randint(0, c.num_train_timesteps, (b,), device=self.device) for _ in targets]
        noisy = [self.train_scheduler.add_noise(x, e, k) for x, e, k in zip(targets, noise, steps)]
        cond = self._conditions(h_ego, h_con, prepared)
        eps = self.heads([(x, k, g) for x, k, g in zip(noisy, steps, cond)], c.batched_agents)
        out = {"diffusion": sum(losses.diffusion_loss(p, e) for p, e in zip(eps, noise))}
        total = out["diffusion"]
        if self.uses_sheaf:
            out["nc"] = losses.consensus_loss(self.sheaf, self.consensus_features(h_con))
            total = total + c.nc_weight * out["nc"]
        if self.uses_tom:
            errors = losses.tom_errors(self.predict_neighbour_ego(h_con), [h_ego[v] for _, v in self.pair_list])
            out["tom"] = losses.tom_loss(errors)
            logits = self.confidence_logits(h_con)
            targets_c = losses.confidence_targets(errors, self.pairs[0], c.num_agents)
            out.update(losses.confidence_loss(self.sheaf, h_con, logits, targets_c, c.entropy_weight))
            total = total + c.tom_weight * out["tom"] + c.conf_weight * out["conf"]
            for i, a in enumerate(c.agents):
                out[f"confidence/{a}"] = torch.sigmoid(logits[:, i]).mean().detach()
        out["loss"] = total
        return out

    # ------------------------------------------------------------------ inference
    def reset(self) -> None:
        """Forget received consensus messages (call at the start of an episode)."""
        self._inbox.clear()

    def consensus_eta(self) -> float:
        r"""The SL step :math:`\eta`: ``cfg.sl_eta``, or for ``"auto"`` the sheaf's
        :meth:`~sheafpolicy.sheaf.CellularSheaf.stable_eta` (:math:`\approx 1/\lambda_{\max}(L)`, below
        :math:`2/\lambda_{\max}` on any graph and for learned maps; recomputed when the maps change)."""
        if self.sheaf is None:
            raise ValueError(f"method {self.cfg.method!r} has no sheaf to run consensus on")
        return self.sheaf.stable_eta() if self.cfg.sl_eta == "auto" else self.cfg.sl_eta

    def exchange(self, h_con: Sequence[Tensor], message_hook: MessageHook | None = None) -> list[Tensor]:
        r"""``sl_steps`` rounds of sheaf-Laplacian consensus :math:`h \leftarrow h - \eta\, w \odot L h`
        (``w = 1 - c`` per agent when ``sl_confidence_weighted``, else 1; :math:`\eta` from
        :meth:`consensus_eta`); messages as in the module docstring."""
        eta = self.consensus_eta()
        c = self.cfg
        weights = 1.0 - torch.sigmoid(self.confidence_logits(h_con)) if c.sl_confidence_weighted and self.uses_tom else None
        if message_hook is None:
            x = self.sheaf.diffuse(self.sheaf.pack(list(h_con)), c.sl_steps, eta, weights=weights)
            return self.sheaf.unpack(x)
        h = list(h_con)
        pairs = self.pair_list
        for r in range(c.sl_steps):
            sent = {(u, v): h[u] for u, v in pairs}
            delivered = message_hook(r, dict(sent))
            if not isinstance(delivered, Mapping):
                raise TypeError(f"message_hook must return a dict of delivered messages, got {type(delivered).__name__}")
            unknown = [k for k in delivered if k not in sent]
            if unknown:
                raise ValueError(f"message_hook returned messages for edges that do not exist: {unknown}")
            for key, m in delivered.items():
                if m.shape != sent[key].shape:
                    raise ValueError(f"message {key} has shape {tuple(m.shape)}, expected {tuple(sent[key].shape)}")
                self._inbox[key] = m
            h = [
                local_consensus_step(
                    self.sheaf, v, h[v],
                    {u: m for (u, t), m in self._inbox.items() if t == v and m.shape == h[u].shape},
                    eta, None if weights is None else weights[:, v],
                )
                for v in range(c.num_agents)
            ]
        return h

    def _sample(self, cond: list[Tensor], noise: Mapping | None, generator) -> list[Tensor]:
        c = self.cfg
        b = cond[0].shape[0]
        dims = [sum(c.action_dims.values())] if c.method == "cdp" else [c.action_dims[a] for a in c.agents]
        if noise is None:
            x0 = [torch.randn(b, c.horizon, d, generator=generator, device=self.device) for d in dims]
        else:
            given = [torch.as_tensor(noise[a], device=self.device, dtype=torch.float32) for a in c.agents]
            x0 = [torch.cat(given, dim=-1)] if c.method == "cdp" else given
        sizes = [c.horizon * d for d in dims]

        def denoise(flat: Tensor, k: Tensor) -> Tensor:
            xs = [p.reshape(b, c.horizon, d) for p, d in zip(flat.split(sizes, dim=1), dims)]
            eps = self.heads([(x, k, g) for x, g in zip(xs, cond)], c.batched_agents)
            return torch.cat([e.flatten(1) for e in eps], dim=1)

        flat = torch.cat([x.flatten(1) for x in x0], dim=1)
        flat = sample_with_scheduler(self.sample_scheduler, denoise, flat, c.num_inference_steps, generator)
        return [p.reshape(b, c.horizon, d) for p, d in zip(flat.split(sizes, dim=1), dims)]

    @torch.no_grad()
    def predict_action(
        self,
        obs: Mapping,
        noise: Mapping[str, Tensor] | None = None,
        message_hook: MessageHook | None = None,
        generator: torch.Generator | None = None,
        return_chunk: bool = False,
    ) -> dict[str, Tensor]:
        """``obs {agent: {key: [B, n_obs_steps, ...]}}`` -> ``{agent: [B, n_action_steps, A]}``, the actions
        ``[n_obs_steps - 1, n_obs_steps - 1 + n_action_steps)`` of each predicted chunk (``return_chunk``:
        the whole ``[B, horizon, A]``). ``noise {agent: [B, horizon, A]}`` fixes the initial samples."""
        c = self.cfg
        prepared = self._prepare(obs, train=False)
        h_ego, h_con = self._encode(prepared)
        if c.method == "latenttom_sl":
            h_con = self.exchange(h_con, message_hook)
        chunks = self._sample(self._conditions(h_ego, h_con, prepared), noise, generator)
        per_agent = chunks[0].split(list(c.action_dims.values()), dim=-1) if c.method == "cdp" else chunks
        start = c.n_obs_steps - 1
        out = {}
        for a, x in zip(c.agents, per_agent):
            x = self.normalizer.unnormalize(f"{a}/action", x)
            out[a] = x if return_chunk else x[:, start : start + c.n_action_steps]
        return out

    def agent(self, i: int | str):
        """A standalone ``AgentPolicy`` for agent ``i`` (index or name), holding copies of its weights."""
        return AgentPolicy.from_policy(self, i)
