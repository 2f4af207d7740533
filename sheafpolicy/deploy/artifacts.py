"""Per-agent folders: what one robot needs to run its policy, and nothing of the others' networks.

``sheafpolicy export`` writes ``DIR/deployment.json`` (for the simulator: task, options, agents,
graph, action window, source checkpoint) and one folder per agent::

    DIR/arm0/weights.safetensors   AgentPolicy.state_dict(): its normaliser statistics, encoders,
                                   head, ToM predictors, confidence trunk and head, and the
                                   restriction maps of its own edges (``sheaf.maps.fixed``;
                                   none for identity maps)
    DIR/arm0/agent.json            {"format": 1, "name", "index", "neighbours", "stalks", "sl",
                                    "weights_sha256", "source", "policy_config"}

``stalks`` holds the consensus stalk sizes of the agent and its neighbours (``con``), their ego
sizes (``ego``, what its ToM predictors output) and its edges' stalks (``edges``, ``"a-b": d_e``);
``sl`` the SL settings (``rounds`` per control step -- 0 unless the method is ``latenttom_sl`` --,
``eta``, ``confidence_weighted``). ``policy_config`` is the policy's ``PolicyConfig``: the sizes
from which :func:`load_agent` lays out the agent's modules (``AgentPolicy.build``) before it loads
the weights, checked against ``weights_sha256``. Loading needs torch, safetensors and the policy
layer only: no env, no dataset, nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from safetensors.torch import load as load_safetensors_bytes
from safetensors.torch import save as save_safetensors_bytes

from sheafpolicy.policy.agent import AgentPolicy
from sheafpolicy.policy.config import TOM_METHODS, PolicyConfig

__all__ = ["AGENT_JSON", "DEPLOYMENT_JSON", "WEIGHTS", "AgentFolderError", "agent_spec", "load_agent", "read_deployment",
           "write_agent"]

FORMAT = 1
AGENT_JSON, WEIGHTS, DEPLOYMENT_JSON = "agent.json", "weights.safetensors", "deployment.json"


class AgentFolderError(ValueError):
    """An agent folder (or an export directory) is missing, incomplete or corrupted."""


def agent_spec(agent: AgentPolicy) -> dict[str, Any]:
    """``agent.json`` without the weights' hash and the source: name, neighbours, stalks, SL settings."""
    cfg, sheaf = agent.cfg, agent.sheaf
    names = cfg.agents
    team = [agent.index, *agent.neighbours]
    con = sheaf.node_dims if sheaf is not None else [cfg.dim_of("con_dim", a) for a in names]
    ego = {names[v]: cfg.dim_of("ego_dim", names[v]) for v in agent.neighbours} if cfg.method in TOM_METHODS else {}
    edges = {} if sheaf is None else {f"{names[u]}-{names[v]}": d for (u, v), d in zip(sheaf.graph.edges.T.tolist(), sheaf.edge_dims)}
    return {
        "format": FORMAT,
        "name": agent.name,
        "index": agent.index,
        "neighbours": [names[v] for v in agent.neighbours],
        "stalks": {"con": {names[u]: con[u] for u in team},
                   "ego": ego,
                   "edges": edges},
        "sl": {"rounds": cfg.sl_steps if cfg.method == "latenttom_sl" else 0, "eta": cfg.sl_eta,
               "confidence_weighted": cfg.sl_confidence_weighted},
        "policy_config": cfg.to_dict(),
    }


def write_agent(agent: AgentPolicy, folder: Path, source: dict[str, Any]) -> Path:
    """Write ``agent``'s folder (``weights.safetensors`` then ``agent.json``, each atomically)."""
    from sheafpolicy.train.checkpoint import atomic_write_bytes  # the exporter's side only

    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in agent.state_dict().items()}
    weights = save_safetensors_bytes(tensors)
    spec = {**agent_spec(agent), "weights_sha256": hashlib.sha256(weights).hexdigest(), "source": source}
    atomic_write_bytes(folder / WEIGHTS, weights)
    atomic_write_bytes(folder / AGENT_JSON, (json.dumps(spec, indent=1) + "\n").encode())
    return folder


def _read_json(path: Path, what: str) -> dict[str, Any]:
    if not path.is_file():
        raise AgentFolderError(f"{path.parent} is not {what}: no {path.name} (write one with `sheafpolicy export`)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AgentFolderError(f"{path}: unreadable JSON: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise AgentFolderError(f"{path}: not format {FORMAT} of sheafpolicy export")
    return data


def load_agent(folder: str | Path) -> tuple[AgentPolicy, dict[str, Any]]:
    """The ``AgentPolicy`` of an agent folder (eval mode, CPU) and its ``agent.json``."""
    folder = Path(folder)
    spec = _read_json(folder / AGENT_JSON, "an agent folder")
    missing = [k for k in ("name", "index", "neighbours", "stalks", "sl", "weights_sha256", "policy_config") if k not in spec]
    if missing:
        raise AgentFolderError(f"{folder / AGENT_JSON} lacks {', '.join(missing)}")
    if not (folder / WEIGHTS).is_file():
        raise AgentFolderError(f"agent folder {folder} has no {WEIGHTS}")
    data = (folder / WEIGHTS).read_bytes()
    if hashlib.sha256(data).hexdigest() != spec["weights_sha256"]:
        raise AgentFolderError(f"{folder / WEIGHTS} is corrupted or changed (its SHA-256 does not match {AGENT_JSON})")
    try:
        cfg = PolicyConfig.from_dict(spec["policy_config"])
        agent = AgentPolicy.build(cfg, spec["name"])
    except (TypeError, ValueError) as exc:
        raise AgentFolderError(f"{folder / AGENT_JSON}: its policy_config does not describe agent {spec.get('name')!r}: {exc}") from None
    if agent.index != spec["index"] or [cfg.agents[v] for v in agent.neighbours] != spec["neighbours"]:
        raise AgentFolderError(f"{folder / AGENT_JSON}: index or neighbours disagree with its policy_config")
    try:
        agent.load_state_dict(load_safetensors_bytes(data), strict=True)
    except (RuntimeError, ValueError) as exc:  # safetensors parse errors are ValueErrors / SafetensorError
        raise AgentFolderError(f"{folder / WEIGHTS} does not fit agent {spec['name']}: {str(exc).splitlines()[0]}") from None
    return agent.eval(), spec


def read_deployment(directory: str | Path) -> dict[str, Any]:
    """``deployment.json`` of an export directory (task, options, agents, edges, action window)."""
    spec = _read_json(Path(directory) / DEPLOYMENT_JSON, "an export directory")
    missing = [k for k in ("task", "options", "agents", "edges", "n_obs_steps", "n_action_steps") if k not in spec]
    if missing:
        raise AgentFolderError(f"{Path(directory) / DEPLOYMENT_JSON} lacks {', '.join(missing)}")
    return spec
