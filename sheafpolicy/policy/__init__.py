"""The N-agent LatentToM policy, its baselines, losses and per-agent inference module."""

from sheafpolicy.policy.agent import AgentPolicy
from sheafpolicy.policy.config import METHODS, PRESETS, PolicyConfig
from sheafpolicy.policy.observations import observation_batch
from sheafpolicy.policy.policy import LatentToMPolicy, MessageHook

__all__ = ["AgentPolicy", "LatentToMPolicy", "MessageHook", "METHODS", "PRESETS", "PolicyConfig", "observation_batch"]
