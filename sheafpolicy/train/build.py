"""Policy <-> run: build a policy for a dataset and a run config, rebuild one from a checkpoint.

The policy's task fields (agents, edges, observation shapes, action sizes) come from the
dataset's meta; ``config.method`` and ``config.policy`` (overrides of ``PolicyConfig`` fields,
on top of the preset ``config.policy_preset``) give the rest. :func:`resolve_config` writes every
non-task field of the resulting ``PolicyConfig`` into ``config.policy``, so a run's
``config.json`` holds the network it trained. A checkpoint stores ``policy_config``
(``PolicyConfig.to_dict()``) and the dataset meta, so evaluation rebuilds the network and the env
without the training command.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from sheafpolicy.graph import AgentGraph, canonical_edges_spec, parse_graph, require_connected
from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.policy.config import CONSENSUS_METHODS, TOM_METHODS
from sheafpolicy.train.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, require_state
from sheafpolicy.train.config import TrainConfig
from sheafpolicy.train.device import resolve_device

__all__ = [
    "TASK_FIELDS",
    "build_policy",
    "check_consensus_step",
    "with_consensus_at_inference",
    "load_policy",
    "missing_ema",
    "policy_config",
    "policy_window",
    "resolve_config",
    "task_fields",
    "training_graph",
]

#: PolicyConfig fields that the dataset and the method fix; ``policy.<field>`` cannot override them.
TASK_FIELDS = ("method", "agents", "edges", "obs_shapes", "action_dims")


def policy_window(config: TrainConfig) -> dict[str, int]:
    """``horizon``, ``n_obs_steps``, ``n_action_steps`` of the run (overrides, else PolicyConfig defaults)."""
    defaults = {f.name: f.default for f in dataclasses.fields(PolicyConfig)}
    return {k: int(config.policy.get(k, defaults[k])) for k in ("horizon", "n_obs_steps", "n_action_steps")}


def training_graph(meta: dict[str, Any], graph: str | None = None, method: str | None = None) -> tuple[AgentGraph, str]:
    """The graph a run trains on and its canonical spec: ``graph`` (a
    :func:`~sheafpolicy.graph.parse_graph` spec) over the dataset's agents, else the dataset's own
    (its ``edges``, else the complete graph). A consensus ``method`` refuses a disconnected one."""
    n = len(meta["agents"])
    if graph is not None:
        try:
            result = parse_graph(graph, n)
        except ValueError as err:
            raise ValueError(f"{err} (the dataset has {n} agents)") from None
    elif meta.get("edges") is not None:
        own = AgentGraph([tuple(map(int, e)) for e in meta["edges"]], num_nodes=n)
        result = own, meta.get("graph") or canonical_edges_spec(own)
    else:
        result = AgentGraph.complete(n), "complete"
    if method in CONSENSUS_METHODS:
        require_connected(result[0], result[1], f"method {method!r} (its consensus loss)")
    return result


def task_fields(meta: dict[str, Any], graph: str | None = None, method: str | None = None) -> dict[str, Any]:
    """The PolicyConfig task fields from a dataset's meta and the training graph (:func:`training_graph`)."""
    agents = list(meta["agents"])
    edges = training_graph(meta, graph, method)[0].edges.T.tolist()
    return dict(
        agents=agents,
        edges=[list(map(int, e)) for e in edges],
        obs_shapes={a: {k: tuple(s) for k, s in meta["obs_shapes"][a].items()} for a in agents},
        action_dims={a: int(meta["action_dims"][a]) for a in agents},
    )


def policy_config(config: TrainConfig, meta: dict[str, Any]) -> PolicyConfig:
    """The ``PolicyConfig`` of ``config.method`` on the dataset described by ``meta`` (no network built)."""
    fixed = sorted(set(config.policy) & set(TASK_FIELDS))
    if fixed:
        hint = " (choose the graph with graph=ring|chain|star|complete|grid:RxC|<edge list>)" if fixed[0] == "edges" else ""
        raise ValueError(f"policy.{fixed[0]} is set by the dataset or --method and cannot be overridden{hint}")
    return PolicyConfig.from_preset(config.policy_preset, method=config.method,
                                    **task_fields(meta, config.graph, config.method), **config.policy)


def resolve_config(config: TrainConfig, meta: dict[str, Any]) -> TrainConfig:
    """``config`` with ``policy`` holding every non-task field of its resolved ``PolicyConfig`` and
    ``graph`` the canonical spec of the training graph."""
    resolved = {k: v for k, v in policy_config(config, meta).to_dict().items() if k not in TASK_FIELDS}
    return config.replace(policy=resolved, graph=training_graph(meta, config.graph)[1])


def check_consensus_step(policy: LatentToMPolicy) -> None:
    r"""Refuse an ``sl_eta`` at which the policy's SL diffusion diverges: it needs
    :math:`0 < \eta < 2 / \lambda_{\max}(L)` for the sheaf at hand (checked when a run starts,
    not first at evaluation; learned maps may raise :math:`\lambda_{\max}` as they train, which
    ``sl_eta="auto"`` follows)."""
    cfg = policy.cfg
    if cfg.method != "latenttom_sl" or policy.sheaf is None or cfg.sl_eta == "auto":
        return
    lam = policy.sheaf.lambda_max()
    if lam > 0 and cfg.sl_eta >= 2.0 / lam:
        raise ValueError(
            f"policy.sl_eta={cfg.sl_eta:g} is unstable on this agent graph: SL diffusion converges only for "
            f"0 < sl_eta < 2/lambda_max = {2.0 / lam:.4g} (lambda_max = {lam:.4g}); policy.sl_eta=auto picks a stable step "
            "(for a trained run: sheafpolicy eval --sl --sl-eta auto)"
        )


def with_consensus_at_inference(policy: LatentToMPolicy, sl_eta: float | str | None = None) -> LatentToMPolicy:
    r"""A trained ``latenttom`` policy run as ``latenttom_sl``, in place: the same weights, plus
    ``sl_steps`` rounds of sheaf-Laplacian consensus :math:`h \leftarrow h - \eta L h` of the consensus
    embeddings before sampling. The two methods train identically (SL acts only at inference), so one
    training serves both, and ``sl_eta`` (a number or ``"auto"``; None keeps the run's) may differ from
    the training's without retraining. Other methods are refused: their weights were not trained with
    the ToM and consensus losses that SL's embeddings rely on."""
    if policy.cfg.method not in TOM_METHODS:
        raise ValueError(f"consensus at inference (latenttom_sl) needs a run trained as one of {list(TOM_METHODS)}, "
                         f"got {policy.cfg.method!r}")
    # dataclasses.replace validates: a bad sl_eta is refused here, in PolicyConfig's words
    policy.cfg = dataclasses.replace(policy.cfg, method="latenttom_sl", **({} if sl_eta is None else {"sl_eta": sl_eta}))
    check_consensus_step(policy)
    return policy


def build_policy(config: TrainConfig, meta: dict[str, Any]) -> LatentToMPolicy:
    """A fresh policy for ``config.method`` on the dataset described by ``meta``."""
    policy = LatentToMPolicy(policy_config(config, meta))
    check_consensus_step(policy)
    return policy


def missing_ema(directory: Path, state: dict[str, Any]) -> CheckpointError:
    """The error for evaluating the EMA weights of a checkpoint that has none."""
    trained = state.get("config", {}).get("ema")
    why = "the run trained with ema=false" if trained is False else "its ema.safetensors is missing"
    return CheckpointError(f"checkpoint {directory} has no EMA weights ({why}); pass --no-ema (use_ema=False) for its raw weights")


def load_policy(path: str | Path, use_ema: bool = True, device: str | torch.device = "cpu",
                consensus_at_inference: bool = False, sl_eta: float | str | None = None) -> tuple[LatentToMPolicy, dict[str, Any]]:
    """Rebuild the policy of a run directory (newest checkpoint) or checkpoint directory.

    use_ema: load the EMA weights (what evaluation should use); a checkpoint without them is an
    error naming ``use_ema=False`` (``--no-ema``), never a silent fall-back to the raw weights.
    device: where the policy goes (a name of :func:`~sheafpolicy.train.device.resolve_device` or a
    ``torch.device``); the weights are read onto the CPU first, so any checkpoint loads on any device.
    consensus_at_inference: a ``latenttom`` run loaded as ``latenttom_sl`` (:func:`with_consensus_at_inference`),
    with SL step ``sl_eta`` (None: the run's ``policy.sl_eta``).
    Returns ``(policy in eval mode, checkpoint state)``.
    """
    directory = latest_checkpoint(path)
    tensors, state = load_checkpoint(directory)
    require_state(directory, state, "policy_config")
    if use_ema and "ema" not in tensors:
        raise missing_ema(directory, state)
    try:
        policy = LatentToMPolicy(PolicyConfig.from_dict(state["policy_config"]))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {directory}: its policy_config is not a valid PolicyConfig: {exc}") from None
    if use_ema:
        prefix = "model."
        weights = {k[len(prefix):]: v for k, v in tensors["ema"].items() if k.startswith(prefix)}
    else:
        weights = tensors.get("model")
        if weights is None:
            raise CheckpointError(f"checkpoint {directory}: no model.safetensors")
    try:
        policy.load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {directory}: its weights do not fit its policy_config: {str(exc).splitlines()[0]}") from None
    if consensus_at_inference:
        with_consensus_at_inference(policy, sl_eta)
    elif sl_eta is not None:
        raise ValueError("sl_eta is the step of consensus at inference; it needs consensus_at_inference=True (--sl)")
    return policy.to(device if isinstance(device, torch.device) else resolve_device(device)).eval(), state
