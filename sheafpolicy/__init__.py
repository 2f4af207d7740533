"""sheafpolicy: N-agent sheaf-consensus diffusion policies on PyTorch Geometric.

Every public name is importable from here. Names from the heavier layers (the PyG layer,
the policy, the scenes) are loaded on first use, so ``import sheafpolicy`` for sheaves alone
stays fast and needs none of the optional extras.
"""

from importlib import import_module

from sheafpolicy.graph import GRAPH_NAMES, AgentGraph, parse_graph
from sheafpolicy.sheaf import CellularSheaf, SheafLearner

__version__ = "0.1.0"

#: public name -> the module that defines it (imported on first access)
_LAZY = {
    "SheafDiffusionConv": "sheafpolicy.sheaf.conv",
    "ConditionalUnet1D": "sheafpolicy.nn.unet",
    "ConditionalResidualMLP": "sheafpolicy.nn.mlp_head",
    "EMA": "sheafpolicy.nn.ema",
    "PolicyConfig": "sheafpolicy.policy.config",
    "METHODS": "sheafpolicy.policy.config",
    "LatentToMPolicy": "sheafpolicy.policy.policy",
    "observation_batch": "sheafpolicy.policy.observations",
    "AgentPolicy": "sheafpolicy.policy.agent",
    "make": "sheafpolicy.envs",
    "make_expert": "sheafpolicy.envs",
    "run_expert_episode": "sheafpolicy.envs",
    "TASKS": "sheafpolicy.envs",
    "MultiArmEnv": "sheafpolicy.envs",
    "save_video": "sheafpolicy.envs",
    "record_episode": "sheafpolicy.envs",
    "ReplayBuffer": "sheafpolicy.data",
    "LockedError": "sheafpolicy.data.lock",
    "SequenceDataset": "sheafpolicy.data",
    "DeviceDataset": "sheafpolicy.data.device_dataset",
    "collect": "sheafpolicy.data.collect",
    "TrainConfig": "sheafpolicy.train",
    "Trainer": "sheafpolicy.train",
    "load_config": "sheafpolicy.train",
    "build_policy": "sheafpolicy.train",
    "load_policy": "sheafpolicy.train",
    "load_checkpoint": "sheafpolicy.train",
    "CheckpointError": "sheafpolicy.train",
    "TrainingInterrupted": "sheafpolicy.train",
    "resolve_device": "sheafpolicy.train.device",
    "train_run": "sheafpolicy.train",
    "evaluate_checkpoint": "sheafpolicy.evaluate",
    "evaluate_policy": "sheafpolicy.evaluate",
    "parse_faults": "sheafpolicy.evaluate",
    "AgentFaults": "sheafpolicy.evaluate",
    "export_agents": "sheafpolicy.deploy.export",
    "load_agent": "sheafpolicy.deploy.artifacts",
    "AgentRuntime": "sheafpolicy.deploy.runtime",
    "ZmqTransport": "sheafpolicy.deploy.transport",
    "run_deployment": "sheafpolicy.deploy.deployment",
}

__all__ = ["AgentGraph", "GRAPH_NAMES", "parse_graph", "CellularSheaf", "SheafLearner", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sheafpolicy' has no attribute {name!r}")
