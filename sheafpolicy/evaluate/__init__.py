"""Evaluation: seeded rollouts, fault injection, per-episode metrics and summaries."""

from sheafpolicy.evaluate.evaluator import EVAL_SEED, evaluate_checkpoint, evaluate_policy
from sheafpolicy.evaluate.faults import AgentFaults, FaultInjector, format_faults, parse_faults
from sheafpolicy.evaluate.report import summarize
from sheafpolicy.evaluate.rollout import run_episode

__all__ = [
    "EVAL_SEED",
    "AgentFaults",
    "FaultInjector",
    "evaluate_checkpoint",
    "evaluate_policy",
    "format_faults",
    "parse_faults",
    "run_episode",
    "summarize",
]
